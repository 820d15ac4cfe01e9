"""Worst-case search (`fatjax.worst_case`): better than random sampling, never reporting
less than it saw, confirmed by the independent reference, budget kept, a diverging plant,
bad input refused before anything compiles; on the study engine, an interrupted search
resumed to the same answer, and the same answer on any chunk size or device count; the
CLI."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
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
    search, random = found.search, found.random
    polls = 2 * system.state_dim * search.starts  # one compass step of every start
    assert search.evaluations == search.exploration + search.steps * polls == BUDGET
    assert search.exploration >= BUDGET // 4 and search.steps == 10
    assert random.evaluations == BUDGET and random.best_so_far.shape == (BUDGET,)
    # The exploration is the random comparison's first part, solved once.
    assert found.evaluations == 2 * BUDGET - search.exploration
    assert search.best_so_far.shape == (search.steps + 1,)
    assert np.all(np.diff(search.best_so_far) >= 0) and np.all(np.diff(random.best_so_far) >= 0)
    np.testing.assert_array_equal(search.best_so_far_evaluations, search.exploration + polls * np.arange(11))
    assert search.best_so_far[0] == pytest.approx(np.max(random.best_so_far[: search.exploration]))
    low, high = fatjax.default_box(system)
    for x in (found.x0, search.x0, random.x0, *search.candidates):
        assert np.all(x >= low) and np.all(x <= high)
    assert search.failed == 0 and random.failed == 0
    assert found.bias is None and random.bias is None


def test_beats_random_sampling_with_the_same_budget(found):
    assert found.found_by == "search" and found.final_error == found.search.final_error
    assert found.final_error > found.random.final_error
    assert found.final_error == pytest.approx(np.nanmax(found.search.candidate_errors))
    assert found.final_abs_error[found.worst_state] == pytest.approx(found.final_error)
    assert not found.converged  # the unicycle's worst start ends metres away
    # A smooth loop: the answer does not move under 100x tighter tolerances.
    assert not found.sensitive and found.tight_final_error == pytest.approx(found.final_error, rel=1e-4)


def _final_errors(system, controller, t1, x0s):
    def final_error(x0):
        rollout = fatjax.simulate(system, controller, x0, t1, n_points=2)
        return jnp.max(jnp.abs(system.error(rollout.final_state))), rollout.successful

    errors, ok = jax.jit(jax.vmap(final_error))(x0s)
    assert bool(jnp.all(ok))
    return errors


@pytest.mark.slow
def test_within_a_tenth_of_a_percent_of_the_corner_sweep(found, unicycle):
    """The unicycle's worst starts are corners of the box, heading nearly along x (the
    stall at its largest): a sweep of the four corners over 1,001 headings (4,004
    rollouts), refined around its worst heading, puts the worst at 5.2335; the search is
    within 0.1 % of it."""
    system, controller, _, t1 = unicycle
    corners = np.array([[sx * 5.0, sy * 5.0] for sx in (-1, 1) for sy in (-1, 1)])
    headings = np.linspace(-np.pi, np.pi, 1001)
    x0s = np.column_stack([np.repeat(corners, headings.size, axis=0), np.tile(headings, 4)])
    errors = np.asarray(_final_errors(system, controller, t1, jnp.asarray(x0s)))
    worst = x0s[np.argmax(errors)]
    spacing = headings[1] - headings[0]
    fine = np.column_stack([np.tile(worst[:2], (201, 1)), worst[2] + np.linspace(-spacing, spacing, 201)])
    sweep = max(float(errors.max()), float(jnp.max(_final_errors(system, controller, t1, jnp.asarray(fine)))))
    assert sweep == pytest.approx(5.2335, abs=1e-4)  # the number the worst-case guide states
    assert sweep * (1 - 1e-3) <= found.final_error <= sweep * (1 + 1e-6)


def test_never_reports_less_than_it_saw(unicycle):
    """With a search too small to refine much, random draws sometimes beat it: the result
    is then theirs, and says so."""
    system, controller, _, t1 = unicycle
    by = set()
    for seed in range(8):
        result = fatjax.worst_case(system, controller, key=jax.random.key(seed), budget=14, starts=1, t1=t1)
        assert result.final_error == max(result.search.final_error, result.random.final_error)
        assert result.found_by == ("search" if result.search.final_error >= result.random.final_error else "random")
        np.testing.assert_array_equal(result.x0, getattr(result, result.found_by).x0)
        by.add(result.found_by)
    assert by == {"search", "random"}  # both outcomes were met


def test_a_diverging_plant():
    """The kinematic car with K = I diverges from every start, chaotically: the final error
    is not determined at the solver's tolerance. The search still reports the worst it saw,
    at least random sampling's, and says that the number is sensitive."""
    setup = fatjax.zoo.car()
    result = fatjax.worst_case(setup.system, setup.controller, key=jax.random.key(0), budget=32, starts=1, t1=setup.t1)
    assert result.search.steps == 3 and result.search.exploration == 8
    assert result.final_error >= result.random.final_error > 100  # metres away: diverged
    assert result.final_error == max(result.search.final_error, result.random.final_error)
    assert result.sensitive and np.isfinite(result.tight_final_error)


def test_searches_from_the_failed_region_boundary():
    """The unicycle with a trailer diverges from part of the box (about 8 % of starts fail):
    exploring meets failed rollouts, so one more compass search starts on the finite side
    of their boundary, bisected first, its cost taken from the compass steps."""
    setup = fatjax.zoo.trailer()
    budget = 96
    result = fatjax.worst_case(
        setup.system, setup.controller, key=jax.random.key(0), budget=budget, starts=1, t1=setup.t1
    )
    search, polls = result.search, 2 * setup.system.state_dim
    assert search.starts == 1 and search.boundary_starts == 1 and search.failed > 0
    bisections = search.best_so_far_evaluations[1] - search.exploration
    assert bisections == 6
    assert search.evaluations == search.exploration + bisections + search.steps * polls * 2 <= budget
    np.testing.assert_array_equal(
        search.best_so_far_evaluations[1:], search.exploration + bisections + 2 * polls * np.arange(search.steps + 1)
    )
    assert search.best_so_far.shape == search.best_so_far_evaluations.shape
    assert np.all(np.diff(search.best_so_far) >= 0)
    assert search.candidates.shape == (2, 4) and np.all(np.isfinite(search.candidate_errors))
    assert result.final_error >= result.random.final_error


def test_no_failures_no_boundary_search(found):
    assert found.search.boundary_starts == 0


def test_reported_error_confirmed_by_the_reference(found):
    """The reported worst case, re-simulated by the numpy/scipy closed loop: the same
    final error (fatjax solves at rtol 1e-6, the reference at 1e-10) in the same state."""
    error, state = _reference_final_error(found.x0)
    assert found.final_error == pytest.approx(error, rel=1e-4)
    assert found.worst_state == state
    random_error, _ = _reference_final_error(found.random.x0)
    assert found.random.final_error == pytest.approx(random_error, rel=1e-4)


@pytest.mark.slow
def test_at_least_as_bad_as_the_worst_of_8x_random_starts(found, unicycle):
    """512 rollouts of search against the worst of 4,096 uniform starts (a plain vmap of
    `simulate`, another key)."""
    system, controller, _, t1 = unicycle
    low, high = fatjax.default_box(system)
    x0s = jax.random.uniform(jax.random.key(1), (4096, 3), jnp.float64, jnp.asarray(low), jnp.asarray(high))
    assert found.final_error >= float(jnp.max(_final_errors(system, controller, t1, x0s)))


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
        (dict(tol=0.0), "tol"),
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
    for key in ("x0", "final_error", "found_by", "evaluations", "random", "search", "system", "budget", "seed", "t1"):
        assert key in info
    for method in ("search", "random"):
        assert set(info[method]) >= {"x0", "final_error", "evaluations", "best_so_far", "best_so_far_evaluations"}
    assert info["system"] == "unicycle" and info["budget"] == BUDGET and info["seed"] == 0 and info["t1"] == T1
    assert info["state_names"] == ["x", "y", "theta"] and len(info["x0"]) == 3
    assert info["search"]["evaluations"] == BUDGET and info["random"]["evaluations"] == BUDGET
    assert info["found_by"] == "search" and info["sensitive"] is False
    # The CLI's setup is the paper's: it finds what the library call found.
    assert info["final_error"] == pytest.approx(found.final_error, rel=1e-6)
    np.testing.assert_allclose(info["x0"], found.x0, rtol=1e-6, atol=1e-9)
    assert info["random"]["final_error"] == pytest.approx(found.random.final_error, rel=1e-6)
    assert figure.stat().st_size > 0


@pytest.mark.parametrize(
    "argv, word",
    [
        (["--budget", "16", "--starts", "16"], "--budget"),
        (["--budget", "20", "--starts", "3"], "--budget"),
        (["--budget", "64", "--starts", "2", "--steps", "6"], "--steps"),
        (["--steps", "0"], "--steps"),
        (["--budget", "0"], "--budget"),
        (["--starts", "-1"], "--starts"),
        (["--seed", "-3"], "--seed"),
        (["--bias", "nan"], "--bias"),
        (["--t1", "-1"], "--t1"),
        (["--plot", "no-such-folder/w.png"], "--plot"),
    ],
)
def test_cli_bad_input_exits_2(capsys, argv, word):
    assert main(["worst-case", "unicycle", *argv]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and word in lines[0] and captured.out == ""


# -- On the study engine: resume, the study folder, devices.

SMALL = dict(budget=40, starts=1, t1=2.0)  # 10 explored, 5 compass steps of 6 polls, 30 more random draws


def _small(unicycle, execution=None, seed=0):
    system, controller, _, _ = unicycle
    return fatjax.worst_case(system, controller, key=jax.random.key(seed), execution=execution, **SMALL)


def _answer(result) -> dict[str, np.ndarray]:
    """Every number of a search's answer (not the timings, nor what was computed where)."""
    answer = {name: np.asarray(getattr(result, name)) for name in ("found_by", "final_error", "tight_final_error")}
    answer |= {"x0": result.x0, "final_abs_error": result.final_abs_error}
    for name in ("search", "random"):
        method = getattr(result, name)
        for field in ("x0", "final_error", "final_abs_error", "best_so_far", "best_so_far_evaluations"):
            answer[f"{name}.{field}"] = np.asarray(getattr(method, field))
        answer[f"{name}.counts"] = np.array([method.evaluations, method.failed])
    answer |= {"candidates": result.search.candidates, "candidate_errors": result.search.candidate_errors}
    return answer


def _assert_same_answer(result, expected):
    """The same answer, exactly; either may be a `WorstCaseResult` or its `_answer`."""
    result, expected = (r if isinstance(r, dict) else _answer(r) for r in (result, expected))
    assert set(result) == set(expected)
    for name, value in expected.items():
        np.testing.assert_array_equal(result[name], value, err_msg=name)


class _Interrupted(KeyboardInterrupt):
    pass


def test_an_interrupted_search_resumes_where_it_stopped(unicycle, tmp_path, monkeypatch):
    reference = _small(unicycle)
    assert reference.computed == reference.evaluations == 70  # 40 searched, 30 more random draws
    out = tmp_path / "search"
    save, saved = fatjax._engine.Store.save, []

    def save_then_stop(self, stage, first, arrays):
        save(self, stage, first, arrays)
        saved.append(arrays["indices"].size)
        if len(saved) == 4:  # the exploration's two chunks and two compass steps are kept
            raise _Interrupted()

    monkeypatch.setattr(fatjax._engine.Store, "save", save_then_stop)
    with pytest.raises(_Interrupted):
        _small(unicycle, fatjax.Execution(out=out, progress=False))
    monkeypatch.undo()
    assert len(list(out.glob("batch*.npz"))) == 4 and not list(out.glob("*.tmp"))
    resumed = _small(unicycle, fatjax.Execution(out=out, progress=False))
    _assert_same_answer(resumed, reference)
    assert resumed.computed == reference.computed - sum(saved) == 70 - 22
    # Everything kept: run again, it computes nothing and says the same.
    again = _small(unicycle, fatjax.Execution(out=out, progress=False))
    assert again.computed == 0
    _assert_same_answer(again, reference)
    # Another search in that folder is refused, not mixed in.
    with pytest.raises(ValueError, match="different configuration"):
        _small(unicycle, fatjax.Execution(out=out, progress=False), seed=1)


def test_the_answer_does_not_depend_on_the_chunk_size(unicycle):
    _assert_same_answer(_small(unicycle, fatjax.Execution(chunk_size=24, progress=False)), _small(unicycle))


_DEVICES = """
import sys, jax
jax.config.update("jax_enable_x64", True)
import fatjax, numpy as np
from tests.test_worst_case import _answer
system, controller, _, _ = fatjax.paper.unicycle(t1={t1})
result = fatjax.worst_case(system, controller, key=jax.random.key(0), **{small})
np.savez(sys.argv[1], devices=result.devices, **_answer(result))
"""


def test_four_devices_give_the_one_device_answer(unicycle, tmp_path):
    reference = _small(unicycle)
    script = tmp_path / "devices.py"
    script.write_text(_DEVICES.format(t1=T1, small=SMALL))
    out = tmp_path / "four.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([os.getcwd(), env.get("PYTHONPATH", "")])
    run = subprocess.run([sys.executable, str(script), str(out)], env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    with np.load(out, allow_pickle=False) as data:
        four = {name: data[name] for name in data.files}
    assert reference.devices == len(jax.local_devices()) and four.pop("devices") == 4
    _assert_same_answer(four, reference)


def test_cli_out_resumes(tmp_path, capsys):
    argv = ["worst-case", "unicycle", "--budget", "40", "--starts", "1", "--t1", "2", "--json"]
    assert main([*argv, "--out", str(tmp_path / "search")]) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["computed"] == 70 and first["devices"] == len(jax.local_devices())
    assert main([*argv, "--out", str(tmp_path / "search")]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["computed"] == 0
    timing = {"seconds", "computed", "search", "random"}
    assert {k: v for k, v in again.items() if k not in timing} == {k: v for k, v in first.items() if k not in timing}
    assert again["search"]["best_so_far"] == first["search"]["best_so_far"]


def test_cli_interrupted_says_where_its_batches_are_and_resumes(tmp_path, capsys, monkeypatch):
    argv = ["worst-case", "unicycle", "--budget", "40", "--starts", "1", "--t1", "2", "--json"]
    out = str(tmp_path / "search")
    save = fatjax._engine.Store.save
    saves = []

    def save_then_ctrl_c(self, *args):
        save(self, *args)
        saves.append(args)
        if len(saves) == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(fatjax._engine.Store, "save", save_then_ctrl_c)
    assert main([*argv, "--out", out]) == 130
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.strip().splitlines()[-1] == (
        f"fatjax: interrupted; finished chunks are in {out}: run the same command again to resume"
    )
    monkeypatch.undo()
    assert main([*argv, "--out", out]) == 0
    resumed = json.loads(capsys.readouterr().out)
    assert main(argv) == 0
    uninterrupted = json.loads(capsys.readouterr().out)
    assert resumed["computed"] < uninterrupted["computed"] == 70
    for key in ("x0", "final_error", "found_by", "tight_final_error", "best_so_far"):
        assert resumed[key] == uninterrupted[key], key
