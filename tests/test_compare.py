"""`compare` and its summary: hand-made batches with known answers, a small real run, the CLI."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax._compare import QUANTILES
from fatjax.cli import main
from fatjax.cli.compare import _applicable


def test_error_wraps_angles_only():
    xs = np.array([[0.0, 0.0, 2 * np.pi], [0.0, 0.005, -2 * np.pi + 0.02], [7.0, 0.0, 3.0]])
    error = np.asarray(fatjax.Unicycle().error(xs))
    np.testing.assert_allclose(error, [[0.0, 0.0, 0.0], [0.0, 0.005, 0.02], [7.0, 0.0, 3.0]], atol=1e-12)
    assert error[2, 2] == 3.0  # an angle already in [-pi, pi) comes back exactly
    # Only states in rad wrap: the chained form's are plain numbers.
    assert np.asarray(fatjax.ChainedForm(3).error(xs))[0, 2] == 2 * np.pi


def _study(final_state, result, num_steps, settling_time, peak_input, tol=1e-2) -> fatjax.MonteCarloResult:
    """A hand-made study of the unicycle, as `montecarlo` would reduce it."""
    n = len(result)
    return fatjax.MonteCarloResult(
        x0=np.zeros((n, 3)),
        final_state=np.asarray(final_state, float),
        result=np.asarray(result),
        num_steps=np.asarray(num_steps),
        settling_time=np.asarray(settling_time, float),
        peak_input=np.asarray(peak_input, float),
        peak_dhat=np.zeros(n),
        retried=np.zeros(n, bool),
        ts=np.linspace(0.0, 4.0, 5),
        within_tol_count=np.zeros(5, int),
        state_names=("x", "y", "theta"),
        state_units=("m", "m", "rad"),
        tol=tol,
        t1=4.0,
        devices=1,
        chunk_size=8,
        seconds=1.0,
        compile_seconds=0.0,
        computed=n,
        config={},
        config_hash="",
    )


def test_summary_of_a_known_batch():
    study = _study(
        final_state=[
            [5e-4, 0, 0],
            [0, 1e-3, 2 * np.pi],
            [2.0, 0, 0],
            [5e-4, 0, 0],
        ],  # the second parked at heading 2 pi
        result=[0, 0, 0, 2],  # the last converged, but its solve failed: counted apart
        num_steps=[10, 20, 30, 40],
        settling_time=[2.0, 3.0, np.inf, 2.0],
        peak_input=[3.0, 5.0, 1.0, 100.0],
    )
    summary = fatjax.summarize(study)
    assert summary.count == 4 and summary.failed == 1
    assert summary.converged == 0.5
    assert summary.settling_time == 2.5  # median of 2 and 3
    np.testing.assert_allclose(summary.final_error, np.quantile([0.0005, 0.001, 2.0], QUANTILES, method="inverted_cdf"))
    assert summary.peak_input == 3.0  # median of 3, 5, 1 (the failed member's 100 left out)
    assert summary.steps == 25.0
    assert summary.converged_ci95 == fatjax.statistics.wilson_interval(2, 4)  # over all members, as `converged`


def test_compare_runs_each_controller_on_the_same_states(tmp_path):
    system = fatjax.Unicycle()
    setup = fatjax.paper.unicycle(order=1, t1=2.0)
    x0s = np.array([[1.0, 1.0, 0.5], [-1.0, 0.5, 2.0], [0.5, -2.0, -1.0]])
    controllers = {"fat": setup.controller, "polar": fatjax.PolarUnicycle()}

    # One by one (not in lockstep): each member is then exactly its own rollout.
    def run():
        solving, execution = fatjax.Independent(), fatjax.Execution(out=tmp_path)
        return fatjax.compare(system, controllers, x0s, 2.0, n_points=21, solving=solving, execution=execution)

    summaries = run()
    assert list(summaries) == ["fat", "polar"] and all(s.count == 3 and s.failed == 0 for s in summaries.values())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fat", "polar"]  # one resumable study each
    # Each member is the rollout simulate gives for its own start.
    for name, controller in controllers.items():
        singles = [fatjax.simulate(system, controller, jnp.asarray(x0), 2.0, n_points=21) for x0 in x0s]
        assert summaries[name].steps == pytest.approx(np.mean([int(r.num_steps) for r in singles]))
        errors = [np.max(np.abs(system.error(r.final_state))) for r in singles]
        np.testing.assert_allclose(
            summaries[name].final_error, np.quantile(errors, QUANTILES, method="inverted_cdf"), rtol=1e-6
        )
    # Run again on the same folder: everything is read back, the same numbers come out.
    again = run()
    for name in controllers:
        np.testing.assert_equal(again[name], summaries[name])  # nan (nobody settled) equals nan here


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda: fatjax.compare(fatjax.Unicycle(), {}, np.zeros((1, 3)), 1.0), TypeError, "controllers"),
        (
            lambda: fatjax.compare(fatjax.Unicycle(), {"p": fatjax.PolarUnicycle()}, np.zeros((2, 4)), 1.0),
            ValueError,
            "x0s",
        ),
        (
            lambda: fatjax.compare(fatjax.RollingBall(), {"p": fatjax.PolarUnicycle()}, np.zeros((1, 5)), 1.0),
            ValueError,
            "Unicycle",
        ),
        (
            lambda: fatjax.compare(fatjax.Unicycle(), {"p": fatjax.PolarUnicycle()}, np.zeros((1, 3)), 0.0),
            ValueError,
            "t1",
        ),
    ],
)
def test_bad_compare_arguments(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_cli_compare_json(capsys, tmp_path):
    # By default, every controller that applies to the plant.
    assert list(_applicable(fatjax.paper.unicycle(), None)) == ["fat", "plain", "polar", "samson"]
    assert list(_applicable(fatjax.zoo.chained(), None)) == ["fat", "plain", "samson"]
    argv = ["compare", "unicycle", "--n", "3", "--t1", "1", "--controllers", "polar", "--json", "--out", str(tmp_path)]
    assert main(argv) == 0
    info = json.loads(capsys.readouterr().out)
    assert [p.name for p in tmp_path.iterdir()] == ["polar"]
    assert main(argv) == 0 and json.loads(capsys.readouterr().out) == info  # resumed: read back, not rerun
    assert set(info["controllers"]) == {"polar"} and info["n"] == 3
    for summary in info["controllers"].values():
        assert {"converged", "final_error", "settling_time", "peak_input", "steps", "failed", "count"} <= set(summary)
        assert summary["count"] == 3 and len(summary["final_error"]) == len(info["quantiles"])
        low, high = summary["converged_ci95"]  # a JSON list of two numbers
        assert isinstance(summary["converged_ci95"], list) and 0 <= low <= summary["converged"] <= high <= 1
    assert main([*argv[:-3], "--out", str(tmp_path)]) == 0  # the table, read back from the same folder
    out = capsys.readouterr().out
    assert "95 % interval" in out and "polar" in out


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["compare", "rolling-ball", "--controllers", "samson"], "--controllers"),
        (["compare", "unicycle", "--n", "0"], "--n"),
        (["compare", "car", "--controllers", "fat", "pid"], "--controllers"),
        (["compare", "unicycle", "--tol", "-1"], "--tol"),
    ],
)
def test_cli_compare_bad_input(capsys, args, names):
    assert main(args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and names in lines[0] and captured.out == ""
