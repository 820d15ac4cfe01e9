"""Every plant and every controller runs through the study tools, not only simulate:
a Monte-Carlo batch for each (plant, controller) pair the zoo offers, and gradient
tuning of the FAT controller on each of the zoo's plants (the baselines' own parameters are
tuned in test_tune)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax import tune as tuning
from fatjax import zoo
from fatjax.loss import Cost, Objective

SETUPS = zoo.SETUPS  # every named plant: a new one joins these tests by its registry entry
# The paper's two plants under FAT are studied at length in their own tests; here, the rest.
BEYOND_PAPER = [plant for plant in SETUPS if plant not in ("unicycle", "rolling-ball")]


def _applies(plant: str, name: str) -> bool:
    try:
        zoo.controller(name, SETUPS[plant]())
    except ValueError:
        return False
    return True


PAIRS = [(plant, name) for plant in BEYOND_PAPER for name in zoo.CONTROLLER_NAMES if _applies(plant, name)]
PAIRS.append(("unicycle", "polar"))


@pytest.mark.parametrize("lockstep", [True, False])
@pytest.mark.parametrize(("plant", "name"), PAIRS)
def test_montecarlo_runs_every_plant_and_controller(plant, name, lockstep):
    setup = SETUPS[plant](t1=1.0)
    controller = zoo.controller(name, setup)
    result = fatjax.montecarlo(
        setup.system,
        controller,
        None,
        8,
        key=jax.random.key(0),
        t1=1.0,
        n_points=11,
        solving=fatjax.Lockstep() if lockstep else fatjax.Independent(),
        execution=fatjax.Execution(chunk_size=8, progress=False),
    )
    single = fatjax.simulate(setup.system, controller, result.x0[3], 1.0, n_points=11)
    assert result.n == 8 and result.n_failed == 0
    # In lockstep the step sizes are the group's, so the numbers agree to the tolerance
    # (Samson's law, non-smooth in |u1|, amplifies that difference most: 2e-5).
    np.testing.assert_allclose(result.final_state[3], single.final_state, atol=1e-4 if lockstep else 1e-9)
    low, high = setup.system.default_box()
    assert np.all(result.x0 >= np.asarray(low)) and np.all(result.x0 <= np.asarray(high))


@pytest.mark.parametrize("plant", BEYOND_PAPER)
def test_tuning_lowers_the_cost_on_every_plant(plant):
    setup = SETUPS[plant](t1=1.0, robust=fatjax.Tanh())
    options = fatjax.SolveOptions(max_steps=2000)
    objective = Objective(setup.system, Cost(1.0, 0.01, 10.0), 1.0, n_points=11, options=options)
    low, high = setup.system.default_box()
    x0s = jax.random.uniform(
        jax.random.key(1), (4, setup.system.state_dim), minval=np.asarray(low), maxval=np.asarray(high)
    )
    result = tuning.tune(objective, setup.controller, "k,gamma", x0s, steps=4, learning_rate=0.05, progress=False)
    assert np.isfinite(result.final_loss) and result.final_loss < result.initial_loss


def test_a_bias_means_the_same_closed_loop_in_tuning_studies_and_the_worst_case_search():
    """A constant bias is *added* to the plant's own disturbance everywhere: the loss a
    tuning run minimises, a study's `RandomBias` member and the worst-case search's rollout
    under the same bias end in the same state (and not in that of the bias alone)."""
    from fatjax._worst_case import _rollout

    setup = fatjax.paper.unicycle(t1=2.0)
    system = eqx.tree_at(
        lambda s: s.disturbance, setup.system, fatjax.Sinusoid(0.3, 0.5), is_leaf=lambda node: node is None
    )
    options = fatjax.SolveOptions(rtol=1e-10, atol=1e-12, max_steps=20_000)
    x0s = jnp.array([[1.0, -0.5, 0.3], [-2.0, 1.0, -1.0]])
    study = fatjax.montecarlo(
        system,
        setup.controller,
        fatjax.InitialStates(x0s),
        key=jax.random.key(4),
        t1=2.0,
        perturbations=(fatjax.RandomBias(0.2),),
        options=options,
        solving=fatjax.Independent(),
        execution=fatjax.Execution(progress=False),
    )
    biases = np.stack([study.perturbation[f"bias_{name}"] for name in system.state_names], axis=1)
    assert np.all(np.abs(biases) > 0)
    objective = Objective(system, Cost(), 2.0, options=options)
    for x0, bias, final in zip(x0s, jnp.asarray(biases), study.final_state):
        tuned = objective.member(setup.controller, x0, bias).final_state
        searched = _rollout(system, setup.controller, x0, bias, 2.0, 2, options).final_state
        np.testing.assert_allclose(tuned, final, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(searched, final, rtol=1e-7, atol=1e-9)
        alone = Objective(setup.system, Cost(), 2.0, options=options).member(setup.controller, x0, bias).final_state
        assert np.max(np.abs(np.asarray(alone) - final)) > 1e-3  # the plant's own disturbance matters
