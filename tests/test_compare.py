"""`compare` and its summary: hand-made batches with known answers, a small real run, the CLI."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax.cli import main
from fatjax.cli.compare import _applicable
from fatjax.compare import QUANTILES


def test_state_error_wraps_angles_only():
    system = fatjax.Unicycle()
    error = fatjax.state_error(system, np.array([[0.0, 0.0, 2 * np.pi], [0.0, 0.005, -2 * np.pi + 0.02], [7.0, 0.0, 0.0]]))
    np.testing.assert_allclose(error, [0.0, 0.02, 7.0], atol=1e-12)


def test_summary_of_a_known_batch():
    ts = np.linspace(0.0, 4.0, 5)
    decay = np.array([1.0, 0.5, 0.005, 0.001, 0.0005])
    xs = np.zeros((4, 5, 3))
    xs[0, :, 0] = decay  # settles at t = 2
    xs[1, :, 1] = [1.0, 0.001, 0.5, 0.002, 0.001]  # dips below, leaves, settles at t = 3
    xs[2, :, 0] = 2.0  # never settles
    xs[3, :, 0] = decay  # converges, but its solve failed: counted apart
    us = np.zeros((4, 5, 2))
    us[:, 1, 1] = [3.0, -5.0, 1.0, 100.0]
    rollouts = fatjax.Rollout(ts=np.tile(ts, (4, 1)), xs=xs, dhat=np.zeros((4, 5, 0)), us=us, ustar=xs,
                              result=np.array([0, 0, 0, 2]), num_steps=np.array([10, 20, 30, 40]))
    summary = fatjax.summarize(fatjax.Unicycle(), rollouts, tol=1e-2)
    assert summary.count == 4 and summary.failed == 1
    assert summary.converged == 0.5
    assert summary.settling_time == 2.5  # median of 2 and 3
    np.testing.assert_allclose(summary.final_error, np.quantile([0.0005, 0.001, 2.0], QUANTILES))
    assert summary.peak_input == 3.0  # median of 3, 5, 1 (the failed member's 100 left out)
    assert summary.steps == 25.0


def test_compare_runs_each_controller_on_the_same_states():
    system = fatjax.Unicycle()
    setup = fatjax.paper.unicycle(order=1, t1=2.0)
    x0s = np.array([[1.0, 1.0, 0.5], [-1.0, 0.5, 2.0], [0.5, -2.0, -1.0]])
    controllers = {"fat": setup.controller, "polar": fatjax.PolarUnicycle()}
    summaries = fatjax.compare(system, controllers, x0s, 2.0, n_points=21)
    assert list(summaries) == ["fat", "polar"] and all(s.count == 3 and s.failed == 0 for s in summaries.values())
    # Each member is the rollout simulate gives for its own start.
    singles = [fatjax.simulate(system, setup.controller, jnp.asarray(x0), 2.0, n_points=21) for x0 in x0s]
    assert summaries["fat"].steps == pytest.approx(np.mean([int(r.num_steps) for r in singles]))
    expected = fatjax.summarize(system, jax.tree.map(lambda *leaves: jnp.stack(leaves), *singles))
    np.testing.assert_allclose(summaries["fat"].final_error, expected.final_error, rtol=1e-6)


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda: fatjax.compare(fatjax.Unicycle(), {}, np.zeros((1, 3)), 1.0), TypeError, "controllers"),
        (lambda: fatjax.compare(fatjax.Unicycle(), {"p": fatjax.PolarUnicycle()}, np.zeros((2, 4)), 1.0), ValueError, "x0s"),
        (lambda: fatjax.compare(fatjax.RollingBall(), {"p": fatjax.PolarUnicycle()}, np.zeros((1, 5)), 1.0), ValueError, "Unicycle"),
        (lambda: fatjax.compare(fatjax.Unicycle(), {"p": fatjax.PolarUnicycle()}, np.zeros((1, 3)), 0.0), ValueError, "t1"),
    ],
)
def test_bad_compare_arguments(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_cli_compare_json(capsys):
    # By default, every controller that applies to the plant.
    assert list(_applicable(fatjax.paper.unicycle(), None)) == ["fat", "plain", "polar"]
    assert list(_applicable(fatjax.zoo.chained(), None)) == ["fat", "plain", "samson"]
    assert main(["compare", "unicycle", "--n", "3", "--t1", "1", "--controllers", "polar", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert set(info["controllers"]) == {"polar"} and info["n"] == 3
    for summary in info["controllers"].values():
        assert {"converged", "final_error", "settling_time", "peak_input", "steps", "failed", "count"} <= set(summary)
        assert summary["count"] == 3 and len(summary["final_error"]) == len(info["quantiles"])


@pytest.mark.parametrize(
    ("args", "names"),
    [(["compare", "unicycle", "--controllers", "samson"], "--controllers"), (["compare", "unicycle", "--n", "0"], "--n"),
     (["compare", "car", "--controllers", "fat", "pid"], "--controllers"), (["compare", "unicycle", "--tol", "-1"], "--tol")],
)
def test_cli_compare_bad_input(capsys, args, names):
    assert main(args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and names in lines[0] and captured.out == ""
