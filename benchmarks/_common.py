"""What the benchmark scripts share: timing, the machine's description, the one record every
script writes, the members every comparison solves, and the marked blocks of the documents
that are rendered from records. Not part of the fatjax package."""

from __future__ import annotations

import argparse
import contextlib
import datetime
import importlib.util
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results")
TOL = 1e-2  # what a study calls converged: max_j |e_j(t1)| < TOL


def use_cpu_cores(k: int | None = None) -> None:
    """`k` JAX CPU devices (one per core by default), as the CLI starts JAX; a no-op where JAX has started."""
    import fatjax

    with contextlib.suppress(RuntimeError):
        fatjax.use_cpu_cores(k)


def timed(function):
    """`(value, seconds)` of one call, waiting for every array it returns."""
    start = time.perf_counter()
    value = function()
    if "jax" in sys.modules:
        value = sys.modules["jax"].block_until_ready(value)
    return value, time.perf_counter() - start


def steady(function, repeats: int) -> tuple[object, dict]:
    """The first call's value (it compiles) and the seconds of it and of `repeats` more calls."""
    value, first = timed(function)
    times = [timed(function)[1] for _ in range(repeats)]
    median = statistics.median(times)
    return value, {"first_call_s": first, "run_s": times, "run_s_median": median, "compile_s": max(first - median, 0)}


def spread(values) -> dict:
    """The median and range of a ratio over alternating rounds."""
    values = [float(v) for v in values]
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "rounds": values}


def pyplot():
    """matplotlib's pyplot, drawing into files only (the Agg backend: no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def have(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def skipped(package: str) -> dict:
    return {"skipped": f"{package} not installed (pip install '.[bench]')"}


def machine() -> dict:
    """The CPU, cores, memory and library versions: every record's `machine`."""
    info = {"python": platform.python_version(), "cores": os.cpu_count()}
    try:
        with open("/proc/cpuinfo") as file:
            found = re.search(r"model name\s*:\s*(.+)", file.read())
        info["cpu_model"] = found.group(1).strip() if found else platform.machine()
        with open("/proc/meminfo") as file:
            info["memory_gib"] = round(int(re.search(r"MemTotal:\s*(\d+) kB", file.read()).group(1)) / 2**20, 1)
    except (OSError, AttributeError):
        info.setdefault("cpu_model", platform.machine())
    for name in ("jax", "diffrax", "equinox", "numpy", "scipy", "numba", "control", "casadi"):
        try:
            info[name] = __import__(name).__version__
        except (ImportError, AttributeError):
            info[name] = None
    if "jax" in sys.modules:
        devices = sys.modules["jax"].devices()
        info["device_kind"], info["devices"] = devices[0].device_kind, len(devices)
    info["load_average"] = os.getloadavg()[0]
    return info


# --- the record ---------------------------------------------------------------------------

SCHEMA = "fatjax-benchmark/2"
RECORD_KEYS = ("schema", "benchmark", "command", "date", "commit", "machine", "seconds", "results")


def commit() -> str:
    """The checkout's commit, with `+` when tracked files outside benchmarks/results/ (the
    suite's own records and plots) have uncommitted changes."""
    git, status = dict(capture_output=True, text=True, cwd=ROOT), ["git", "status", "--porcelain", "-uno"]
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], **git)
        dirty = subprocess.run([*status, "--", ".", ":!benchmarks/results"], **git)
    except OSError:
        return "unknown"
    return sha.stdout.strip() + ("+" if dirty.stdout.strip() else "") if sha.returncode == 0 else "unknown"


def record(benchmark: str, results, seconds: float | None = None) -> dict:
    """`results` with what ran, where, when and at which commit."""
    return {
        "schema": SCHEMA,
        "benchmark": benchmark,
        "command": " ".join(["python", os.path.relpath(sys.argv[0], ROOT), *sys.argv[1:]]),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "commit": commit(),
        "machine": machine(),
        "seconds": seconds,
        "results": results,
    }


def check_publishable(out: str | None) -> None:
    """A record goes into benchmarks/results/ only from a clean commit: it must name the code
    that gave it. Checked before a run starts as well as when it saves."""
    if out is not None and os.path.realpath(out) == os.path.realpath(RESULTS) and commit().endswith("+"):
        raise SystemExit("benchmarks/results/ holds records of clean commits: commit first, or give another --out")


def save(out: str | None, name: str, results, seconds: float | None = None) -> None:
    """Write `record(name, results, seconds)` to `out/name.json` atomically (nothing if `out` is None)."""
    if out is None:
        return
    check_publishable(out)
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, f"{name}.json")
    with open(f"{path}.tmp", "w") as file:
        json.dump(record(name, results, seconds), file, indent=1, default=_plain)
        file.write("\n")
    os.replace(f"{path}.tmp", path)


def load(path: str) -> dict:
    """The record at `path` (ValueError if it is not one)."""
    with open(path) as file:
        data = json.load(file)
    if not isinstance(data, dict) or data.get("schema") != SCHEMA or set(data) != set(RECORD_KEYS):
        raise ValueError(f"{path}: not a benchmark record of schema {SCHEMA!r} (keys {', '.join(RECORD_KEYS)})")
    return data


def _plain(value):
    try:
        return value.tolist()
    except AttributeError:
        return str(value)


def script_main(doc: str, run, name: str) -> None:
    """The command line every script shares: `[--quick | --smoke] [--out DIR]`; its tables
    (benchmarks/_timings.py, what the documents show) on stdout, its record in `DIR/name.json`
    (`--out benchmarks/results` publishes)."""
    import _timings

    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="smaller sizes, fewer rounds: minutes")
    size.add_argument("--smoke", action="store_true", help="tiny sizes: checks that it runs, its numbers mean nothing")
    parser.add_argument("--out", default=None, help="folder for NAME.json (benchmarks/results publishes)")
    args = parser.parse_args()
    check_publishable(args.out)
    if args.out is not None:
        os.makedirs(args.out, exist_ok=True)
    results, seconds = timed(lambda: run(quick=args.quick, smoke=args.smoke, out=args.out))
    if "skipped" in results:
        print(f"{name}: {results['skipped']}")
    else:
        records = {name: record(name, results, seconds)}
        for needs, render in _timings.TABLES.values():
            if needs == (name,):
                print(render(records), end="\n\n")
    save(args.out, name, results, seconds)


# --- the members every comparison solves --------------------------------------------------


def draw_x0s(system: str, n: int, seed: int = 0) -> np.ndarray:
    """Members 0..n-1's initial states exactly as `fatjax montecarlo SYSTEM --seed S` draws
    them, in float64 (JAX's x64 must be on)."""
    import jax

    import fatjax

    box = fatjax.Box.default(fatjax.zoo.SETUPS[system]().system)
    return np.asarray(fatjax.initial_states(box, jax.random.key(seed), n))


def final_errors(system, final_state) -> np.ndarray:
    """Each member's `max_j |error_j(x(t1))|` (angles wrapped), what a study decides on."""
    from fatjax import statistics as fatjax_statistics

    return np.max(fatjax_statistics.final_error(final_state, system.state_units), axis=-1)


def tight_reference(setup, x0s) -> np.ndarray:
    """The final errors of every member of `x0s` solved alone by diffrax's Dopri8 at rtol
    1e-12, atol 1e-14: what a study should report (JAX's x64 must be on)."""
    import diffrax
    import jax
    import jax.numpy as jnp

    import fatjax

    options = fatjax.SolveOptions(diffrax.Dopri8(), rtol=1e-12, atol=1e-14, max_steps=2_000_000)
    one = lambda x0: fatjax.simulate(setup.system, setup.controller, x0, setup.t1, n_points=2, options=options)  # noqa: E731
    final = jax.jit(jax.vmap(one))(jnp.asarray(x0s))
    assert bool(jnp.all(final.successful)), "the reference must not fail"
    return final_errors(setup.system, final.final_state)


def accuracy(errors: np.ndarray, reference: np.ndarray) -> dict:
    """Final errors against the reference's: the largest difference over the members both
    solved, how many a `TOL` decision puts on the other side, and how many failed."""
    ok = np.isfinite(errors)
    return {
        "max_final_error_difference": float(np.max(np.abs(errors[ok] - reference[ok]))) if ok.any() else None,
        "misclassified": int(np.sum((errors < TOL) != (reference < TOL))),
        "failed": int(np.sum(~ok)),
    }


# --- marked blocks: tables rendered into the documents -----------------------------------

# The README and the site's pages, where rendered tables live.
_PAGES = [os.path.join(f, n) for f, _, ns in os.walk(os.path.join(ROOT, "docs")) for n in ns if n.endswith(".md")]
DOCUMENTS = (os.path.join(ROOT, "README.md"), *sorted(_PAGES))


def _pattern(kind: str) -> re.Pattern:
    return re.compile(rf"(<!-- {kind}: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /{kind} -->)", re.S)


def rewrite(text: str, kind: str, tables: dict[str, str]) -> str:
    """`text` with each `<!-- KIND: NAME -->` block's body replaced by `tables[NAME]`."""
    return _pattern(kind).sub(
        lambda m: m.group(1) + tables[m["name"]].rstrip("\n") + "\n" + m.group(4) if m["name"] in tables else m[0], text
    )


def stale(kind: str, tables: dict[str, str], documents=DOCUMENTS) -> list[str]:
    """`path: NAME` for each block of `kind` that is not its rendering, or names no table."""
    found = []
    for path in documents:
        with open(path) as file:
            for match in _pattern(kind).finditer(file.read()):
                if match["name"] not in tables:
                    found.append(f"{os.path.relpath(path, ROOT)}: {match['name']} (no such table)")
                elif match["body"].rstrip("\n") != tables[match["name"]].rstrip("\n"):
                    found.append(f"{os.path.relpath(path, ROOT)}: {match['name']}")
    return found


def write_documents(kind: str, tables: dict[str, str], documents=DOCUMENTS) -> None:
    for path in documents:
        with open(path) as file:
            text = file.read()
        new = rewrite(text, kind, tables)
        if new != text:
            with open(path, "w") as file:
                file.write(new)
