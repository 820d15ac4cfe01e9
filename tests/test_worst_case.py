"""Worst-case search (`fatjax.worst_case`): better than random sampling, confirmed by the
independent reference, budget kept, bad input refused before anything compiles; the CLI."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax._worst_case import _surrogate
from fatjax.cli import main

from . import reference

BUDGET = 512
T1 = 10.0


@pytest.fixture(scope="module")
def unicycle():
    return fatjax.paper.unicycle(t1=T1)


@pytest.fixture(scope="module")
def found(unicycle):
    system, controller, _, t1 = unicycle
    return fatjax.worst_case(system, controller, key=jax.random.key(0), budget=BUDGET, t1=t1)


def _reference_final_error(x0, t1=T1) -> tuple[float, int]:
    rhs = reference.fat_closed_loop(reference.unicycle_G, reference.paper_gain("unicycle"), 2, 3)
    final = reference.simulate(rhs, x0, 2, t1, [t1])[-1]
    error = np.abs(np.array([final[0], final[1], np.mod(final[2] + np.pi, 2 * np.pi) - np.pi]))
    return float(np.max(error)), int(np.argmax(error))


def test_budget_is_kept(found, unicycle):
    system = unicycle.system
    assert found.starts == BUDGET // 16 and found.steps == (BUDGET - found.starts) // found.starts
    assert found.evaluations == found.starts * (found.steps + 1) <= BUDGET
    assert found.random_evaluations == BUDGET and found.random_best_so_far.shape == (BUDGET,)
    assert found.best_so_far.shape == (found.steps,)
    assert np.all(np.diff(found.best_so_far) >= 0)
    np.testing.assert_array_equal(found.best_so_far_evaluations, found.starts * np.arange(1, found.steps + 1))
    low, high = fatjax.default_box(system)
    for x in (found.x0, found.random_x0, *found.candidates):
        assert np.all(x >= low) and np.all(x <= high)
    assert found.failed == 0 and found.random_failed == 0
    assert found.bias is None and found.random_bias is None


def test_beats_random_sampling_with_the_same_budget(found):
    assert found.final_error >= found.random_final_error
    assert found.final_error == pytest.approx(np.nanmax(found.candidate_errors))
    assert found.final_abs_error[found.worst_state] == pytest.approx(found.final_error)
    assert not found.converged  # the unicycle's worst start ends metres away


def test_reported_error_confirmed_by_the_reference(found):
    """The reported worst case, re-simulated by the numpy/scipy closed loop: the same
    final error (fatjax solves at rtol 1e-6, the reference at 1e-10) in the same state."""
    error, state = _reference_final_error(found.x0)
    assert found.final_error == pytest.approx(error, rel=1e-4)
    assert found.worst_state == state
    random_error, _ = _reference_final_error(found.random_x0)
    assert found.random_final_error == pytest.approx(random_error, rel=1e-4)


@pytest.mark.slow
def test_at_least_as_bad_as_the_worst_of_8x_random_starts(found, unicycle):
    """512 rollouts of search against the worst of 4,096 uniform starts (a plain vmap of
    `simulate`, another key)."""
    system, controller, _, t1 = unicycle
    low, high = fatjax.default_box(system)
    x0s = jax.random.uniform(jax.random.key(1), (4096, 3), jnp.float64, jnp.asarray(low), jnp.asarray(high))

    def final_error(x0):
        rollout = fatjax.simulate(system, controller, x0, t1, n_points=2)
        return jnp.max(jnp.abs(system.error(rollout.final_state))), rollout.successful

    errors, ok = jax.jit(jax.vmap(final_error))(x0s)
    assert bool(jnp.all(ok))
    assert found.final_error >= float(jnp.max(errors))


def test_surrogate_is_a_smooth_max_of_log_error():
    error = jnp.array([3.0, -5.0, 1e-6])
    value = _surrogate(error, jnp.asarray(0.1))
    assert float(jnp.log(5.0)) <= float(value) <= float(jnp.log(5.0)) + 0.1 * np.log(3)
    gradient = jax.grad(_surrogate)(error, jnp.asarray(0.1))
    assert np.all(np.isfinite(gradient)) and gradient[1] < 0  # pushes |e_2| up


@pytest.mark.parametrize(
    "options, name",
    [
        (dict(budget=31, starts=16), "budget"),
        (dict(budget=1), "budget"),
        (dict(budget=512.0), "budget"),
        (dict(starts=0), "starts"),
        (dict(budget=64, starts=8, steps=8), "steps"),
        (dict(box=(np.zeros(2), np.ones(2))), "box"),
        (dict(box=(np.ones(3), np.zeros(3))), "box"),
        (dict(box=(np.zeros(3), np.full(3, np.nan))), "box"),
        (dict(box=np.zeros(3)), "box"),
        (dict(disturbance_bound=-1.0), "disturbance_bound"),
        (dict(disturbance_bound=np.ones(2)), "disturbance_bound"),
        (dict(t1=0.0), "t1"),
        (dict(temperature=0.0), "temperature"),
        (dict(learning_rate=-1.0), "learning_rate"),
        (dict(key=0), "key"),
        (dict(compare_random=1), "compare_random"),
    ],
)
def test_bad_input_is_refused_eagerly(unicycle, options, name):
    system, controller, _, _ = unicycle
    options = dict(key=jax.random.key(0)) | options
    with pytest.raises((ValueError, TypeError), match=name):
        fatjax.worst_case(system, controller, **options)


def test_bad_system_or_controller(unicycle):
    system, controller, _, _ = unicycle
    with pytest.raises(TypeError, match="system"):
        fatjax.worst_case("unicycle", controller, key=jax.random.key(0))
    with pytest.raises(TypeError, match="controller"):
        fatjax.worst_case(system, None, key=jax.random.key(0))


def test_cli_json_and_plot(found, capsys, tmp_path):
    figure = tmp_path / "worst.png"
    code = main(["worst-case", "unicycle", "--budget", str(BUDGET), "--seed", "0", "--json", "--plot", str(figure)])
    assert code == 0
    info = json.loads(capsys.readouterr().out)
    for key in ("x0", "final_error", "evaluations", "random", "system", "budget", "seed", "t1", "state_names"):
        assert key in info
    assert set(info["random"]) >= {"x0", "final_error", "evaluations"}
    assert info["system"] == "unicycle" and info["budget"] == BUDGET and info["seed"] == 0 and info["t1"] == T1
    assert info["state_names"] == ["x", "y", "theta"] and len(info["x0"]) == 3
    assert info["evaluations"] <= BUDGET and info["random"]["evaluations"] == BUDGET
    # The CLI's setup is the paper's: it finds what the library call found.
    assert info["final_error"] == pytest.approx(found.final_error, rel=1e-6)
    np.testing.assert_allclose(info["x0"], found.x0, rtol=1e-6, atol=1e-9)
    assert info["random"]["final_error"] == pytest.approx(found.random_final_error, rel=1e-6)
    assert figure.stat().st_size > 0


@pytest.mark.parametrize(
    "argv, word",
    [
        (["--budget", "16", "--starts", "16"], "--budget"),
        (["--budget", "20", "--starts", "11"], "--budget"),
        (["--budget", "0"], "--budget"),
        (["--starts", "-1"], "--starts"),
        (["--seed", "-3"], "--seed"),
        (["--bias", "nan"], "--bias"),
        (["--lr", "0"], "--lr"),
        (["--t1", "-1"], "--t1"),
        (["--plot", "no-such-folder/w.png"], "--plot"),
    ],
)
def test_cli_bad_input_exits_2(capsys, argv, word):
    assert main(["worst-case", "unicycle", *argv]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and word in lines[0] and captured.out == ""
