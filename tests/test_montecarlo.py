"""Monte-Carlo studies: the same numbers whatever the chunk size, device count or
interruption; failed members counted apart; agreement with a loop of `simulate`."""

import csv
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax._montecarlo import MEMBER_FIELDS
from fatjax.cli import main

T1 = 2.0
N = 40


@pytest.fixture(scope="module")
def setup():
    return fatjax.paper.unicycle(t1=T1)


def study(setup, n=N, *, chunk_size=16, out=None, lockstep=False, retry=None, until_ci=None, **options):
    """A study of `n` members of `setup`, the settings objects built from keywords: one by
    one unless a test says otherwise (the mode whose numbers are bitwise independent of
    the chunk size too)."""
    options = dict(key=jax.random.key(0), t1=T1) | options
    sampler = options.pop("sampler", None)
    return fatjax.montecarlo(
        setup.system,
        setup.controller,
        sampler,
        n,
        solving=(fatjax.Lockstep if lockstep else fatjax.Independent)(retry=retry),
        stop=fatjax.FixedSize() if until_ci is None else fatjax.UntilInterval(until_ci),
        execution=fatjax.Execution(chunk_size=chunk_size, out=out, progress=False),
        **options,
    )


@pytest.fixture(scope="module")
def reference(setup):
    return study(setup)


def assert_same_study(a, b):
    for name in MEMBER_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.within_tol_count, b.within_tol_count)
    sa, sb = fatjax.statistics.summary(a), fatjax.statistics.summary(b)
    for name in (
        "n",
        "n_failed",
        "converged_fraction",
        "final_abs_quantiles",
        "settling_time_quantiles",
        "config_hash",
    ):
        assert sa[name] == sb[name], name


def test_summary_is_complete_and_plausible(reference, setup):
    s = fatjax.statistics.summary(reference)
    assert s["n"] == N and s["n_failed"] == 0 and s["devices"] == len(jax.local_devices())
    assert set(s["final_abs_quantiles"]) == set(setup.system.state_names)
    for q in s["final_abs_quantiles"].values():
        assert 0 <= q["p50"] <= q["p90"] <= q["p99"]
    assert reference.x0.shape == (N, 3) and reference.final_state.shape == (N, 3)
    assert reference.convergence_fraction.shape == reference.ts.shape == (101,)
    # Settling time is consistent with the final state: settled members end within tol.
    settled = np.isfinite(reference.settling_time)
    assert np.all(np.max(np.abs(reference.final_state[settled]), axis=1) < reference.tol)
    assert np.all(reference.peak_input > 0) and np.all(reference.peak_dhat >= 0)


def test_chunk_size_does_not_change_a_number(setup, reference):
    assert_same_study(study(setup, chunk_size=8), reference)
    assert_same_study(study(setup, chunk_size=7), reference)  # rounded up to 8, last chunk padded


def test_the_default_group_is_the_platforms(setup):
    # None is resolved by the devices' platform: 256 members a CPU device (benchmarks/groups.py).
    assert fatjax.Execution().members_per_device() == 256
    assert fatjax.Execution(chunk_size=40).members_per_device() == 40
    execution = fatjax.Execution(progress=False)
    result = fatjax.montecarlo(
        setup.system, setup.controller, None, 300, key=jax.random.key(0), t1=T1, execution=execution
    )
    assert result.config["lockstep_group"] == 256 and result.chunk_size == 256 * len(jax.local_devices())
    small = fatjax.montecarlo(
        setup.system, setup.controller, None, 20, key=jax.random.key(0), t1=T1, execution=execution
    )
    assert small.config["lockstep_group"] == 24  # a study smaller than a group: its size, in whole SIMD vectors


def test_second_study_of_the_same_structure_does_not_compile(setup, reference):
    again = study(setup, key=jax.random.key(1), t1=1.5)
    assert again.compile_seconds == 0.0
    assert not np.array_equal(again.x0, reference.x0)


def test_vmapped_study_matches_a_loop_of_simulate(setup):
    x0s = np.array([[1.0, -2.0, 0.5], [-3.0, 4.0, -2.5], [0.2, 0.1, 3.0]])
    result = study(setup, n=3, sampler=fatjax.InitialStates(x0s))
    ts = np.linspace(0.0, T1, 101)
    for i, x0 in enumerate(x0s):
        rollout = fatjax.simulate(
            setup.system, setup.controller, x0, T1, ts=ts, options=fatjax.SolveOptions(max_steps=20_000)
        )
        np.testing.assert_allclose(result.final_state[i], rollout.final_state, rtol=1e-10, atol=1e-12)
        assert result.num_steps[i] == rollout.num_steps
        np.testing.assert_allclose(result.peak_input[i], np.max(np.abs(rollout.us)), rtol=1e-10)
        inside = np.max(np.abs(np.asarray(rollout.xs)), axis=1) < result.tol
        held = np.flip(np.logical_and.accumulate(np.flip(inside)))
        expected = ts[np.argmax(held)] if held[-1] else np.inf
        assert result.settling_time[i] == expected
    np.testing.assert_array_equal(result.x0, x0s)


def test_failed_members_are_counted_apart_and_retried(setup, reference):
    limit = int(np.median(reference.num_steps))
    limited = study(setup, options=fatjax.SolveOptions(max_steps=limit))
    expected_failed = np.flatnonzero(reference.num_steps > limit)
    assert 0 < limited.n_failed < N
    np.testing.assert_array_equal(limited.failed_indices, expected_failed)
    assert set(fatjax.statistics.summary(limited)["failures"]) == {"max_steps_reached"}
    # The statistics are those of the members that succeeded, untouched by the failed.
    ok = reference.num_steps <= limit
    final = np.abs(reference.final_state[ok])
    for j, name in enumerate(reference.state_names):
        assert limited.final_abs_quantiles()[name]["p90"] == np.quantile(final[:, j], 0.9, method="inverted_cdf")
    assert limited.converged_fraction == np.mean(np.max(final, axis=1) < reference.tol)
    # Re-running only the failed members with more steps recovers the full study.
    retried = study(setup, options=fatjax.SolveOptions(max_steps=limit), retry=fatjax.SolveOptions(max_steps=10_000))
    assert retried.n_failed == 0
    np.testing.assert_array_equal(np.flatnonzero(retried.retried), expected_failed)
    for name in MEMBER_FIELDS:
        np.testing.assert_array_equal(getattr(retried, name), getattr(reference, name), err_msg=name)
    np.testing.assert_array_equal(retried.within_tol_count, reference.within_tol_count)


def test_lockstep_study_agrees_within_tolerance_and_falls_back_on_failure(setup, reference):
    fast = study(setup, lockstep=True)
    assert fast.n_failed == 0 and fast.config_hash != reference.config_hash
    np.testing.assert_allclose(fast.final_state, reference.final_state, atol=1e-5)
    np.testing.assert_array_equal(fast.x0, reference.x0)
    assert abs(fast.converged_fraction - reference.converged_fraction) <= 1 / N
    # A lockstep chunk that fails is solved again member by member: the same members fail.
    limit = int(np.median(reference.num_steps))
    limited = study(setup, options=fatjax.SolveOptions(max_steps=limit), lockstep=True)
    np.testing.assert_array_equal(limited.failed_indices, np.flatnonzero(reference.num_steps > limit))
    for name in MEMBER_FIELDS:
        np.testing.assert_array_equal(
            getattr(limited, name),
            getattr(study(setup, options=fatjax.SolveOptions(max_steps=limit)), name),
            err_msg=name,
        )


def test_out_dir_round_trip_and_config_mismatch(setup, reference, tmp_path):
    first = study(setup, out=tmp_path)
    assert_same_study(first, reference)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["chunk-0000000000.npz", "chunk-0000000016.npz", "chunk-0000000032.npz", "config.json"]
    with np.load(tmp_path / files[0], allow_pickle=False) as data:
        np.testing.assert_array_equal(data["indices"], np.arange(16))
        assert str(data["config_hash"]) == reference.config_hash
    loaded = study(setup, out=tmp_path, chunk_size=24)  # chunk size is not configuration
    assert loaded.computed == 0 and loaded.compile_seconds == 0.0
    assert_same_study(loaded, reference)
    with pytest.raises(ValueError, match="different configuration"):
        study(setup, out=tmp_path, tol=1e-3)
    with pytest.raises(ValueError, match="different configuration"):
        study(setup, out=tmp_path, key=jax.random.key(7))


_CHILD = """
import sys, time, jax
jax.config.update("jax_enable_x64", True)
import fatjax
import fatjax._engine
store = fatjax._engine.Store
save = store.save
def slow_save(self, *args):
    save(self, *args)
    time.sleep(0.3)  # give the parent a moment to kill us between chunks
store.save = slow_save
setup = fatjax.paper.unicycle(t1={t1})
result = fatjax.montecarlo(setup.system, setup.controller, None, {n}, key=jax.random.key(0), t1={t1},
                           solving=fatjax.Independent(),
                           execution=fatjax.Execution(chunk_size=8, progress=False, out=sys.argv[1]))
"""


def _child_env(**extra):
    env = dict(os.environ) | extra
    env["PYTHONPATH"] = os.pathsep.join([os.getcwd(), env.get("PYTHONPATH", "")])
    return env


def test_resume_after_sigkill_equals_uninterrupted(setup, reference, tmp_path):
    script = tmp_path / "child.py"
    script.write_text(_CHILD.format(t1=T1, n=N))
    out = tmp_path / "study"
    child = subprocess.Popen([sys.executable, str(script), str(out)], env=_child_env(), stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not list(out.glob("chunk-*.npz")):
        assert child.poll() is None, child.stderr.read().decode()
        assert time.monotonic() < deadline, "child wrote no chunk"
        time.sleep(0.02)
    child.send_signal(signal.SIGKILL)
    child.wait()
    done = list(out.glob("chunk-*.npz"))
    assert 0 < len(done) < N // 8, "the kill should land part-way"
    (out / "chunk-0000000016.npz.12345.tmp").write_bytes(b"half a file")  # a write the kill cut short
    resumed = study(setup, out=out)
    assert resumed.computed == N - 8 * len(done)
    assert_same_study(resumed, reference)


_DEVICES = """
import json, sys, jax
jax.config.update("jax_enable_x64", True)
import fatjax, numpy as np
setup = fatjax.paper.unicycle(t1={t1})
result = fatjax.montecarlo(setup.system, setup.controller, None, {n}, key=jax.random.key(0), t1={t1},
                           solving=fatjax.Lockstep() if {lockstep} else fatjax.Independent(),
                           execution=fatjax.Execution(chunk_size={chunk}, progress=False))
np.savez(sys.argv[1], final_state=result.final_state, within_tol_count=result.within_tol_count,
         num_steps=result.num_steps, settling_time=result.settling_time)
print(json.dumps({{"devices": result.devices, "summary": fatjax.statistics.summary(result)["final_abs_quantiles"]}}))
"""


@pytest.mark.parametrize("lockstep", [False, True])
def test_four_devices_give_the_single_device_numbers(setup, reference, tmp_path, lockstep):
    # One by one, even the chunk size differs; in lockstep a chunk size is a group size,
    # part of the configuration, and only the device count differs.
    if lockstep:
        reference = study(setup, lockstep=True)
    script = tmp_path / "devices.py"
    script.write_text(_DEVICES.format(t1=T1, n=N, chunk=16 if lockstep else 32, lockstep=lockstep))
    out = tmp_path / "four.npz"
    env = _child_env(XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    run = subprocess.run([sys.executable, str(script), str(out)], env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    info = json.loads(run.stdout)
    assert info["devices"] == 4
    assert info["summary"] == reference.final_abs_quantiles()
    with np.load(out, allow_pickle=False) as data:
        for name in ("final_state", "num_steps", "settling_time", "within_tol_count"):
            np.testing.assert_array_equal(data[name], getattr(reference, name), err_msg=name)


def test_samplers_draw_what_they_say():
    keys = jax.random.split(jax.random.key(3), 2000)
    indices = jnp.arange(2000)
    box = fatjax.Box.default(fatjax.Unicycle())
    x = np.asarray(jax.vmap(box)(keys, indices))
    low, high = fatjax.default_box(fatjax.Unicycle())
    np.testing.assert_array_equal(low, [-5, -5, -np.pi])
    assert x.shape == (2000, 3) and np.all(x >= low) and np.all(x <= high)
    assert np.all(x.min(axis=0) < low + 0.1 * (high - low)) and np.all(x.max(axis=0) > high - 0.1 * (high - low))
    ball_low, ball_high = fatjax.default_box(fatjax.RollingBall())
    np.testing.assert_array_equal(ball_high, [1, 1, np.pi, np.pi, np.pi])

    gauss = fatjax.Gaussian(jnp.array([1.0, 2.0, 3.0]), jnp.array([0.1, 0.5, 1.0]))
    g = np.asarray(jax.vmap(gauss)(keys, indices))
    np.testing.assert_allclose(g.mean(axis=0), [1, 2, 3], atol=0.1)
    np.testing.assert_allclose(g.std(axis=0), [0.1, 0.5, 1.0], rtol=0.1)

    grid = fatjax.Grid(jnp.array([9.0, 9.0, 0.25]), (-1.0, -2.0), (1.0, 2.0), states=(0, 1), shape=(3, 5))
    cells = np.asarray(jax.vmap(grid)(keys[:15], indices[:15]))
    assert grid.size == 15
    np.testing.assert_allclose(cells[0], [-1.0, -2.0, 0.25])
    np.testing.assert_allclose(cells[4], [-1.0, 2.0, 0.25])
    np.testing.assert_allclose(cells[14], [1.0, 2.0, 0.25])
    np.testing.assert_allclose(cells[:, 0].reshape(3, 5)[:, 0], grid.axes()[0])
    np.testing.assert_allclose(cells[:, 1].reshape(3, 5)[0], grid.axes()[1])

    # Per-member keys: the same member draws the same state in any batch.
    one = box(jax.random.fold_in(jax.random.key(0), 5), 5)
    many = jax.vmap(lambda i: box(jax.random.fold_in(jax.random.key(0), i), i))(jnp.arange(8))
    np.testing.assert_array_equal(one, many[5])


def test_perturbations_stay_within_their_bounds():
    keys = jax.random.split(jax.random.key(1), 500)
    ball = fatjax.RollingBall(2.0)
    radii = np.asarray(jax.vmap(lambda k: fatjax.ScaleParameter("radius", 0.1)(k, ball).radius)(keys))
    assert np.all(radii >= 1.8) and np.all(radii <= 2.2) and radii.std() > 0.05
    bias = jax.vmap(lambda k: fatjax.RandomBias(0.3)(k, ball).disturbance.bias)(keys)
    assert bias.shape == (500, 5) and np.all(np.abs(bias) <= 0.3)
    both = fatjax.RandomSinusoid(0.2, 2.0)(keys[0], fatjax.RandomBias(0.3)(keys[1], ball))
    assert isinstance(both.disturbance, fatjax.Sum)
    ts = jnp.linspace(0.0, 3.0, 301)
    xi = jax.vmap(lambda t: both.xi(t, jnp.zeros(5)))(ts)
    assert np.all(np.abs(xi) <= 0.5 + 1e-12)
    with pytest.raises(ValueError, match="radius"):
        fatjax.ScaleParameter("radius").check(fatjax.Unicycle())


def test_perturbed_rolling_ball_study_runs(tmp_path):
    t1 = 0.5
    setup = fatjax.paper.rolling_ball(t1=t1)
    perturbations = (fatjax.RandomBias(0.05), fatjax.ScaleParameter("radius", 0.1))
    options = dict(key=jax.random.key(2), t1=t1, perturbations=perturbations)
    execution = fatjax.Execution(chunk_size=8, progress=False)
    result = fatjax.montecarlo(setup.system, setup.controller, None, 8, **options, execution=execution)
    assert result.n_failed == 0 and set(result.final_abs_quantiles()) == set(setup.system.state_names)
    low, high = fatjax.default_box(setup.system)
    assert np.all(result.x0 >= low) and np.all(result.x0 <= high)
    # The plant draws are part of the configuration.
    execution = fatjax.Execution(chunk_size=8, progress=False, out=tmp_path)
    fatjax.montecarlo(setup.system, setup.controller, None, 8, **options, execution=execution)
    with pytest.raises(ValueError, match="different configuration"):
        fatjax.montecarlo(
            setup.system,
            setup.controller,
            None,
            8,
            **options | {"perturbations": perturbations[:1]},
            execution=execution,
        )


@pytest.mark.parametrize(
    ("options", "error", "match"),
    [
        (dict(n=None), ValueError, "n "),
        (dict(n=0), ValueError, "n must be"),
        (dict(sampler=fatjax.Box([0.0, 0.0], [1.0, 1.0])), ValueError, "Box draws states of size 2"),
        (dict(sampler=fatjax.InitialStates(np.zeros((3, 3))), n=4), ValueError, "exceeds"),
        (dict(key=0), TypeError, "key"),
        (dict(t1=-1.0), ValueError, "t1"),
        (dict(chunk_size=0), ValueError, "chunk_size"),
        (dict(perturbations=(fatjax.ScaleParameter("radius"),)), ValueError, "radius"),
        (dict(retry="Kvaerno5"), TypeError, "retry"),
        (dict(solving=True), TypeError, "solving"),
        (dict(execution={"chunk_size": 8}), TypeError, "execution"),
    ],
)
def test_bad_arguments_are_refused_before_compiling(setup, options, error, match):
    with pytest.raises(error, match=match):
        study(setup, **options)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: fatjax.Box([0.0, 1.0], [1.0, 0.0]), "low <= high"),
        (lambda: fatjax.Gaussian([0.0, 1.0], -1.0), "std"),
        (lambda: fatjax.Grid([0.0, 0.0, 0.0], (0.0, 0.0), (1.0, 1.0), states=(0, 0)), "states"),
        (lambda: fatjax.Grid.default(fatjax.Unicycle(), [0.0, 0.0, 0.0], states=(0, 3)), "states"),
        (lambda: fatjax.InitialStates(np.zeros(3)), "x0s"),
        (lambda: fatjax.ScaleParameter("radius", 1.5), "spread"),
        (lambda: fatjax.default_box(fatjax.ControlAffine(lambda x: jnp.eye(3)[:, :2], 3, 2)), "no default box"),
    ],
)
def test_bad_samplers_are_refused(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_cli_json(capsys, tmp_path):
    argv = [
        "montecarlo",
        "unicycle",
        "--n",
        "16",
        "--t1",
        str(T1),
        "--chunk",
        "16",
        "--json",
        "--plot",
        str(tmp_path / "mc.png"),
    ]
    assert main(argv) == 0
    captured = capsys.readouterr()
    info = json.loads(captured.out)
    assert captured.err == ""  # no progress bar with --json
    for name in (
        "n",
        "n_failed",
        "devices",
        "converged_fraction",
        "final_abs_quantiles",
        "settling_time_quantiles",
        "throughput_traj_per_s",
        "seconds",
    ):
        assert name in info
    assert info["n"] == 16 and set(info["final_abs_quantiles"]["y"]) == {"p50", "p90", "p99"}
    assert info["lockstep"] is True and info["until_ci"] is None and info["cap"] == 16  # lockstep: the default
    low, high = info["converged_fraction_ci95"]
    assert 0 <= low <= info["converged_fraction"] <= high <= 1 and len(info["failed_fraction_ci95"]) == 2
    assert (tmp_path / "mc.png").stat().st_size > 0


def test_cli_grid_table_and_progress(capsys):
    assert main(["montecarlo", "unicycle", "--n", "16", "--t1", str(T1), "--chunk", "16", "--sampler", "grid"]) == 0
    captured = capsys.readouterr()
    assert "every state within tol at t1" in captured.out and "member/s" in captured.err
    assert captured.out.count("95 % interval") == 2  # the converged fraction's and the failed fraction's


def test_cli_table_csv_round_trip(capsys, tmp_path):
    path = tmp_path / "members.csv"
    argv = ["montecarlo", "unicycle", "--n", "16", "--t1", str(T1), "--chunk", "16", "--tol", "1", "--no-lockstep"]
    assert main([*argv, "--json", "--table", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["lockstep"] is False and info["n_failed"] == 0
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    assert len(rows) == info["n"] == 16
    assert list(rows[0]) == [
        "index",
        *(f"{part}_{name}" for part in ("x0", "final") for name in ("x", "y", "theta")),
        "final_error",
        "converged",
        "settling_time",
        "peak_input",
        "peak_dhat",
        "num_steps",
        "result",
        "retried",
    ]
    assert [int(row["index"]) for row in rows] == list(range(16))
    converged = np.array([int(row["converged"]) for row in rows])
    assert 0 < converged.mean() < 1  # tol = 1: some members in, some out
    assert converged.mean() == pytest.approx(info["converged_fraction"])
    final_error = np.array([float(row["final_error"]) for row in rows])
    np.testing.assert_array_equal(converged == 1, final_error < 1.0)
    assert {row["result"] for row in rows} == {"successful"}


def test_cli_table_npz_holds_the_csvs_values_exactly(capsys, tmp_path):
    argv = ["montecarlo", "unicycle", "--n", "8", "--t1", str(T1), "--chunk", "8", "--tol", "1", "--bias", "0.05"]
    for suffix in ("csv", "npz"):
        assert main([*argv, "--json", "--table", str(tmp_path / f"members.{suffix}")]) == 0
    capsys.readouterr()
    with open(tmp_path / "members.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    with np.load(tmp_path / "members.npz") as stored:  # no pickle needed: allow_pickle stays False
        columns = dict(stored)
    assert list(columns) == list(rows[0]) and all(len(column) == 8 for column in columns.values())
    assert columns["result"].dtype.kind == "U" and list(columns["result"]) == [row["result"] for row in rows]
    for name in ("final_error", "peak_input", "bias_x"):
        np.testing.assert_array_equal(columns[name], [float(row[name]) for row in rows])  # repr round-trips
    np.testing.assert_array_equal(columns["converged"], [row["converged"] == "1" for row in rows])


def test_table_lists_each_members_perturbation_parameters():
    from fatjax import _montecarlo

    t1 = 0.5
    setup = fatjax.paper.rolling_ball(t1=t1)
    perturbations = (
        fatjax.RandomBias(0.05),
        fatjax.RandomSinusoid(0.01, 2.0),
        fatjax.ScaleParameter("radius", 0.1),
        fatjax.RandomBias(0.02),
    )
    key = jax.random.key(3)
    options = dict(key=key, t1=t1, perturbations=perturbations)
    result = fatjax.montecarlo(
        setup.system, setup.controller, None, 12, **options, execution=fatjax.Execution(chunk_size=8, progress=False)
    )
    table = fatjax.export.table(result)
    names = setup.system.state_names
    extra = [
        *(f"bias1_{name}" for name in names),
        *(f"phase_{name}" for name in names),
        "scale_radius",
        *(f"bias2_{name}" for name in names),
    ]
    assert list(table)[-len(extra) :] == extra and list(fatjax.export.to_pandas(result).columns) == list(table)
    assert all(table[column].shape == (12,) for column in extra)
    # What each member's plant actually got, from montecarlo's own `_draw`.
    problem = types.SimpleNamespace(
        sampler=fatjax.Box.default(setup.system), system=setup.system, perturbations=perturbations
    )
    for index in (0, 5, 11):
        _, plant = _montecarlo._draw(problem, key, index)
        terms = jax.tree_util.tree_leaves(
            plant.disturbance, is_leaf=lambda node: isinstance(node, (fatjax.ConstantBias, fatjax.Sinusoid))
        )
        biases = [term.bias for term in terms if isinstance(term, fatjax.ConstantBias)]
        phases = [term.phase for term in terms if isinstance(term, fatjax.Sinusoid)]
        for column, drawn in (("bias1", biases[-2]), ("phase", phases[-1]), ("bias2", biases[-1])):
            np.testing.assert_array_equal([table[f"{column}_{name}"][index] for name in names], drawn)
        np.testing.assert_allclose(table["scale_radius"][index] * setup.system.radius, plant.radius, rtol=1e-15)
    # No perturbations, no extra columns.
    plain = fatjax.montecarlo(setup.system, setup.controller, None, 8, **options | {"perturbations": ()})
    assert plain.perturbation == {} and list(fatjax.export.table(plain))[-1] == "retried"


def test_cli_table_csv_has_the_perturbation_columns(capsys, tmp_path):
    path = tmp_path / "members.csv"
    argv = ["montecarlo", "unicycle", "--n", "8", "--t1", "0.5", "--chunk", "8", "--bias", "0.05", "--sinusoid", "0.01"]
    assert main([*argv, "--json", "--table", str(path)]) == 0
    capsys.readouterr()
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    states = ("x", "y", "theta")
    assert list(rows[0])[-6:] == [*(f"bias_{name}" for name in states), *(f"phase_{name}" for name in states)]
    bias = np.array([[float(row[f"bias_{name}"]) for name in states] for row in rows])
    phase = np.array([[float(row[f"phase_{name}"]) for name in states] for row in rows])
    assert bias.shape == (8, 3) and np.all(np.abs(bias) <= 0.05) and len(np.unique(bias)) == bias.size
    assert np.all((phase >= 0) & (phase < 2 * np.pi))


def test_cli_table_parquet_or_a_one_line_error(capsys, tmp_path):
    argv = ["montecarlo", "unicycle", "--n", "16", "--t1", str(T1), "--chunk", "16", "--json"]
    path = tmp_path / "members.parquet"
    if importlib.util.find_spec("pyarrow") is None or importlib.util.find_spec("pandas") is None:
        assert main([*argv, "--table", str(path)]) == 2
        captured = capsys.readouterr()
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1 and "--table" in lines[0] and "pyarrow" in lines[0] and captured.out == ""
        assert not path.exists()
        return
    import pandas as pd

    assert main([*argv, "--table", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    frame = pd.read_parquet(path)
    assert len(frame) == info["n"] and frame["converged"].mean() == pytest.approx(info["converged_fraction"])


def test_cli_until_ci_stops_below_the_cap(capsys):
    argv = ["montecarlo", "unicycle", "--n", "512", "--t1", str(T1), "--chunk", "16", "--until-ci", "0.2"]
    assert main([*argv, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    low, high = info["converged_fraction_ci95"]
    assert info["until_ci"] == 0.2 and info["cap"] == 512
    assert 16 <= info["n"] < 512 and info["n"] % 16 == 0  # a look after every 16 members
    assert (high - low) / 2 <= 0.2
    assert main(argv) == 0
    assert "sequential:" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["--n", "0"], "--n"),
        (["--n", "15", "--sampler", "grid"], "--sampler grid"),
        (["--n", "16", "--sampler", "latin"], "--sampler"),
        (["--n", "16", "--radius-spread", "0.1"], "--radius-spread"),
        (["--n", "16", "--tol", "-1"], "--tol"),
        (["--n", "16", "--sampler", "gauss", "--std", "1", "2"], "--std"),
        (["--chunk", "8"], "--n"),
        (["--n", "16", "--until-ci", "0.5"], "--until-ci"),
        (["--n", "16", "--until-ci", "0"], "--until-ci"),
        (["--n", "16", "--until-ci", "-0.1"], "--until-ci"),
        (["--n", "16", "--until-ci", "0.1", "--sampler", "grid"], "--until-ci"),
        (["--n", "16", "--table", "members.txt"], "--table"),
        (["--n", "16", "--table", "members"], "--table"),
        (["--n", "16", "--table", "no-such-folder/members.csv"], "--table"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(capsys, args, names, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["montecarlo", "unicycle", *args]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and names in lines[0]
    assert list(tmp_path.iterdir()) == []  # refused before any work: nothing written


def test_plots_return_their_axes(reference):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fatjax import plot

    _, axes = plt.subplots(1, 4)
    assert plot.region_of_attraction(reference, ax=axes[0]) is axes[0]
    assert plot.final_histogram(reference, ax=axes[1]) is axes[1]
    assert plot.convergence(reference, ax=axes[2]) is axes[2]
    assert plot.settling_times(reference, ax=axes[3]) is axes[3]
    # The CLI's grid study has this structure too, so this one need not compile again.
    grid = fatjax.Grid.default(fatjax.Unicycle(), [5.0, 5.0, np.pi], shape=(4, 4))
    mapped = study(fatjax.paper.unicycle(t1=T1), n=None, sampler=grid)
    assert mapped.n == 16
    axis = plot.region_of_attraction(mapped, color="settling", shape=grid.shape)
    assert axis.get_xlabel() == "x(0)"
    with pytest.raises(ValueError, match="cells"):
        plot.region_of_attraction(mapped, shape=(3, 3))
    plt.close("all")


def test_the_method_is_part_of_the_configuration(setup, tmp_path, capsys):
    """`--solver`, `--rtol`, `--atol`, `--pcoeff`, `--icoeff` go into the study's
    configuration: a resume with another method or step control is refused; a bad value
    is one line and exit 2."""
    argv = ["montecarlo", "unicycle", "--n", "8", "--chunk", "8", "--t1", "0.5", "--json", "--out", str(tmp_path)]
    method = ["--solver", "dopri8", "--rtol", "1e-5"]
    assert main([*argv, *method, "--pcoeff", "0", "--icoeff", "1"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n"] == 8
    config = json.loads((tmp_path / "config.json").read_text())["config"]
    assert config["solver"] == "Unrolled(Dopri8)" and config["rtol"] == 1e-5
    assert (config["pcoeff"], config["icoeff"]) == (0.0, 1.0)
    for changed in (["--solver", "tsit5", "--rtol", "1e-5", "--pcoeff", "0", "--icoeff", "1"], method):
        assert main([*argv, *changed]) == 2
        assert "different configuration" in capsys.readouterr().err
    for flag, value in (("--solver", "euler"), ("--icoeff", "0"), ("--pcoeff", "-1")):
        assert main([*argv, flag, value]) == 2
        assert flag in capsys.readouterr().err


def test_a_study_with_an_implicit_solver(setup):
    """An implicit solver runs as one program the compiler partitions (lineax refuses
    `shard_map`'s structures), and its members agree with the default
    explicit solver's to the tolerances both solve to."""
    import diffrax

    tight = dict(rtol=1e-9, atol=1e-11)
    implicit, explicit = (
        study(setup, 8, t1=1.0, options=fatjax.SolveOptions(solver, **tight)) for solver in (diffrax.Kvaerno5(), None)
    )
    assert np.all(implicit.result == 0)
    np.testing.assert_allclose(implicit.final_state, explicit.final_state, rtol=0, atol=1e-6)
