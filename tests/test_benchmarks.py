"""The benchmark suite as a smoke test: `benchmarks/run.py --smoke --json` runs to the end
and prints one record (the shape every benchmark's JSON has) with the keys the README and
the issue name. It checks that
the benchmarks run, not how fast (the numbers of a smoke run mean nothing). Parts whose
optional packages (the `bench` extra) are missing must say so instead of failing.

Set FATJAX_SKIP_BENCHMARK_SMOKE=1 to skip it (it takes a minute or two)."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import _common  # noqa: E402

RESULTS = os.path.join(ROOT, "benchmarks", "results")


def _script(name: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    """`python benchmarks/NAME ARGS` from the repository root, on the CPU; it must succeed."""
    done = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", name), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return done


@pytest.mark.skipif(os.environ.get("FATJAX_SKIP_BENCHMARK_SMOKE") == "1", reason="FATJAX_SKIP_BENCHMARK_SMOKE=1")
def test_run_smoke_json(tmp_path):
    done = _script("run.py", "--smoke", "--json", "--out", str(tmp_path), timeout=1200)
    record = json.loads(done.stdout)
    assert record["schema"] == _common.SCHEMA and record["benchmark"] == "results"
    assert record["machine"]["cores"] >= 1 and record["seconds"] > 0
    results = record["results"]
    for section in ("montecarlo", "scaling", "gradient", "compile", "mpc", "flops", "goals"):
        assert section in results, section
        assert "error" not in results[section], (section, results[section].get("error"), done.stderr[-4000:])
    montecarlo = results["montecarlo"]
    assert "speedup_vs_scipy" in montecarlo and "speedup_vs_plain_diffrax" in montecarlo
    if "skipped" not in montecarlo:
        assert montecarlo["speedup_vs_scipy"] > 0 and montecarlo["speedup_vs_plain_diffrax"] > 0
        control = montecarlo["raw"]["unicycle"]["rows"]["python-control input_output_response loop"]
        assert "traj_per_s" in control or "not installed" in control["skipped"]
    assert "grad_over_forward" in results["gradient"]
    assert {"batch_size", "basis_order", "state_dimension", "float_width"} <= set(results["scaling"])
    assert results["compile"]["simulate"]["second_call_new_values"]["compiles"] == 0
    assert "law_call_us" in results["mpc"]["fat"]
    assert "solve_ms_median" in results["mpc"]["mpc"] or "not installed" in results["mpc"]["mpc"]["skipped"]
    assert results["flops"]["counts"]["rhs"]["flops"] > 0
    assert set(results["goals"]) == {
        "montecarlo.speedup_vs_scipy",
        "montecarlo.speedup_vs_plain_diffrax",
        "gradient.grad_over_forward",
    }
    for name in ("results", "montecarlo", "scaling", "gradient", "compile", "mpc", "flops"):
        written = _common.load(str(tmp_path / f"{name}.json"))
        assert written["benchmark"] == name and written["command"].startswith("python benchmarks/run.py --smoke")
    assert _common.load(str(tmp_path / "results.json"))["results"]["goals"] == results["goals"]


def test_run_only_writes_its_parts(tmp_path):
    done = _script("run.py", "--smoke", "--only", "flops", "--out", str(tmp_path))
    assert "6. FLOPs" in done.stdout and "1. Monte-Carlo" not in done.stdout
    assert sorted(os.listdir(tmp_path)) == ["flops.json"]  # not results.json: not a whole run
    assert _common.load(str(tmp_path / "flops.json"))["results"]["counts"]["rhs"]["flops"] > 0


def test_noise_script_runs_and_plots_the_published_sweep(tmp_path):
    _script("noise.py", "--check-n", "32", "--out", str(tmp_path))
    agreement = _common.load(str(tmp_path / "noise.json"))["results"]["agreement"]
    assert agreement["n"] == 32 and len(agreement["rows"]) == 5
    assert all(0 <= row["fatjax"] <= 1 and 0 <= row["reference"] <= 1 for row in agreement["rows"])
    assert (tmp_path / "noise.png").stat().st_size > 0


def test_numba_steps_are_what_diffrax_tableaus_give(tmp_path):
    """The numba baseline's steps are written out from diffrax's tableaus (a generated block
    in the script, so that it runs without diffrax): the block is current, and a stale
    coefficient would be seen."""
    import _tableaus

    path = os.path.join(ROOT, "benchmarks", "numba_baseline.py")
    assert _tableaus.is_current(path)
    block = _tableaus.generated_block(path)
    assert "0.161 * k[0, i]" in block  # Tsit5's a_10, as a literal
    stale = tmp_path / "numba_baseline.py"
    with open(path) as file:
        stale.write_text(file.read().replace("0.161 * k[0, i]", "0.162 * k[0, i]", 1))
    assert not _tableaus.is_current(str(stale))


def test_numba_step_control_is_fatjaxs_default():
    """The numba baseline (which imports no fatjax) takes fatjax's default step control and
    tolerances, read from its source: numba is not a test dependency."""
    from fatjax import _defaults

    with open(os.path.join(ROOT, "benchmarks", "numba_baseline.py")) as file:
        source = file.read()
    assert re.search(r"^PCOEFF, ICOEFF = (.+)$", source, re.M).group(1) == f"{_defaults.PCOEFF}, {_defaults.ICOEFF}"
    constants = re.search(r"^T1, RTOL, ATOL, TOL, MAX_STEPS = (.+)$", source, re.M).group(1).split(", ")
    assert [float(c) for c in constants[1:3]] == [_defaults.RTOL, _defaults.ATOL]


@pytest.mark.parametrize("name", sorted(f for f in os.listdir(RESULTS) if f.endswith(".json") and f != "claims.json"))
def test_every_published_benchmark_file_is_one_record(name):
    """Every benchmark's JSON has one shape: what ran, where, when, at which commit, and its
    numbers under "results" (claims.json is the claims' own, each claim with its command,
    date and commit)."""
    record = _common.load(os.path.join(RESULTS, name))
    assert record["benchmark"] == name.removesuffix(".json")
    assert record["command"].startswith("python benchmarks/") and re.fullmatch(r"\d{4}-\d\d-\d\dT.*", record["date"])
    assert isinstance(record["results"], dict) and record["results"]


def test_a_file_of_another_shape_is_refused(tmp_path):
    loose = tmp_path / "loose.json"
    loose.write_text(json.dumps({"machine": {}, "rows": []}))
    with pytest.raises(ValueError, match="not a benchmark record"):
        _common.load(str(loose))
    record = _common.record("loose", {"rows": []}, 1.0)
    loose.write_text(json.dumps(record))
    assert _common.load(str(loose)) == record


def test_the_stabilized_method_is_second_order_and_stable_far_past_tsit5s_interval():
    """benchmarks/stabilized.py's RKC against closed forms: on `y' = -y` its error falls
    with the square of its evaluations (second order); on a linear system with eigenvalues
    down to -1e4 it is stable and accurate in fewer evaluations than Tsit5 would need for
    stability alone (1e4 / 3.5 steps on [0, 1], six evaluations each)."""
    import stabilized

    errors, evaluations = [], []
    for rtol in (1e-5, 1e-7):
        y, _, count = stabilized.rkc(lambda t, y: -y, np.ones(1), 1.0, rtol, rtol / 100)
        errors.append(abs(y[0] - np.exp(-1.0)))
        evaluations.append(count)
    order = np.log(errors[0] / errors[1]) / np.log(evaluations[1] / evaluations[0])
    assert 1.7 < order < 2.5 and errors[1] < 1e-5
    rates = -np.array([1.0, 100.0, 1e4])
    y, _, count = stabilized.rkc(lambda t, y: rates * y, np.ones(3), 1.0, 1e-6, 1e-8)
    np.testing.assert_allclose(y, np.exp(rates), atol=2e-5)
    assert count < 6 * 1e4 / 3.5 / 2  # half of what stability alone costs Tsit5


def test_the_work_precision_choice_serves_both_plants():
    """benchmarks/work_precision.py's choice for one default: among the configurations
    paired on both plants, the one whose slower plant is cheapest. One that halves one
    plant's time and slows the other loses to one a little faster on both, although its mean
    ratio is lower; with nothing faster on both the bar stays. Candidates for both plants
    are only those at least as accurate as the bar on each, by both measures."""
    import work_precision

    bar = work_precision.DEFAULT

    def paired(*rows):
        return {
            plant: [
                {"method": m, "control": "PI", "rtol": 1e-5, "median_ratio": by[plant]} for m, by in rows if plant in by
            ]
            for plant in ("a", "b")
        }

    halves_a = ("halves-a", {"a": 0.5, "b": 1.2})
    little = ("little", {"a": 0.95, "b": 0.9})
    one_plant = ("one-plant", {"a": 0.1})
    choice = work_precision.choose(paired(halves_a, little, one_plant))
    assert choice == {"both": {"method": "little", "control": "PI", "rtol": 1e-5}, "slower_plant_ratio": 0.95}
    choice = work_precision.choose(paired(halves_a, ("slower", {"a": 0.9, "b": 1.05})))
    assert choice["both"] == dict(zip(("method", "control", "rtol"), bar)) and choice["slower_plant_ratio"] == 1.0

    def row(plant, method, error, misclassified=0):
        us = 100.0 if method == bar[0] else 10.0
        fields = {"method": method, "control": "PI" if method != bar[0] else bar[1], "rtol": bar[2]}
        return {
            "system": plant,
            **fields,
            "us_per_member": us,
            "max_final_error_difference": error,
            "misclassified": misclassified,
            "failed": 0,
        }

    rows = [
        row("a", bar[0], 1e-6),
        row("b", bar[0], 1e-5),
        row("a", "good", 1e-6),
        row("b", "good", 1e-5),
        row("a", "inaccurate", 2e-6),
        row("b", "inaccurate", 1e-5),
        row("a", "misclassifies", 1e-6),
        row("b", "misclassifies", 1e-5, misclassified=1),
    ]
    slower = work_precision._slower_plant(work_precision._key_ratios(rows))
    assert slower == {bar: 1.0, ("good", "PI", bar[2]): 0.1}
