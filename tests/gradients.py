"""The finite-difference check every tuning gradient goes through."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import fatjax
from fatjax import tune as tuning


def check_against_central_differences(objective, controller, names, x0s, *, h, rtol, floor=0.0, seed=1):
    """The gradient of `objective`'s batch loss with respect to the unconstrained `names` of
    `controller`, against central differences of step `h` along every unit vector and one
    random direction: `|exact - difference| <= rtol * max(|exact|, floor)`. Returns the
    flat gradient (for further checks)."""
    system = objective.system
    start = tuning.tunable_values(controller, system, names)
    theta = tuning.unconstrain(start, controller)

    def parameterise(theta):
        return fatjax.with_values(controller, tuning.constrain(theta, start, controller))

    batch = jax.jit(lambda theta: objective(parameterise(theta), x0s)[0])
    (loss, members), gradient = eqx.filter_jit(objective.value_and_grad)(parameterise, theta, x0s)
    assert not np.any(members.failed) and np.isclose(loss, batch(theta), rtol=1e-12)
    flat, unflatten = ravel_pytree(theta)
    gradient = ravel_pytree(gradient)[0]
    for direction in list(np.eye(flat.size)) + [np.random.default_rng(seed).normal(size=flat.size)]:
        direction = jnp.asarray(direction)
        difference = (batch(unflatten(flat + h * direction)) - batch(unflatten(flat - h * direction))) / (2 * h)
        exact = gradient @ direction
        assert abs(exact - difference) <= rtol * max(abs(exact), floor), (exact, difference)
    return gradient
