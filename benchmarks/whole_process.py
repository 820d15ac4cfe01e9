"""Whole-process times: what a user waits for, from typing the command to its answer.

    python benchmarks/whole_process.py [--quick | --smoke] [--out DIR]

Each row is one fresh interpreter, timed by wall clock from here (imports, JAX start-up or
numba's JIT, compile, the run, printing), one after another on the same machine:

- (a) `fatjax montecarlo unicycle --n 20000 --json` with its defaults (one CPU device per
  core, lockstep, JAX's persistent compilation cache), twice on a fresh cache folder
  (`FATJAX_CACHE_DIR`): the first run compiles and fills it, the second loads from it; and
  once with `--cpu-devices 1 --no-lockstep`, the defaults before they changed.
- (b) benchmarks/numba_baseline.py on the same 20,000 members (drawn with JAX by
  `fatjax.initial_states`, imports included), twice: once with an empty numba cache
  (`NUMBA_CACHE_DIR` a fresh folder: numba compiles), once with that cache filled
  (`cache=True`: it loads the compiled code instead).
- (c) `fatjax montecarlo unicycle --n 4000 --json` (with the cache (a) left, and without a
  cache) against a plain
  `jax.vmap(diffrax.diffeqsolve)` script of the same loop on the same 4,000 members:
  benchmarks/baselines.py's `_plain_diffrax` (diffrax's Tsit5, PID, the 101-point save grid,
  one call over all members on one device), run by this file as a child
  (`--child-plain N`).

- (d) (a)'s second run and (b)'s second again, in turn, three times (`--quick`,
  `--smoke`: once), with the ratio of each round and their median: one row of each is a
  single sample of a noisy machine.

The statistics each child reports (converged fraction, final-error quantiles) are checked
against fatjax's for the same members. `--quick`: 4,000 and 1,000 members; `--smoke`: 64 and 32.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def _fatjax_command() -> list[str]:
    """The `fatjax` console script of this interpreter's environment, else `python -m fatjax`."""
    script = os.path.join(os.path.dirname(sys.executable), "fatjax")
    if os.path.exists(script):
        return [script]
    found = shutil.which("fatjax")
    return [found] if found else [sys.executable, "-m", "fatjax"]


def _timed_process(label: str, command: list[str], env: dict | None = None, timeout: float = 1800) -> dict:
    """Run `command` in a fresh process; its wall time and the JSON object it prints last."""
    environment = dict(os.environ, **(env or {}))
    print(f"[whole_process] {label}: {' '.join(command)}", file=sys.stderr, flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=environment, timeout=timeout, cwd=HERE)
    wall = time.perf_counter() - start
    shown = ["python" if c == sys.executable else os.path.basename(c) if os.path.isabs(c) else c for c in command]
    row = {"command": " ".join(shown), "wall_s": wall, "load_average_before": load}
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines()
        row["error"] = lines[-1] if lines else f"exit {done.returncode}"
        return row
    text = done.stdout.strip()
    try:
        row["child"] = json.loads(text)  # the fatjax CLI prints one indented object
    except json.JSONDecodeError:
        row["child"] = json.loads(text.splitlines()[-1])
    print(f"[whole_process] {label}: {wall:.1f} s", file=sys.stderr, flush=True)
    return row


def _fatjax_row(label, n, *extra, cache: str = "off") -> dict:
    command = [*_fatjax_command(), "montecarlo", "unicycle", "--n", str(n), "--json", *extra]
    row = _timed_process(label, command, env={"FATJAX_CACHE_DIR": cache})
    row["compilation_cache"] = cache != "off"
    child = row.get("child")
    if child:
        row["members"] = n
        row["in_study_s"] = child.get("seconds", float("nan"))  # the montecarlo call: compile + run
        row["compile_s"] = child.get("compile_seconds", float("nan"))
        row["outside_study_s"] = row["wall_s"] - row["in_study_s"]  # imports, JAX start-up, printing
        row["traj_per_s_whole"] = n / row["wall_s"]
    return row


def _numba_row(label, n, cache_dir) -> dict:
    script = os.path.join(HERE, "numba_baseline.py")
    row = _timed_process(label, [sys.executable, script, "--n", str(n), "--json"], env={"NUMBA_CACHE_DIR": cache_dir})
    child = row.get("child")
    if child:
        row["members"] = n
        row["compile_s"] = child["seconds"]["compile_or_cache_load"]
        row["in_study_s"] = child["seconds"]["compile_or_cache_load"] + child["seconds"]["run"]
        row["outside_study_s"] = row["wall_s"] - row["in_study_s"]
        row["traj_per_s_whole"] = n / row["wall_s"]
    return row


def _plain_row(label, n) -> dict:
    row = _timed_process(label, [sys.executable, os.path.abspath(__file__), "--child-plain", str(n)])
    child = row.get("child")
    if child:
        row["members"] = n
        row["compile_s"] = child["seconds"]["compile"]
        row["in_study_s"] = child["seconds"]["draw_x0"] + child["seconds"]["compile"] + child["seconds"]["run"]
        row["outside_study_s"] = row["wall_s"] - row["in_study_s"]
        row["traj_per_s_whole"] = n / row["wall_s"]
    return row


def child_plain(n: int, seed: int = 0) -> dict:
    """The plain-diffrax script: benchmarks/baselines.py's `_plain_diffrax` of the unicycle
    loop, one call over all `n` members (its compile timed apart: lowered and compiled first)."""
    start = time.perf_counter()
    import jax

    jax.config.update("jax_enable_x64", True)
    import _common
    import baselines  # sets one CPU device per core; the plain call runs on the first
    import jax.numpy as jnp
    import numpy as np

    imported = time.perf_counter()
    x0s = _common.draw_unicycle_x0s(n, seed)
    drawn = time.perf_counter()
    jax_field, _ = baselines._unicycle_fields()
    plain = baselines._plain_diffrax(jax_field, 3)
    x0s = jnp.asarray(x0s)
    compiled, compile_s = _common.timed(lambda: plain.lower(x0s).compile())  # what the first call would compile
    (final, steps), run = _common.timed(lambda: compiled(x0s))
    final, steps = np.asarray(final), np.asarray(steps)
    successful = np.all(np.isfinite(final), axis=1) & (steps < 20_000)
    return {
        **_common.unicycle_statistics(final, successful, steps),
        "seconds": {
            "import": imported - start,
            "draw_x0": drawn - imported,
            "compile": compile_s,
            "run": run,
            "in_process_total": time.perf_counter() - start,
        },
    }


def _agreement(mine: dict, theirs: dict) -> dict:
    """One child's statistics against fatjax's on the same members."""
    rel, outside = 0.0, 0
    for state, qs in theirs["final_abs_quantiles"].items():
        for q, value in qs.items():
            difference = abs(mine["final_abs_quantiles"][state][q] - value)
            rel = max(rel, difference / max(abs(value), 1e-6))
            # fatjax's default (lockstep) moves each member within the solver's tolerance,
            # which the closed loop amplifies to about 1e-5 in the final state.
            outside += difference > 1e-3 * abs(value) + 1e-4
    n = theirs["n"]
    converged_diff = abs(mine["n_converged"] - theirs["n_converged"])
    return {
        "converged_fraction": {"fatjax": theirs["converged_fraction"], "other": mine["converged_fraction"]},
        "n_converged_diff": converged_diff,
        "failed": {"fatjax": theirs["n_failed"], "other": mine["n_failed"]},
        "final_abs_quantiles_max_rel_diff": rel,
        # The same members: only the solvers' rounding separates them.
        "agree": bool(converged_diff <= max(1, n // 1000) and not outside and mine["n_failed"] == theirs["n_failed"]),
    }


def run(quick: bool = False, smoke: bool = False) -> dict:
    import _common

    big, small = (64, 32) if smoke else (4000, 1000) if quick else (20_000, 4000)
    rows, alternating = {}, None
    with (
        tempfile.TemporaryDirectory(prefix="fatjax-cache-") as cache,
        tempfile.TemporaryDirectory(prefix="numba-cache-") as numba_cache,
    ):
        rows["fatjax CLI, run 1"] = _fatjax_row("fatjax run 1", big, cache=cache)
        rows["fatjax CLI, run 2 (warm caches)"] = _fatjax_row("fatjax run 2", big, cache=cache)
        # The same compiled chunk program: what a user's second study of another size costs.
        rows[f"fatjax CLI, n = {small}"] = _fatjax_row(f"fatjax n={small}", small, cache=cache)
        rows["fatjax CLI --cpu-devices 1 --no-lockstep"] = _fatjax_row(
            "fatjax old defaults", big, "--cpu-devices", "1", "--no-lockstep"
        )
        if _common.have("numba"):
            rows["numba script, empty cache (compiles)"] = _numba_row("numba cold", big, numba_cache)
            rows["numba script, cache filled (cache=True)"] = _numba_row("numba warm", big, numba_cache)
        else:
            rows["numba script"] = _common.skipped("numba")
        rows[f"fatjax CLI, n = {small}, no cache"] = _fatjax_row(f"fatjax n={small}, no cache", small)
        rows[f"plain vmap(diffeqsolve) script, n = {small}"] = _plain_row(f"plain n={small}", small)
        if _common.have("numba"):
            alternating = _alternate(big, cache, numba_cache, rounds=1 if quick or smoke else 3)

    out = {"members": big, "members_small": small, "machine": _common.machine(), "rows": rows}
    fat1, fat2 = rows["fatjax CLI, run 1"], rows["fatjax CLI, run 2 (warm caches)"]
    warm = rows.get("numba script, cache filled (cache=True)", {})
    cold = rows.get("numba script, empty cache (compiles)", {})
    ratios = {}
    if "child" in fat2 and "child" in warm:
        ratios["wall of fatjax run 2 / numba, cache filled"] = fat2["wall_s"] / warm["wall_s"]
        ratios["wall of fatjax run 2 / numba, empty cache"] = fat2["wall_s"] / cold["wall_s"]
        ratios["wall of fatjax run 1 / numba, empty cache"] = fat1["wall_s"] / cold["wall_s"]
        old = rows["fatjax CLI --cpu-devices 1 --no-lockstep"]
        if "child" in old:
            ratios["wall of fatjax old defaults / numba, cache filled"] = old["wall_s"] / warm["wall_s"]
        out["numba_vs_fatjax"] = _agreement(warm["child"], fat2["child"])
    small_fat, plain = rows[f"fatjax CLI, n = {small}"], rows[f"plain vmap(diffeqsolve) script, n = {small}"]
    if "child" in small_fat and "child" in plain:
        ratios[f"wall of plain diffrax script / fatjax, n = {small}"] = plain["wall_s"] / small_fat["wall_s"]
        cold_small = rows[f"fatjax CLI, n = {small}, no cache"]
        if "child" in cold_small:
            ratios[f"wall of plain diffrax script / fatjax without cache, n = {small}"] = (
                plain["wall_s"] / cold_small["wall_s"]
            )
        out["plain_vs_fatjax"] = _agreement(plain["child"], small_fat["child"])
    if "child" in fat1 and "child" in fat2:
        out["fatjax_run_1_vs_2_same_statistics"] = (
            fat1["child"]["final_abs_quantiles"] == fat2["child"]["final_abs_quantiles"]
            and fat1["child"]["n_converged"] == fat2["child"]["n_converged"]
        )
    if alternating is not None:
        out["alternating"] = alternating
        ratios["median over alternating rounds of fatjax warm / numba cached"] = alternating["median_ratio"]
    out["ratios"] = ratios
    return out


def _alternate(n: int, cache: str, numba_cache: str, rounds: int) -> dict:
    """The headline pair again, `rounds` times in turn (fatjax with its warm cache, then
    numba from its cache): one run of each moved by 1.3x to 2.3x between two whole runs
    of this script on this shared machine, so the ratio is also given as the median of
    rounds a few seconds apart."""
    fatjax_s, numba_s = [], []
    for r in range(rounds):
        fatjax_s.append(_fatjax_row(f"alternating {r + 1}: fatjax", n, cache=cache)["wall_s"])
        numba_s.append(_numba_row(f"alternating {r + 1}: numba", n, numba_cache)["wall_s"])
    ratios = [f / m for f, m in zip(fatjax_s, numba_s)]
    return {
        "fatjax_wall_s": fatjax_s,
        "numba_wall_s": numba_s,
        "ratios": ratios,
        "median_ratio": statistics.median(ratios),
    }


def print_table(results: dict) -> None:
    m = results["machine"]
    print(
        f"whole process, wall clock, fresh interpreters one after another ({m['cores']} cores, load average "
        f"{m.get('load_average', float('nan')):.1f} at the start)"
    )
    print(
        f"  {'what':<46} {'members':>7} {'wall s':>7} {'in study s':>10} {'compile s':>9} {'traj/s whole':>12} "
        f"{'load':>5}"
    )
    for label, row in results["rows"].items():
        if "skipped" in row or "error" in row:
            print(f"  {label:<46} {row.get('skipped') or row.get('error')}")
            continue
        print(
            f"  {label:<46} {row['members']:>7} {row['wall_s']:>7.1f} {row['in_study_s']:>10.1f} "
            f"{row['compile_s']:>9.2f} {row['traj_per_s_whole']:>12.0f} {row['load_average_before'] or 0:>5.1f}"
        )
    for label, ratio in results["ratios"].items():
        print(f"  {label}: {ratio:.2f} (above 1: the second is faster)")
    for name in ("numba_vs_fatjax", "plain_vs_fatjax"):
        if name in results:
            check = results[name]
            fractions = check["converged_fraction"]
            print(
                f"  statistics, {name.replace('_', ' ')}: converged {fractions['other']:.4f} against "
                f"{fractions['fatjax']:.4f} ({check['n_converged_diff']} members apart), final-error quantiles "
                f"within {check['final_abs_quantiles_max_rel_diff']:.1e} relative: "
                f"{'agree' if check['agree'] else 'DISAGREE'}"
            )


def main():
    if len(sys.argv) == 3 and sys.argv[1] == "--child-plain":
        json.dump(child_plain(int(sys.argv[2])), sys.stdout)
        sys.stdout.write("\n")
        return
    import _common

    _common.script_main(__doc__, run, print_table, "whole_process.json")


if __name__ == "__main__":
    main()
