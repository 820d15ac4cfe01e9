"""Helpers shared by the benchmark scripts: timing (warm-up, repeats, median and spread),
the machine's description, and writing results. Not part of the fatjax package."""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import time

import jax


def timed(function):
    """`(value, seconds)` of one call, waiting for every array it returns."""
    start = time.perf_counter()
    value = jax.block_until_ready(function())
    return value, time.perf_counter() - start


def measure(function, repeats: int, *, warmup: bool = True) -> dict:
    """Time `function` `repeats` times after one warm-up call (whose time, less the
    median, is reported as `compile_s` when the warm-up compiles). Seconds."""
    first = timed(function)[1] if warmup else None
    times = [timed(function)[1] for _ in range(repeats)]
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
    """The CPU model, core count, memory and library versions, for the README's table."""
    info = {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "platform": jax.default_backend(),
        "devices": jax.device_count(),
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


def save(out: str | None, name: str, results) -> None:
    if out is None:
        return
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, name)
    with open(f"{path}.tmp", "w") as file:
        json.dump(results, file, indent=2, default=_plain)
    os.replace(f"{path}.tmp", path)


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


def script_main(doc: str, run, print_table, filename: str, *, smoke: bool = True) -> None:
    """The command line every part shares: `[--quick] [--smoke] [--out DIR]`, a table on
    stdout, the results as JSON in `DIR/filename`. `smoke=False` for a part that has no
    smoke size: no `--smoke`, and `run(quick)`."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    if smoke:
        parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    results = run(args.quick, args.smoke) if smoke else run(args.quick)
    print_table(results)
    save(args.out, filename, results)
