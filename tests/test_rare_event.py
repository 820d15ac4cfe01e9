"""Rare events (`fatjax.rare_event`, `fatjax rare`): subset simulation against probabilities
known in closed form, the coverage of its 95 % interval over many repetitions, a closed loop
whose failure probability is known exactly, resuming from a study folder, bad input refused
before anything compiles, and the command line."""

import csv
import json
import math
import statistics

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax._rare_event import _interval, subset_simulation
from fatjax.cli import main


def _normal_tail(beta: float) -> float:
    return 0.5 * math.erfc(beta / math.sqrt(2))


def _linear(size: int):
    """`u . a` with `|a| = 1`: above `beta` with probability exactly `Phi(-beta)`."""
    a = np.ones(size) / math.sqrt(size)
    return lambda u: u @ a


@pytest.mark.parametrize("beta", [3.0, 4.75])
def test_the_interval_covers_a_known_probability_at_its_nominal_rate(beta):
    """Over 200 repetitions, the 95 % interval holds `Phi(-beta)` (1.3e-3 and 1.0e-6) between
    90 % and 98 % of the time, and the estimates average to it."""
    truth, rng = _normal_tail(beta), np.random.default_rng(0)
    estimates, covered = [], 0
    for _ in range(200):
        probability, cov, levels, *_ = subset_simulation(_linear(3), 3, beta, rng=rng, n=1000, p0=0.1, max_levels=10)
        low, high = _interval(probability, cov, levels, 1000)
        covered += low <= truth <= high
        estimates.append(probability)
    assert 0.90 <= covered / 200 <= 0.98, covered / 200
    standard_error = np.std(estimates) / math.sqrt(len(estimates))
    assert abs(np.mean(estimates) - truth) < 3 * standard_error


def test_its_cost_grows_with_the_logarithm_of_the_probability():
    rng = np.random.default_rng(1)
    _, _, levels_shallow, _, reached = subset_simulation(_linear(2), 2, 2.0, rng=rng, n=500, p0=0.1, max_levels=10)
    assert reached
    _, _, levels_deep, drawn, reached = subset_simulation(_linear(2), 2, 5.0, rng=rng, n=500, p0=0.1, max_levels=10)
    assert reached and np.all(np.isfinite(drawn[-1][1]))
    # 2.3e-2 and 2.9e-7: a level a factor 10, the last one's share anywhere in (0.1, 1]
    assert len(levels_shallow) == 2 and len(levels_deep) in (7, 8)
    assert sum(level.solves for level in levels_deep) == 500 + (len(levels_deep) - 1) * 450


def test_a_threshold_no_start_reaches_stops_the_levels_with_an_upper_bound():
    """`u` bounded by the tanh: no level can climb past 1, so the levels stop, the estimate is
    0, and the interval's upper end is what the last level can exclude."""
    rng = np.random.default_rng(2)
    probability, cov, levels, _, reached = subset_simulation(
        lambda u: np.tanh(u[:, 0]), 1, 1.5, rng=rng, n=200, p0=0.1, max_levels=20
    )
    assert not reached and probability == 0 and math.isinf(cov)
    low, high = _interval(probability, cov, levels, 200)
    assert low == 0 and 0 < high < 0.1 ** (len(levels) - 1)


def test_a_failed_rollout_counts_above_every_threshold():
    rng = np.random.default_rng(3)
    failing = lambda u: np.where(u[:, 0] > 2.5, np.nan, u[:, 0])  # noqa: E731
    probability, *_ = subset_simulation(failing, 1, 1e9, rng=rng, n=1000, p0=0.1, max_levels=6)
    assert probability == pytest.approx(_normal_tail(2.5), rel=0.5)


# -- On a closed loop whose failure probability is known exactly.

T1 = 1.0
GAIN = 1.0


def _plant():
    """`x1' = u`, `x2` fixed: under FAT with a constant basis and gain 1, `x1'' = -x1' - x1`
    from `x1'(0) = -x1(0)`, so `x1(t1) = phi x1(0)` with `phi` in closed form."""
    return fatjax.ControlAffine(lambda x: jnp.array([[1.0], [0.0]]), state_dim=2, input_dim=1)


def _phi(t1: float) -> float:
    omega = math.sqrt(3) / 2
    return math.exp(-t1 / 2) * (math.cos(omega * t1) - 0.5 / omega * math.sin(omega * t1))


@pytest.fixture(scope="module")
def loop():
    controller = fatjax.FATController(fatjax.Polynomial(order=0), fatjax.ConstantGain([GAIN, GAIN]))
    box = fatjax.Box([-1.0, -1e-3], [1.0, 1e-3])  # x2 never the largest error
    return _plant(), controller, box


def test_the_closed_loop_is_the_closed_form(loop):
    system, controller, _ = loop
    rollout = fatjax.simulate(system, controller, jnp.array([0.7, 0.0]), T1)
    assert float(rollout.final_state[0]) == pytest.approx(_phi(T1) * 0.7, rel=1e-6)


def test_a_closed_loops_failure_probability_is_within_its_interval(loop, tmp_path):
    """Uniform `x1(0)` in [-1, 1] ends above `E = |phi| (1 - p)` with probability exactly
    `p = 1e-4`; the estimate's interval holds it, for far fewer rollouts than plain sampling
    would need, and a run started again on its folder computes nothing and agrees."""
    system, controller, box = loop
    p = 1e-4
    threshold = abs(_phi(T1)) * (1 - p)
    execution = fatjax.Execution(out=tmp_path / "rare")
    arguments = dict(key=jax.random.key(0), n=500, t1=T1, sampler=box, execution=execution)
    rare = fatjax.rare_event(system, controller, threshold, **arguments)
    low, high = rare.probability_ci95
    assert rare.reached and low <= p <= high
    assert rare.solves == 500 + (len(rare.levels) - 1) * 450
    assert rare.solves < 0.1 * rare.plain_solves
    assert len(rare.failing_x0) > 0 and np.all(np.abs(rare.failing_x0[:, 0]) > 1 - 2 * p)
    assert np.all(rare.failing_final_error > threshold)
    again = fatjax.rare_event(system, controller, threshold, **arguments)
    assert again.computed == 0 and again.probability == rare.probability
    # The samples table: every level's samples, the last level's above the threshold the failing starts.
    columns = fatjax.export.table(rare)
    first, second = (columns[f"x0_{name}"] for name in system.state_names)
    assert len(columns["level"]) == 500 * len(rare.levels) and columns["level"].max() == len(rare.levels) - 1
    final = np.maximum(np.abs(first) * abs(_phi(T1)), np.abs(second))  # x2 stays where it starts
    np.testing.assert_allclose(final, columns["final_error"], rtol=1e-6)
    last = columns["level"] == columns["level"].max()
    assert np.isclose(np.mean(columns["above"][last]), rare.levels[-1].fraction)
    failing = np.stack([first, second], axis=1)[last & columns["above"]]
    assert set(map(tuple, rare.failing_x0)) == set(map(tuple, failing))


def test_a_gaussian_start_fails_as_often_as_its_closed_form_says(loop):
    """`x1(0) ~ N(0, 1)`: `|x1(T1)| = |phi x1(0)|` ends above `|phi| beta` with probability
    `2 Phi(-beta) = 1e-4`, from both tails at once."""
    system, controller, _ = loop
    p = 1e-4
    threshold = abs(_phi(T1)) * statistics.NormalDist().inv_cdf(1 - p / 2)
    sampler = fatjax.Gaussian([0.0, 0.0], [1.0, 1e-6])
    rare = fatjax.rare_event(system, controller, threshold, key=jax.random.key(2), n=500, t1=T1, sampler=sampler)
    low, high = rare.probability_ci95
    assert rare.reached and low <= p <= high
    assert np.all(np.abs(rare.failing_x0[:, 0]) * abs(_phi(T1)) > threshold * (1 - 1e-6))
    assert np.any(rare.failing_x0[:, 0] > 0) and np.any(rare.failing_x0[:, 0] < 0)


def test_a_threshold_past_the_worst_start_reports_the_worst_final_error(loop):
    """`|x1(T1)| <= |phi|` on the whole box: the levels pile up under that supremum, and the
    largest final error found is it, to the share of the box the last level holds."""
    system, controller, box = loop
    worst = abs(_phi(T1))
    rare = fatjax.rare_event(
        system, controller, 1.01 * worst, key=jax.random.key(1), n=200, max_levels=4, t1=T1, sampler=box
    )
    assert not rare.reached and rare.probability == 0 and len(rare.failing_x0) == 0
    assert worst * (1 - 1e-3) < rare.largest <= worst * (1 + 1e-9)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        (dict(threshold=0.0), "threshold"),
        (dict(threshold=[1.0, 2.0]), "threshold"),
        (dict(n=1), "n"),
        (dict(n=1000, p0=0.3), "p0"),
        (dict(p0=1.5), "p0"),
        (dict(max_levels=-1), "max_levels"),
        (dict(sampler=([0.0], [1.0])), "box"),
        (dict(sampler=fatjax.Gaussian([0.0], [1.0])), "Gaussian"),
        (dict(sampler="box"), "sampler"),
        (dict(t1=-1.0), "t1"),
    ],
)
def test_bad_input_names_the_argument(loop, kwargs, word):
    system, controller, _ = loop
    kwargs = {"threshold": 0.1, **kwargs}
    with pytest.raises((TypeError, ValueError), match=word):
        fatjax.rare_event(system, controller, kwargs.pop("threshold"), key=jax.random.key(0), **kwargs)


# -- The command line.


def test_cli_json(capsys):
    argv = ["rare", "unicycle", "--above", "3", "--n", "20", "--max-levels", "1", "--t1", "1", "--json"]
    assert main(argv) == 0
    info = json.loads(capsys.readouterr().out)
    low, high = info["probability_ci95"]
    assert low <= info["probability"] <= high
    assert info["solves"] == 20 * len(info["levels"]) - 2 * (len(info["levels"]) - 1)
    assert {"probability", "probability_ci95", "solves", "levels", "failing_x0"} <= set(info)
    assert info["sampler"] == "box"


def test_cli_table_has_every_levels_samples(tmp_path, capsys):
    table = tmp_path / "samples.csv"
    argv = ["rare", "unicycle", "--above", "3", "--n", "20", "--max-levels", "1", "--t1", "1", "--table", str(table)]
    assert main([*argv, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    rows = list(csv.DictReader(table.open()))
    assert len(rows) == 20 * len(info["levels"])
    assert sum(row["above"] == "1" and row["level"] == str(len(info["levels"]) - 1) for row in rows) >= len(
        info["failing_x0"]
    )


def test_cli_gaussian_starts_around_the_papers_start(capsys):
    argv = ["rare", "unicycle", "--above", "3", "--n", "20", "--max-levels", "1", "--t1", "1", "--sampler", "gauss"]
    assert main([*argv, "--std", "0.5", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    low, high = info["probability_ci95"]
    assert info["sampler"] == "gauss" and low <= info["probability"] <= high
    assert np.all(np.abs(np.asarray(info["failing_x0"]) - [5.0, 5.0, np.pi]) < 6 * 0.5)  # around (5, 5, pi)


@pytest.mark.parametrize(
    "argv, word",
    [
        (["--above", "0"], "--above"),
        (["--above", "nan"], "--above"),
        (["--n", "1000", "--p0", "0.3"], "--p0"),
        (["--p0", "0"], "--p0"),
        (["--max-levels", "-1"], "--max-levels"),
        (["--t1", "-1"], "--t1"),
        (["--sampler", "grid"], "--sampler"),
        (["--sampler", "gauss", "--std", "1", "2"], "--std"),
    ],
)
def test_cli_bad_input_exits_2(capsys, argv, word):
    assert main(["rare", "unicycle", *argv]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and word in lines[0] and captured.out == ""
