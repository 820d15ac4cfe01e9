"""Whole-process times and accuracy: what a user waits for, from typing the command to its
answer, and how right that answer is.

    python benchmarks/whole_process.py [--quick | --smoke] [--out DIR]

Each row is one fresh interpreter, timed by wall clock from here (imports, JAX start-up or
numba's JIT, compile, the run, printing), one after another on the same machine, for each
of the paper's plants (unicycle: 20,000 members; rolling ball: 4,000; `--quick` 4,000 and
1,000, `--smoke` 64 and 32), all on the same members (`fatjax.initial_states`, seed 0):

- `fatjax montecarlo SYSTEM --n N --json --table F.npz` with its defaults (one CPU device per
  core, lockstep, JAX's persistent compilation cache), twice on a fresh cache folder
  (`FATJAX_CACHE_DIR`): the first run compiles and fills it, the second loads from it;
  then the same with `--solver NAME --rtol R --atol A --pcoeff P --icoeff I` for Tsit5
  at 1e-6 with diffrax's I step control (the defaults before the PI controller) and the
  plant's candidates from the work-precision diagram (`CANDIDATES`), where they differ from
  the defaults;
- benchmarks/numba_baseline.py (all cores; the members drawn here and handed over as a
  file, so that its process imports numba and numpy, not JAX, as a numba user's would)
  with each of those configurations that it has (Tsit5 and Dopri8, either step control):
  each with its numba cache filled, and each method's first one also with an empty cache (it
  compiles; the tolerances are arguments, so a method compiles once);
- fatjax's defaults and numba's Tsit5 again, in turn, three times (`--quick`, `--smoke`:
  once), and the median of their ratios: one row of each is a single sample of a noisy
  machine.

Accuracy, as a study reports it: every member's final error `max_j |error_j(x(t1))|`
(the study's own `--table`, numba's `--errors`) against a tight reference of the same
members (numba's Dopri8 at rtol 1e-12, atol 1e-14, itself checked against diffrax's
Dopri8 at the same tolerances on the first 64 members): the largest difference, and how
many members a `tol = 1e-2` decision puts on the other side.

The ratios (above 1: numba is faster), for each fatjax configuration:
- against numba's Tsit5 at 1e-6 with fatjax's default step control (PI): the time to an
  answer at least as accurate (compare the rows' accuracy);
- against numba running the same method and tolerances: what the implementation costs.

At the size of the README's headline study (the unicycle, 100,000 members; not with
`--quick` or `--smoke`), time only: numba's Tsit5, fatjax's defaults and fatjax's Dopri8 at
1e-5 in turn, twice, with warm caches (their accuracy is their rows' at 20,000): where
start-up weighs less, what the method buys.

Also timed: a plain `jax.vmap(diffrax.diffeqsolve)` script of the unicycle loop (diffrax's
Tsit5, PID, the 101-point save grid, one call over all members on one device,
benchmarks/baselines.py's `_plain_diffrax`), run by this file as a child (`--child-plain
N`), against `fatjax montecarlo unicycle` on the same members.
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
from typing import NamedTuple

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import _common  # noqa: E402  (no JAX: the numba rows' members come from a file)

from fatjax import _defaults as fatjax_defaults  # noqa: E402  (plain values, no JAX)

TOL = 1e-2


class Method(NamedTuple):
    """A configuration the CLI names: `--solver`, `--rtol`, `--atol`, `--pcoeff`, `--icoeff`
    (fatjax's PI step control unless `pcoeff`, `icoeff` say otherwise)."""

    solver: str
    rtol: float
    atol: float
    pcoeff: float = fatjax_defaults.PCOEFF
    icoeff: float = fatjax_defaults.ICOEFF

    @property
    def name(self) -> str:
        integral = (self.pcoeff, self.icoeff) == (0.0, 1.0)
        control = "I" if integral else f"PI {self.pcoeff:g},{self.icoeff:g}"
        return f"{self.solver}/{self.rtol:g}/{self.atol:g}/{control}"

    def flags(self) -> list[str]:
        return [
            *("--solver", self.solver, "--rtol", f"{self.rtol:g}", "--atol", f"{self.atol:g}"),
            *("--pcoeff", f"{self.pcoeff:g}", "--icoeff", f"{self.icoeff:g}"),
        ]


TSIT5 = Method("tsit5", 1e-6, 1e-8)  # fatjax's defaults, and numba's peer: the done-when's Tsit5 at 1e-6
TSIT5_I = Method("tsit5", 1e-6, 1e-8, pcoeff=0.0, icoeff=1.0)  # diffrax's step control, the defaults before
DEFAULTS = Method(fatjax_defaults.SOLVER, fatjax_defaults.RTOL, fatjax_defaults.ATOL)  # what the CLI runs unasked
NUMBA_METHODS = ("tsit5", "dopri8")
# Per plant, the configurations the work-precision diagram (benchmarks/work_precision.py,
# section 7) found cheapest at each accuracy bar, where they are not the defaults (Tsit5
# with PI at 1e-6 is the ball's at both): at least as accurate as the defaults (the
# unicycle's Dopri8 at 1e-5), and at least as accurate as numba's Tsit5 ensemble with the I
# controller (the unicycle's Dopri8 at 1e-4).
CANDIDATES = {"unicycle": [Method("dopri8", 1e-5, 1e-7), Method("dopri8", 1e-4, 1e-6)]}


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
    done, wall = _common.timed(
        lambda: subprocess.run(command, capture_output=True, text=True, env=environment, timeout=timeout, cwd=HERE)
    )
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


def _accuracy(errors: np.ndarray, reference: np.ndarray) -> dict:
    """Final errors against the reference's: the largest difference over the members both
    solved, the members a `TOL` decision puts on the other side, and the failed."""
    ok = np.isfinite(errors)
    difference = np.abs(errors[ok] - reference[ok])
    return {
        "max_final_error_difference": float(np.max(difference)) if ok.any() else None,
        "misclassified": int(np.sum((errors < TOL) != (reference < TOL))),
        "failed": int(np.sum(~ok)),
    }


def _montecarlo_command(system: str, n: int, solver: Method) -> list[str]:
    """`fatjax montecarlo SYSTEM --n N --json`, with the method's flags where it is not the defaults."""
    command = [*_fatjax_command(), "montecarlo", system, "--n", str(n), "--json"]
    return command if solver == DEFAULTS else command + solver.flags()


def _fatjax_row(label, system, n, solver, reference, scratch, *, cache: str = "off") -> dict:
    # numpy's binary table, as numba's script writes its errors: a 20,000-row CSV would add
    # about 0.3 s of number formatting to fatjax's side only.
    table = os.path.join(scratch, "table.npz")
    command = [*_montecarlo_command(system, n, solver), "--table", table]
    row = _timed_process(label, command, env={"FATJAX_CACHE_DIR": cache})
    child = row.get("child")
    if child:
        row |= {
            "members": n,
            "solver": list(solver),
            "compilation_cache": cache != "off",
            "in_study_s": child.get("seconds", float("nan")),  # the montecarlo call: compile + run
            "compile_s": child.get("compile_seconds", float("nan")),
            "traj_per_s_whole": n / row["wall_s"],
        }
        if reference is not None:
            with np.load(table) as columns:
                row["accuracy"] = _accuracy(columns["final_error"], reference)
        row["outside_study_s"] = row["wall_s"] - row["in_study_s"]  # imports, JAX start-up, printing
    return row


def _numba_command(system, x0s, solver, errors) -> list[str]:
    """The numba script on the members in the file `x0s` (drawn here, so that its process
    imports no JAX)."""
    script = os.path.join(HERE, "numba_baseline.py")
    return [
        *(sys.executable, script, "--system", system, "--x0s", x0s, "--method", solver.solver),
        *("--rtol", repr(solver.rtol), "--atol", repr(solver.atol)),
        *("--pcoeff", repr(solver.pcoeff), "--icoeff", repr(solver.icoeff), "--errors", errors, "--json"),
    ]


def _numba_row(label, system, n, solver, reference, scratch, cache_dir) -> dict:
    errors = os.path.join(scratch, "errors.npy")
    x0s = os.path.join(scratch, "x0s.npy")
    row = _timed_process(label, _numba_command(system, x0s, solver, errors), env={"NUMBA_CACHE_DIR": cache_dir})
    child = row.get("child")
    if child:
        child.pop("cache_dir", None)  # a temporary folder, gone once the benchmark ends
        seconds = child["seconds"]
        row |= {
            "members": n,
            "solver": list(solver),
            "compile_s": seconds["compile_or_cache_load"],
            "in_study_s": seconds["compile_or_cache_load"] + seconds["run"],
            "traj_per_s_whole": n / row["wall_s"],
            "accuracy": _accuracy(np.load(errors), reference),
        }
        row["outside_study_s"] = row["wall_s"] - row["in_study_s"]
    return row


def _reference(system, n, scratch) -> tuple[np.ndarray, dict]:
    """numba's Dopri8 at rtol 1e-12 on every member, and its check against diffrax's (its
    numba cache apart, so that the timed rows' first runs compile)."""
    path = os.path.join(scratch, "reference.npy")
    with tempfile.TemporaryDirectory(prefix="numba-cache-") as cache:
        command = _numba_command(system, os.path.join(scratch, "x0s.npy"), Method("dopri8", 1e-12, 1e-14), path)
        row = _timed_process("reference", command, env={"NUMBA_CACHE_DIR": cache})
    if "error" in row:
        raise RuntimeError(f"the reference failed: {row['error']}")
    reference = np.load(path)
    check = _diffrax_check(system, reference[:64], scratch)
    return reference, {"failed": int(np.sum(~np.isfinite(reference))), "vs_diffrax_dopri8": check}


def _diffrax_check(system, reference, scratch) -> dict:
    """The reference's first members against diffrax's Dopri8 (not unrolled) at the same
    tolerances, solved by `fatjax.simulate` one by one: an independent solver of the same loop."""
    import diffrax
    import jax
    import jax.numpy as jnp

    import fatjax

    setup = fatjax.zoo.SETUPS[system]()
    x0s = jnp.asarray(np.load(os.path.join(scratch, "x0s.npy"))[: len(reference)])
    options = fatjax.SolveOptions(diffrax.Dopri8(), rtol=1e-12, atol=1e-14, max_steps=2_000_000)
    final = jax.jit(
        jax.vmap(lambda x0: fatjax.simulate(setup.system, setup.controller, x0, setup.t1, n_points=2, options=options))
    )(x0s)
    errors = np.max(np.abs(np.asarray(setup.system.error(final.final_state))), axis=-1)
    return {"members": len(reference), "max_final_error_difference": float(np.max(np.abs(errors - reference)))}


def _plain_row(label, n) -> dict:
    row = _timed_process(label, [sys.executable, os.path.abspath(__file__), "--child-plain", str(n)])
    child = row.get("child")
    if child:
        seconds = child["seconds"]
        row["members"] = n
        row["compile_s"] = seconds["compile"]
        row["in_study_s"] = seconds["draw_x0"] + seconds["compile"] + seconds["run"]
        row["outside_study_s"] = row["wall_s"] - row["in_study_s"]
        row["traj_per_s_whole"] = n / row["wall_s"]
    return row


def child_plain(n: int, seed: int = 0) -> dict:
    """The plain-diffrax script: benchmarks/baselines.py's `_plain_diffrax` of the unicycle
    loop, one call over all `n` members (its compile timed apart: lowered and compiled first)."""
    start = time.perf_counter()
    import jax

    jax.config.update("jax_enable_x64", True)
    import baselines  # sets one CPU device per core; the plain call runs on the first
    import jax.numpy as jnp

    imported = time.perf_counter()
    x0s = _common.draw_x0s("unicycle", n, seed)
    drawn = time.perf_counter()
    jax_field, _ = baselines._unicycle_fields()
    plain = baselines._plain_diffrax(jax_field, 3)
    x0s = jnp.asarray(x0s)
    compiled, compile_s = _common.timed(lambda: plain.lower(x0s).compile())  # what the first call would compile
    (final, steps), run = _common.timed(lambda: compiled(x0s))
    final, steps = np.asarray(final), np.asarray(steps)
    successful = np.all(np.isfinite(final), axis=1) & (steps < 20_000)
    return {
        **_common.member_statistics(("x", "y", "theta"), (False, False, True), final, successful, steps),
        "seconds": {
            "import": imported - start,
            "draw_x0": drawn - imported,
            "compile": compile_s,
            "run": run,
            "in_process_total": time.perf_counter() - start,
        },
    }


def _plant(system, n, rounds, scratch) -> dict:
    """Every row of one plant, and its ratios: for each configuration (the defaults,
    Tsit5 at 1e-6, the plant's candidates from the work-precision diagram), fatjax against
    numba's Tsit5 and against numba running the same method and tolerances."""

    default = DEFAULTS
    solvers = list(dict.fromkeys([default, TSIT5, TSIT5_I, *CANDIDATES.get(system, ())]))
    with (
        tempfile.TemporaryDirectory(prefix="fatjax-cache-") as cache,
        tempfile.TemporaryDirectory(prefix="numba-cache-") as numba_cache,
    ):
        np.save(os.path.join(scratch, "x0s.npy"), _common.draw_x0s(system, n))  # fatjax's members 0..n-1
        reference, reference_check = _reference(system, n, scratch)
        fat = lambda label, solver: _fatjax_row(label, system, n, solver, reference, scratch, cache=cache)  # noqa: E731
        peer = lambda label, solver: _numba_row(label, system, n, solver, reference, scratch, numba_cache)  # noqa: E731
        rows, mine, theirs = {}, {}, {}
        for solver in solvers:
            label = f"fatjax {solver.name}{' (the defaults)' if solver == default else ''}"
            rows[f"{label}, run 1 (compiles, fills the cache)"] = fat(f"{label}, run 1", solver)
            mine[solver] = rows[f"{label}, run 2 (warm caches)"] = fat(f"{label}, run 2", solver)
        compiled = set()  # numba's methods in its cache (its tolerances are arguments, not compiled in)
        for solver in solvers:
            if solver.solver in NUMBA_METHODS:
                label = f"numba {solver.name}"
                if solver.solver not in compiled:
                    rows[f"{label}, empty cache (compiles)"] = peer(f"{label}, cold", solver)
                    compiled.add(solver.solver)
                theirs[solver] = rows[f"{label}, cache filled"] = peer(f"{label}, warm", solver)
        # The done-when's ratio: the defaults against numba's Tsit5 (a candidate is one row).
        alternating = _alternate(
            lambda: fat(f"alternating: fatjax {default.name}", default),
            lambda: peer("alternating: numba", TSIT5),
            rounds,
        )
    ratios = {}
    for solver, row in mine.items():
        pairs = {f"numba {TSIT5.name} (the time to the answer)": theirs.get(TSIT5)}
        if solver != TSIT5:
            pairs[f"numba {solver.name} (the same method)"] = theirs.get(solver)
        for label, other in pairs.items():
            if other is not None and "child" in row and "child" in other:
                ratios[f"fatjax {solver.name}, run 2 / {label}"] = row["wall_s"] / other["wall_s"]
    ratios[f"median over alternating rounds of fatjax {default.name} / numba tsit5"] = alternating["median_ratio"]
    return {
        "members": n,
        "solvers": [list(solver) for solver in solvers],
        "reference": reference_check,
        "rows": rows,
        "alternating": alternating,
        "ratios": ratios,
    }


SCALE = 100_000  # members: the README's headline unicycle study, where the method outweighs start-up


def _at_scale(n: int, rounds: int, scratch: str) -> dict:
    """The unicycle at `n` members, time only (each configuration's accuracy is its row at
    the smaller size, the same method and tolerances): numba's Tsit5, fatjax's defaults and
    fatjax's Dopri8 at 1e-5, in turn, `rounds` times, every cache filled first by a small
    study of the same programs (they do not depend on `n`)."""
    members = _common.draw_x0s("unicycle", n)
    errors = os.path.join(scratch, "errors-scale.npy")
    fatjax_solvers = (DEFAULTS, CANDIDATES["unicycle"][0])

    def commands(size: int) -> dict[str, tuple[list[str], dict]]:
        x0s = os.path.join(scratch, f"x0s-{size}.npy")
        np.save(x0s, members[:size])
        out = {"numba": (_numba_command("unicycle", x0s, TSIT5, errors), {"NUMBA_CACHE_DIR": numba_cache})}
        for solver in fatjax_solvers:
            out[f"fatjax {solver.name}"] = (_montecarlo_command("unicycle", size, solver), {"FATJAX_CACHE_DIR": cache})
        return out

    with (
        tempfile.TemporaryDirectory(prefix="fatjax-cache-") as cache,
        tempfile.TemporaryDirectory(prefix="numba-cache-") as numba_cache,
    ):
        for label, (command, env) in commands(2048).items():
            _timed_process(f"at scale, filling {label}'s cache", command, env=env)
        timed = commands(n)
        seconds = {label: [] for label in timed}
        for _ in range(rounds):
            for label, (command, env) in timed.items():
                seconds[label].append(_timed_process(f"at scale: {label}", command, env=env)["wall_s"])
    numba = seconds.pop("numba")
    ratios = {label: [f / m for f, m in zip(times, numba, strict=True)] for label, times in seconds.items()}
    return {
        "members": n,
        "numba_tsit5_wall_s": numba,
        "fatjax_wall_s": seconds,
        "median_ratios": {label: statistics.median(values) for label, values in ratios.items()},
    }


def _alternate(fatjax_run, numba_run, rounds: int) -> dict:
    """The headline pair again, `rounds` times in turn: one run of each moved by 1.3x to
    2.3x between two whole runs of this script on this shared machine, so the ratio is
    also given as the median of rounds a few seconds apart."""
    fatjax_s, numba_s = [], []
    for _ in range(rounds):
        fatjax_s.append(fatjax_run()["wall_s"])
        numba_s.append(numba_run()["wall_s"])
    ratios = [f / m for f, m in zip(fatjax_s, numba_s)]
    return {
        "fatjax_wall_s": fatjax_s,
        "numba_wall_s": numba_s,
        "ratios": ratios,
        "median_ratio": statistics.median(ratios),
    }


def run(quick: bool = False, smoke: bool = False) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)  # the members are drawn here, in float64

    sizes = {"unicycle": 64, "rolling-ball": 32} if smoke else {"unicycle": 4000, "rolling-ball": 1000}
    if not (quick or smoke):
        sizes = {"unicycle": 20_000, "rolling-ball": 4000}
    if not _common.have("numba"):
        return _common.skipped("numba")
    rounds = 1 if quick or smoke else 3
    out = {"load_average_before": os.getloadavg()[0], "defaults": list(DEFAULTS), "tol": TOL, "plants": {}}
    with tempfile.TemporaryDirectory(prefix="whole-process-") as scratch:
        for system, n in sizes.items():
            out["plants"][system] = _plant(system, n, rounds, scratch)
        small = sizes["rolling-ball"]
        with tempfile.TemporaryDirectory(prefix="fatjax-cache-") as cache:
            # The plain script is compared by its statistics, not against a reference.
            cold = _fatjax_row(
                "fatjax, plain's members, no cache", "unicycle", small, DEFAULTS, None, scratch, cache=cache
            )
            warm = _fatjax_row(
                "fatjax, plain's members, warm cache", "unicycle", small, DEFAULTS, None, scratch, cache=cache
            )
        plain = _plain_row(f"plain n={small}", small)
        if not (quick or smoke):
            out["at_scale"] = _at_scale(SCALE, 2, scratch)
    if "child" in warm and "child" in plain:
        out["plain_diffrax"] = {
            "members": small,
            "fatjax_no_cache": cold,
            "fatjax": warm,
            "plain": plain,
            "ratio": plain["wall_s"] / warm["wall_s"],
            "ratio_no_cache": plain["wall_s"] / cold["wall_s"],
            "agreement": _agreement(plain["child"], warm["child"]),
        }
    return out


def _agreement(mine: dict, theirs: dict) -> dict:
    """The plain script's statistics against fatjax's on the same members."""
    rel = 0.0
    for state, qs in theirs["final_abs_quantiles"].items():
        for q, value in qs.items():
            rel = max(rel, abs(mine["final_abs_quantiles"][state][q] - value) / max(abs(value), 1e-6))
    return {
        "converged_fraction": {"fatjax": theirs["converged_fraction"], "plain": mine["converged_fraction"]},
        "n_converged_diff": abs(mine["n_converged"] - theirs["n_converged"]),
        "final_abs_quantiles_max_rel_diff": rel,
    }


def print_table(results: dict) -> None:
    if "skipped" in results:
        print(results["skipped"])
        return
    print(
        f"whole process, wall clock, fresh interpreters one after another ({os.cpu_count()} cores, load average "
        f"{results['load_average_before']:.1f} at the start); accuracy against numba's Dopri8 at rtol 1e-12"
    )
    for system, plant in results["plants"].items():
        check = plant["reference"]["vs_diffrax_dopri8"]
        print(
            f"{system}, {plant['members']} members (reference vs diffrax's Dopri8 on {check['members']}: "
            f"{check['max_final_error_difference']:.1e})"
        )
        print(
            f"  {'what':<72} {'wall s':>7} {'in run s':>8} {'compile s':>9} {'max |de|':>9} {'miscl.':>6} {'failed':>6}"
        )
        for label, row in plant["rows"].items():
            if "error" in row:
                print(f"  {label:<72} {row['error']}")
                continue
            accuracy = row["accuracy"]
            diff = accuracy["max_final_error_difference"]
            print(
                f"  {label:<72} {row['wall_s']:>7.1f} {row['in_study_s']:>8.1f} {row['compile_s']:>9.2f} "
                f"{'-' if diff is None else f'{diff:.1e}':>9} {accuracy['misclassified']:>6} {accuracy['failed']:>6}"
            )
        for label, ratio in plant["ratios"].items():
            print(f"  {label}: {ratio:.2f}")
    if "plain_diffrax" in results:
        plain = results["plain_diffrax"]
        print(
            f"plain vmap(diffeqsolve) script / fatjax, unicycle, {plain['members']} members: {plain['ratio']:.2f} "
            f"with fatjax's cache warm, {plain['ratio_no_cache']:.2f} without "
            f"(plain {plain['plain']['wall_s']:.1f} s, fatjax {plain['fatjax']['wall_s']:.1f} s and "
            f"{plain['fatjax_no_cache']['wall_s']:.1f} s; "
            f"converged {plain['agreement']['n_converged_diff']} members apart)"
        )
    if "at_scale" in results:
        scale = results["at_scale"]
        numba = ", ".join(f"{t:.1f}" for t in scale["numba_tsit5_wall_s"])
        print(f"unicycle at {scale['members']} members, time only (numba tsit5/1e-06/1e-08: {numba} s):")
        for label, times in scale["fatjax_wall_s"].items():
            shown = ", ".join(f"{t:.1f}" for t in times)
            print(f"  {label}: {shown} s, median ratio to numba {scale['median_ratios'][label]:.2f}")


def main():
    if len(sys.argv) == 3 and sys.argv[1] == "--child-plain":
        json.dump(child_plain(int(sys.argv[2])), sys.stdout)
        sys.stdout.write("\n")
        return

    _common.script_main(__doc__, run, print_table, "whole_process")


if __name__ == "__main__":
    main()
