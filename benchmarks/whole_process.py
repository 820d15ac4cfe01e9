"""What a user waits for, from the command to its answer, against the numba peer, and how
accurate each answer is.

    python benchmarks/whole_process.py [--quick | --smoke] [--out DIR]

For each paper plant and size (`SIZES`), on the same members (`fatjax.initial_states`, seed 0),
each row is a fresh process timed by wall clock from here (imports, start-up, compile or cache
load, the run, the output):

- `fatjax montecarlo SYSTEM --n N --json --table F.npz` with its defaults, and with each
  method a user may name for the plant (`CHOICES`);
- benchmarks/numba_baseline.py with Tsit5 at the same tolerances, under fatjax's PI step
  control and under diffrax's integral controller, handed the members as a file so that its
  process imports no JAX, as a numba user's would not.

Every command runs once on empty caches (the cold start: compiles, fills its cache), then all
in turn `ROUNDS` times on warm caches. Each ratio `time_vs_numba` is fatjax's time over the
peer's in the same round (below 1: fatjax is faster), given as the median and range over
rounds. Accuracy, as a study reports it: every member's final error against numba's Dopri8 at
rtol 1e-12 on the same members (itself checked against diffrax's Dopri8 on 64): the largest
difference, the members a 1e-2 decision puts on the other side, the failed.

Last, a plain `jax.vmap(diffrax.diffeqsolve)` script (benchmarks/baselines.py's, one call on
one device) against fatjax's defaults on the same unicycle members, in turn: `time_vs_plain_diffrax`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import _common  # noqa: E402

from fatjax import _defaults  # noqa: E402  (plain values: no JAX)

SIZES = {
    "full": {"unicycle": (20_000, 100_000), "rolling-ball": (4_000, 20_000)},
    "quick": {"unicycle": (2_000,), "rolling-ball": (500,)},
    "smoke": {"unicycle": (64,)},
}
ROUNDS = {"full": 3, "quick": 2, "smoke": 1}
PLAIN_SIZE = {"full": 4_000, "quick": 500, "smoke": 32}
# Methods a user may name instead of the defaults, per plant: the work-precision diagram's
# cheapest at least as accurate as the defaults.
CHOICES = {"unicycle": (("--solver", "dopri8", "--rtol", "1e-5", "--atol", "1e-7"),)}
NUMBA = {"numba Tsit5, PI": (_defaults.PCOEFF, _defaults.ICOEFF), "numba Tsit5, I": (0.0, 1.0)}


def _process(command: list[str], env: dict) -> tuple[float, dict]:
    """Run `command` in a fresh process: its wall time and the JSON object it prints."""
    done, wall = _common.timed(
        lambda: subprocess.run(command, capture_output=True, text=True, env=dict(os.environ, **env), cwd=HERE)
    )
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed: {done.stderr.strip()[-2000:]}")
    print(f"[whole_process] {wall:6.1f} s  {' '.join(command[1:])}", file=sys.stderr, flush=True)
    return wall, json.loads(done.stdout)


def _fatjax(system: str, n: int, flags: tuple, table: str) -> list[str]:
    return [sys.executable, "-m", "fatjax", "montecarlo", system, "--n", str(n), "--json", "--table", table, *flags]


def _numba(system: str, x0s: str, errors: str, pcoeff: float, icoeff: float, method="tsit5", rtol=None, atol=None):
    rtol, atol = rtol or _defaults.RTOL, atol or _defaults.ATOL
    return [
        *(sys.executable, os.path.join(HERE, "numba_baseline.py"), "--system", system, "--x0s", x0s),
        *("--method", method, "--rtol", repr(rtol), "--atol", repr(atol), "--pcoeff", repr(pcoeff)),
        *("--icoeff", repr(icoeff), "--errors", errors, "--json"),
    ]


def _reference(system: str, x0s: str, scratch: str) -> tuple[np.ndarray, dict]:
    """numba's Dopri8 at rtol 1e-12 on every member, checked against diffrax's on the first 64."""
    import jax
    import jax.numpy as jnp

    errors = os.path.join(scratch, "reference.npy")
    _process(_numba(system, x0s, errors, 0.0, 1.0, "dopri8", 1e-12, 1e-14), {})  # numba's own cache: not timed
    reference = np.load(errors)
    import fatjax

    check = _common.tight_reference(fatjax.zoo.SETUPS[system](), jnp.asarray(np.load(x0s)[:64]))
    jax.clear_caches()
    return reference, {"members": 64, "max_final_error_difference": float(np.max(np.abs(check - reference[:64])))}


def _size(system: str, n: int, rounds: int, cold: bool, scratch: str) -> dict:
    x0s, table, errors = (os.path.join(scratch, name) for name in ("x0s.npy", "table.npz", "errors.npy"))
    np.save(x0s, _common.draw_x0s(system, n))
    reference, check = _reference(system, x0s, scratch)
    commands = {"fatjax (defaults)": (_fatjax(system, n, (), table), "FATJAX_CACHE_DIR")}
    for flags in CHOICES.get(system, ()):
        commands[f"fatjax {' '.join(flags)}"] = (_fatjax(system, n, flags, table), "FATJAX_CACHE_DIR")
    for label, control in NUMBA.items():
        commands[label] = (_numba(system, x0s, errors, *control), "NUMBA_CACHE_DIR")
    rows = {label: {"command": " ".join(command[1:]), "wall_s": []} for label, (command, _) in commands.items()}
    with tempfile.TemporaryDirectory() as fatjax_cache, tempfile.TemporaryDirectory() as numba_cache:
        caches = {"FATJAX_CACHE_DIR": fatjax_cache, "NUMBA_CACHE_DIR": numba_cache}
        for first, label in [(True, label) for label in commands] + [(False, label) for label in commands] * rounds:
            command, cache = commands[label]
            wall, child = _process(command, {cache: caches[cache]})
            row = rows[label]
            if first:
                row["cold_s"] = wall if cold else None
                continue
            row["wall_s"].append(wall)
            if label.startswith("fatjax"):
                with np.load(table) as columns:
                    errors_now, steps = columns["final_error"], int(columns["num_steps"].sum())
                row |= {"in_study_s": child["seconds"], "compile_s": child["compile_seconds"]}
            else:
                errors_now, steps = np.load(errors), child["num_steps_total"]
                row |= {"in_study_s": child["seconds"]["compile_or_cache_load"] + child["seconds"]["run"]}
            row |= {"steps_total": steps, "accuracy": _common.accuracy(errors_now, reference)}
    spread = lambda label, peer: _common.spread(np.divide(rows[label]["wall_s"], rows[peer]["wall_s"]))
    ratios = {label: {peer: spread(label, peer) for peer in NUMBA} for label in rows if label.startswith("fatjax")}
    return {"reference_check": check, "rows": rows, "time_vs_numba": ratios}


def _plain(n: int, rounds: int, scratch: str) -> dict:
    """The plain-diffrax script against fatjax's defaults on the same unicycle members, in turn."""
    fatjax_command = _fatjax("unicycle", n, (), os.path.join(scratch, "table.npz"))
    plain_command = [sys.executable, os.path.abspath(__file__), "--child-plain", str(n)]
    walls = {"fatjax": [], "plain": []}
    with tempfile.TemporaryDirectory() as cache:
        _process(fatjax_command, {"FATJAX_CACHE_DIR": cache})  # fills fatjax's cache
        for _ in range(rounds):
            walls["fatjax"].append(_process(fatjax_command, {"FATJAX_CACHE_DIR": cache})[0])
            wall, child = _process(plain_command, {})
            walls["plain"].append(wall)
    ratio = _common.spread(np.divide(walls["fatjax"], walls["plain"]))
    return {"members": n, "wall_s": walls, "plain_seconds": child["seconds"], "time_vs_plain_diffrax": ratio}


def child_plain(n: int) -> dict:
    """The plain-diffrax script: imports, the members, compile and one call, each timed."""
    start = time.perf_counter()
    import jax

    jax.config.update("jax_enable_x64", True)
    import baselines  # one CPU device per core; the plain call runs on the first
    import jax.numpy as jnp

    imported = time.perf_counter()
    x0s = jnp.asarray(_common.draw_x0s("unicycle", n))
    plain = baselines.plain_diffrax("unicycle")
    compiled, compile_s = _common.timed(lambda: plain.lower(x0s).compile())
    _, run_s = _common.timed(lambda: compiled(x0s))
    return {"seconds": {"import": imported - start, "compile": compile_s, "run": run_s}}


def run(quick: bool = False, smoke: bool = False, out: str | None = None) -> dict:
    if not _common.have("numba"):
        return _common.skipped("numba")
    import jax

    jax.config.update("jax_enable_x64", True)  # the members are drawn here, in float64
    mode = "smoke" if smoke else "quick" if quick else "full"
    rounds, results = ROUNDS[mode], {"plants": {}}
    with tempfile.TemporaryDirectory() as scratch:
        for system, sizes in SIZES[mode].items():
            results["plants"][system] = {str(n): _size(system, n, rounds, i == 0, scratch) for i, n in enumerate(sizes)}
        results["plain"] = _plain(PLAIN_SIZE[mode], rounds, scratch)
    return results


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child-plain"]:
        print(json.dumps(child_plain(int(sys.argv[2]))))
    else:
        _common.script_main(__doc__, run, "whole_process")
