"""`StoredStepsAdjoint`: the same gradient as diffrax's reverse pass with every step
checkpointed (no recomputation, so the two should agree to rounding), for one rollout, a
lockstep batch and the tuning objective; its forward values unchanged; what it refuses."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import fatjax
from fatjax import tune as tuning
from fatjax.loss import Cost, Objective

MAX_STEPS = 4096
STORED = fatjax.SolveOptions(adjoint=fatjax.StoredStepsAdjoint(), max_steps=MAX_STEPS)
# The reference: diffrax's own reverse pass, checkpointing every step, so that it
# recomputes nothing (its default recomputes from fewer checkpoints, which rounds
# differently where the adjoint amplifies rounding).
REFERENCE = fatjax.SolveOptions(adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=MAX_STEPS), max_steps=MAX_STEPS)


def _setup(name):
    setup = {"unicycle": fatjax.paper.unicycle, "rolling-ball": fatjax.paper.rolling_ball}[name](t1=3.0)
    return setup.system, fatjax.smooth(setup.controller)


def _loss(system, controller, options, lockstep=False):
    """A loss of saved points inside the trajectory and at its end, of `x` and of `dhat`,
    as a function of the gain's `b` and of `gamma` (`params`) and of `x0`."""

    def loss(params, x0):
        b, gamma = params
        tuned = fatjax.with_values(controller, {"b": b, "gamma": gamma})
        solve = fatjax.simulate_batch if lockstep else fatjax.simulate
        rollout = solve(system, tuned, x0, 3.0, n_points=31, options=options)
        weights = jnp.linspace(0.5, 1.5, rollout.xs.shape[-2])
        return (
            jnp.sum(weights[:, None] * rollout.xs**2)
            + jnp.sum(rollout.dhat[..., 17, :, :] ** 2)
            + jnp.sum(rollout.final_state**2)
        )

    return loss


@pytest.mark.parametrize("name", ["unicycle", "rolling-ball"])
def test_gradient_matches_diffrax_reverse_pass(name):
    system, controller = _setup(name)
    m = system.state_dim
    params = (jnp.full((m,), 0.3), jnp.full((m,), 0.8))
    x0 = jnp.asarray(fatjax.default_box(system)[1]) * 0.7
    grads = {}
    for label, options in (("stored", STORED), ("reference", REFERENCE)):
        value, grad = jax.jit(jax.value_and_grad(_loss(system, controller, options), argnums=(0, 1)))(params, x0)
        grads[label] = (value, ravel_pytree(grad)[0])
    (v_stored, g_stored), (v_ref, g_ref) = grads["stored"], grads["reference"]
    assert float(v_stored) == float(v_ref)  # the forward solve is the same solve
    assert np.all(np.isfinite(g_ref)) and np.max(np.abs(g_ref)) > 0
    np.testing.assert_allclose(g_stored, g_ref, rtol=1e-10, atol=1e-12 * np.max(np.abs(g_ref)))


def test_gradient_under_diffrax_tsit5_matches_diffrax_reverse_pass():
    """With diffrax's own Tsit5, whose solver state at a step's start is a flag and a
    deferred first stage (not the field there, as `Tsit5Unrolled`'s is): the carried
    cotangent of that state meets a boolean leaf and a stage the step recomputes."""
    system, controller = _setup("unicycle")
    params = (jnp.full((3,), 0.3), jnp.full((3,), 0.8))
    x0 = jnp.array([2.0, -1.0, 0.5])
    grads = [
        ravel_pytree(
            jax.jit(jax.grad(_loss(system, controller, options.replace(solver=diffrax.Tsit5())), argnums=(0, 1)))(
                params, x0
            )
        )[0]
        for options in (STORED, REFERENCE)
    ]
    assert np.max(np.abs(grads[1])) > 0
    np.testing.assert_allclose(grads[0], grads[1], rtol=1e-10, atol=1e-12 * np.max(np.abs(grads[1])))


def test_lockstep_batch_gradient_matches_diffrax_reverse_pass():
    system, controller = _setup("unicycle")
    params = (jnp.full((3,), 0.3), jnp.full((3,), 0.8))
    x0s = jnp.array([[2.0, -1.0, 0.5], [-3.0, 2.5, -2.0], [1.0, 1.0, 3.0]])
    grads = [
        ravel_pytree(jax.jit(jax.grad(_loss(system, controller, options, lockstep=True), argnums=(0, 1)))(params, x0s))[
            0
        ]
        for options in (STORED, REFERENCE)
    ]
    np.testing.assert_allclose(grads[0], grads[1], rtol=1e-10, atol=1e-12 * np.max(np.abs(grads[1])))


def test_gradient_with_respect_to_the_initial_state():
    system, controller = _setup("unicycle")
    params = (jnp.full((3,), 0.3), jnp.full((3,), 0.8))
    x0 = jnp.array([2.0, -1.0, 0.5])
    grads = [jax.grad(_loss(system, controller, options), argnums=1)(params, x0) for options in (STORED, REFERENCE)]
    np.testing.assert_allclose(grads[0], grads[1], rtol=1e-10)


def _tuning(make, names):
    """`(system, theta, parameterise)` of `tune`'s parameters `names` of a paper setup."""
    setup = make(t1=3.0)
    controller = fatjax.smooth(setup.controller)
    start = tuning.tunable_values(controller, setup.system, names)

    def parameterise(theta):
        return fatjax.with_values(controller, tuning.constrain(theta, start, controller))

    return setup.system, tuning.unconstrain(start, controller), parameterise


def test_objective_default_is_stored_steps_and_matches_diffrax():
    """The tuning objective's gradient (per member, masked, averaged) under its default
    adjoint equals diffrax's, members vmapped, at the CLI's batch cost."""
    system, theta, parameterise = _tuning(fatjax.paper.rolling_ball, "b,rate,gamma")
    x0s = fatjax.box_batches(*fatjax.default_box(system), 6)(jax.random.PRNGKey(1))
    default = Objective(system, Cost(1.0, 0.01, 10.0), 3.0)
    assert isinstance(default.options.adjoint, fatjax.StoredStepsAdjoint)
    # diffrax's adjoint under the objective's own step control (its I controller)
    options = default.options.replace(adjoint=REFERENCE.adjoint, max_steps=REFERENCE.max_steps)
    reference = Objective(system, Cost(1.0, 0.01, 10.0), 3.0, options=options)
    (value, members), grad = eqx.filter_jit(default.value_and_grad)(parameterise, theta, x0s)
    (ref_value, _), ref_grad = eqx.filter_jit(reference.value_and_grad)(parameterise, theta, x0s)
    assert not np.any(members.failed)
    assert float(value) == float(ref_value)
    flat, ref_flat = ravel_pytree(grad)[0], ravel_pytree(ref_grad)[0]
    np.testing.assert_allclose(flat, ref_flat, rtol=1e-9, atol=1e-12 * np.max(np.abs(ref_flat)))


def test_a_member_that_runs_out_of_steps_adds_nothing_to_the_gradient():
    """A member that stops at `max_steps` is failed, and the batch gradient is the other
    member's alone (halved: the mean is over both), finite."""
    system, theta, parameterise = _tuning(fatjax.paper.unicycle, "a,b,gamma")
    good, stuck = jnp.array([[0.01, 0.0, 0.0]]), jnp.array([[5.0, 5.0, 3.0]])
    objective = Objective(system, Cost(1.0), 3.0, options=STORED.replace(max_steps=60))
    (_, members), both = objective.value_and_grad(parameterise, theta, jnp.concatenate([good, stuck]))
    (_, alone), one = objective.value_and_grad(parameterise, theta, good)
    assert members.failed.tolist() == [False, True] and not alone.failed[0]
    both, one = ravel_pytree(both)[0], ravel_pytree(one)[0]
    assert np.all(np.isfinite(both)) and np.max(np.abs(one)) > 0
    np.testing.assert_allclose(both, one / 2, rtol=1e-12)


def test_differentiating_with_respect_to_t1_is_refused():
    system, controller = _setup("unicycle")
    x0 = jnp.array([1.0, 1.0, 0.5])

    def final(t1):
        return jnp.sum(fatjax.simulate(system, controller, x0, t1, n_points=5, options=STORED).final_state)

    with pytest.raises(ValueError, match="not t0, t1 or the save times"):
        jax.grad(final)(jnp.asarray(2.0))


def test_options_accept_it_and_describe_it():
    options = fatjax.SolveOptions(adjoint=fatjax.StoredStepsAdjoint())
    assert options.describe()["adjoint"] == "StoredStepsAdjoint"
    with pytest.raises(TypeError, match="fatjax.StoredStepsAdjoint"):
        fatjax.SolveOptions(adjoint="stored")
