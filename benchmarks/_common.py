"""Helpers shared by the benchmark scripts: timing (warm-up, repeats, median and spread),
the machine's description, and writing results in the one shape every script's JSON
has. Not part of the fatjax package."""

from __future__ import annotations

import argparse
import datetime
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


def use_cpu_cores(k: int | None = None) -> None:
    """The CLI's devices: `fatjax.use_cpu_cores(k)` (one device per core by default, XLA's
    thread pool one thread), or the devices of a JAX already started (a script's `run()`
    called from run.py, which set them first)."""
    import fatjax

    try:
        fatjax.use_cpu_cores(k)
    except RuntimeError:
        pass


def timed(function):
    """`(value, seconds)` of one call, waiting for every array it returns (when JAX is in
    the process: the numba script times itself without it)."""
    start = time.perf_counter()
    value = function()
    if "jax" in sys.modules:
        value = sys.modules["jax"].block_until_ready(value)
    return value, time.perf_counter() - start


def repeat(function, repeats: int):
    """`(value, first_s, times)`: the first call's value and seconds (it compiles, where
    there is anything to compile), then `repeats` more calls' seconds."""
    value, first = timed(function)
    return value, first, [timed(function)[1] for _ in range(repeats)]


def measure(function, repeats: int, *, warmup: bool = True) -> dict:
    """Time `function` `repeats` times after one warm-up call (whose time, less the
    median, is reported as `compile_s` when the warm-up compiles). Seconds."""
    if warmup:
        _, first, times = repeat(function, repeats)
    else:
        first, times = None, [timed(function)[1] for _ in range(repeats)]
    median = statistics.median(times)
    out = {
        "median_s": median,
        "min_s": min(times),
        "max_s": max(times),
        "spread_s": max(times) - min(times),
        "repeats": repeats,
    }
    if first is not None:
        out["first_call_s"] = first
        out["compile_s"] = max(first - median, 0.0)
    return out


def have(module: str) -> bool:
    """Whether an optional package is importable."""
    try:
        __import__(module)
    except ImportError:
        return False
    return True


def skipped(package: str) -> dict:
    return {"skipped": f"{package} not installed (pip install '.[bench]')"}


def machine() -> dict:
    """The CPU model, core count, memory, the device that ran the benchmarks and library
    versions, for the README's table."""
    import jax

    info = {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "platform": jax.default_backend(),
        "devices": jax.device_count(),
        "device_kind": jax.devices()[0].device_kind,  # e.g. "cpu", "NVIDIA H100 80GB HBM3"
    }
    model, flags = None, ""
    try:
        with open("/proc/cpuinfo") as file:
            text = file.read()
        found = re.search(r"model name\s*:\s*(.+)", text)
        model = found.group(1).strip() if found else None
        found = re.search(r"flags\s*:\s*(.+)", text)
        flags = found.group(1) if found else ""
        found = re.search(r"cpu MHz\s*:\s*([\d.]+)", text)
        info["cpu_mhz"] = float(found.group(1)) if found else None
    except OSError:
        pass
    info["cpu_model"] = model or platform.processor() or platform.machine()
    info["cores"] = os.cpu_count()
    info["simd"] = (
        "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else "sse" if "sse2" in flags else "unknown"
    )
    info["fma"] = "fma" in flags.split()
    try:
        with open("/proc/meminfo") as file:
            found = re.search(r"MemTotal:\s*(\d+) kB", file.read())
        info["memory_gib"] = round(int(found.group(1)) / 2**20, 1) if found else None
    except OSError:
        info["memory_gib"] = None
    for name in ("diffrax", "equinox", "numpy", "scipy", "control", "casadi"):
        try:
            info[name] = __import__(name).__version__
        except (ImportError, AttributeError):
            info[name] = None
    try:
        info["load_average"] = os.getloadavg()[0]
    except OSError:
        pass
    return info


# Every benchmark's JSON: what ran and where, with the script's own numbers under "results".
SCHEMA = "fatjax-benchmark/1"
RECORD_KEYS = ("schema", "benchmark", "command", "date", "commit", "machine", "seconds", "results")


def record(benchmark: str, results, seconds: float | None = None) -> dict:
    """`results` in the shape every benchmark writes: the benchmark's name, the command that
    ran (this process's), the date, the commit, the machine, the whole run's wall clock
    (`seconds`, None where not timed) and the script's own numbers under `results`."""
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


def save(out: str | None, name: str, results, seconds: float | None = None) -> None:
    """Write `record(name, results, seconds)` to `out/name.json` atomically (nothing if
    `out` is None)."""
    if out is None:
        return
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, f"{name}.json")
    with open(f"{path}.tmp", "w") as file:
        json.dump(record(name, results, seconds), file, indent=2, default=_plain)
        file.write("\n")
    os.replace(f"{path}.tmp", path)


def load(path: str) -> dict:
    """The record a benchmark wrote to `path` (ValueError if it is not one)."""
    with open(path) as file:
        data = json.load(file)
    if not isinstance(data, dict) or data.get("schema") != SCHEMA or set(data) != set(RECORD_KEYS):
        raise ValueError(f"{path}: not a benchmark record of schema {SCHEMA!r} (keys {', '.join(RECORD_KEYS)})")
    return data


def commit() -> str:
    """The checkout's commit, with `+` when it has uncommitted changes (`unknown` outside git)."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, cwd=ROOT
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + ("+" if dirty else "")


def _plain(value):
    try:
        return value.tolist()
    except AttributeError:
        return str(value)


def child(code: str, env: dict | None = None, timeout: float = 1800) -> dict:
    """Run `code` (which prints one JSON object last) in a fresh interpreter: for settings
    that must be fixed before JAX starts (XLA_FLAGS, the number of host devices)."""
    environment = dict(os.environ, **(env or {}))
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=environment, timeout=timeout
    )
    if done.returncode != 0:
        return {"error": done.stderr.strip().splitlines()[-1] if done.stderr.strip() else f"exit {done.returncode}"}
    return json.loads(done.stdout.strip().splitlines()[-1])


def script_main(doc: str, run, print_table, name: str, *, smoke: bool = True) -> None:
    """The command line every part shares: `[--quick] [--smoke] [--out DIR]`, a table on
    stdout, the results recorded in `DIR/name.json`. `smoke=False` for a part that has no
    smoke size: no `--smoke`, and `run(quick)`."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    if smoke:
        parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    results, seconds = timed(lambda: run(args.quick, args.smoke) if smoke else run(args.quick))
    print_table(results)
    save(args.out, name, results, seconds)


def _system(name: str):
    import fatjax

    return fatjax.zoo.SETUPS[name]().system


def draw_x0s(system: str, n: int, seed: int = 0) -> np.ndarray:
    """Members 0..n-1's initial states exactly as `fatjax montecarlo SYSTEM --seed S` draws
    them (`fatjax.initial_states` of the default box), in float64 (JAX's x64 must be on),
    so that baselines run the same members."""
    import jax

    import fatjax

    box = fatjax.Box.default(_system(system))
    return np.asarray(fatjax.initial_states(box, jax.random.key(seed), n))


def final_errors(system, final_state) -> np.ndarray:
    """Each member's `max_j |error_j(x(t1))|` (angles wrapped), what a study decides on."""
    from fatjax import statistics

    return np.max(statistics.final_error(final_state, system.state_units), axis=-1)


def tight_reference(setup, x0s) -> np.ndarray:
    """The final errors of every member of `x0s` solved alone by diffrax's Dopri8 at rtol
    1e-12, atol 1e-14: what a study should report (JAX's x64 must be on)."""
    import diffrax
    import jax
    import jax.numpy as jnp

    import fatjax

    options = fatjax.SolveOptions(diffrax.Dopri8(), rtol=1e-12, atol=1e-14, max_steps=2_000_000)
    final = jax.jit(
        jax.vmap(lambda x0: fatjax.simulate(setup.system, setup.controller, x0, setup.t1, n_points=2, options=options))
    )(jnp.asarray(x0s))
    assert bool(jnp.all(final.successful)), "the reference must not fail"
    return final_errors(setup.system, final.final_state)


def quantiles(values: np.ndarray, qs) -> dict[str, float]:
    """`fatjax.montecarlo`'s quantiles: no interpolation (`inverted_cdf`), `nan` if empty."""
    if values.size == 0:
        return {f"p{100 * q:g}": float("nan") for q in qs}
    return {f"p{100 * q:g}": float(np.quantile(values, q, method="inverted_cdf")) for q in qs}


def member_statistics(
    state_names, angles, final_state, successful, num_steps, tol: float = 1e-2, converged=None
) -> dict:
    """What `fatjax.statistics.summary(result)` (`fatjax montecarlo SYSTEM --json`) says about
    members solved elsewhere (states `state_names`, `angles` flagging the angles, as the
    plant's units say): counts, the converged fraction (`max_j |error_j(x(t1))| < tol`, the
    angles wrapped into [-pi, pi) as `AbstractSystem.error` does; `converged` if the solver
    computed it), quantiles of `|error_j(x(t1))|` and of the steps over successful members.
    Needs no JAX: the numba script computes it alone."""
    final_state, successful = np.asarray(final_state), np.asarray(successful, bool)
    angles = np.asarray(angles, bool)
    inside = (final_state >= -np.pi) & (final_state < np.pi)
    wrapped = np.where(inside, final_state, np.mod(final_state + np.pi, 2 * np.pi) - np.pi)
    error = np.abs(np.where(angles, wrapped, final_state))
    if converged is None:
        with np.errstate(invalid="ignore"):
            converged = successful & (np.max(error, axis=1) < tol)
    ok = int(np.sum(successful))
    return {
        "n": int(successful.size),
        "n_failed": int(successful.size - ok),
        "n_converged": int(np.sum(converged)),
        "converged_fraction": float(np.sum(converged) / ok) if ok else float("nan"),
        "tol": tol,
        "final_abs_quantiles": {
            name: quantiles(error[successful, j], (0.5, 0.9, 0.99)) for j, name in enumerate(state_names)
        },
        "num_steps_quantiles": quantiles(np.asarray(num_steps)[successful].astype(float), (0.5, 0.99, 1.0)),
        "num_steps_total": int(np.sum(num_steps)),
    }
