"""What every family of claims shares: the `Claim` record, how a measured result is compared
with the published one, how a claim runs the CLI, and how its tables format numbers."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable

import numpy as np

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # benchmarks/
ROOT = os.path.dirname(HERE)
PUBLISHED = os.path.join(HERE, "results", "claims.json")
TOLERANCE = 1e-2  # the paper's figures' scale: "within 1e-2" throughout


@dataclasses.dataclass(frozen=True)
class Claim:
    """One published result: `measure()` gives its numbers (JSON-able), `check(published,
    measured)` lists what no longer holds, `render(published)` is its table (or None: a
    claim stated in prose, checked all the same). `after`: the claims whose published
    output (e.g. parameter files) this one reads, measured first in the same run. `draw(published,
    path)`: its figure, drawn where its tables are written, into benchmarks/results/NAME.png."""

    name: str
    command: str
    measure: Callable[[], dict]
    check: Callable[[dict, dict], list[str]]
    render: Callable[[dict], str] | None = None
    quick: bool = False
    after: tuple[str, ...] = ()
    draw: Callable[[dict, str], None] | None = None


def close(published, measured, *, rel: float = 1e-3, atol: float = 1e-9, where: str = "") -> list[str]:
    """Numbers equal within `rel`/`atol`, recursively through dicts and lists; other values
    (names, flags) exactly."""
    if isinstance(published, dict):
        if not isinstance(measured, dict) or set(published) != set(measured):
            return [f"{where or 'value'}: keys {sorted(published)} != {sorted(measured or {})}"]
        return [
            p
            for key in published
            for p in close(published[key], measured[key], rel=rel, atol=atol, where=f"{where}.{key}")
        ]
    if isinstance(published, list):
        if not isinstance(measured, list) or len(published) != len(measured):
            return [f"{where}: {published!r} != {measured!r}"]
        return [
            p
            for i, (a, b) in enumerate(zip(published, measured))
            for p in close(a, b, rel=rel, atol=atol, where=f"{where}[{i}]")
        ]
    if isinstance(published, bool) or not isinstance(published, (int, float)) or published is None:
        return [] if published == measured else [f"{where}: published {published!r}, measured {measured!r}"]
    if measured is None or not isinstance(measured, (int, float)):
        return [f"{where}: published {published!r}, measured {measured!r}"]
    if (np.isnan(published) and np.isnan(measured)) or np.isclose(measured, published, rtol=rel, atol=atol):
        return []
    return [f"{where}: published {published:.6g}, measured {measured:.6g} (rel {rel:g}, abs {atol:g})"]


def within(interval, value, where: str) -> list[str]:
    """A fraction measured again inside the 95 % interval published with it."""
    low, high = interval
    if low - 1e-12 <= value <= high + 1e-12:
        return []
    return [f"{where}: measured {value:.4f}, outside the published 95 % interval [{low:.4f}, {high:.4f}]"]


def cli(*args: str, timeout: float = 7200) -> dict:
    """`fatjax ARGS --json` in a fresh interpreter, as a user runs it: its JSON."""
    command = [sys.executable, "-m", "fatjax", *args, "--json"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        tail = done.stderr.strip().splitlines()[-1:] or [f"exit {done.returncode}"]
        raise RuntimeError(f"fatjax {' '.join(args)}: {tail[0]}")
    return json.loads(done.stdout)


def study_errors(system: str, *options: str) -> tuple[dict, np.ndarray]:
    """`fatjax montecarlo SYSTEM OPTIONS --table F.npz`: its JSON, and each member's final
    error `max_j |e_j(t1)|` (nan where the solve failed)."""
    table = os.path.join(tempfile.mkdtemp(prefix="claims-study-"), "study.npz")
    study = cli("montecarlo", system, *options, "--table", table)
    with np.load(table) as columns:
        return study, np.asarray(columns["final_error"], dtype=float)


def in_process():
    """JAX in float64 and fatjax, for a claim measured in this process."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import fatjax

    return jax, fatjax


def fmt(value: float) -> str:
    """Three significant figures, scientific below 1e-2, as the tables have them."""
    if value is None or not np.isfinite(value):
        return "-"
    return f"{value:.2e}" if abs(value) < 1e-2 and value != 0 else f"{value:.3g}"


def percent(fraction: float) -> str:
    return f"{100 * fraction:.1f} %"


def interval(ci) -> str:
    """A 95 % interval in percent, its ends rounded outwards (99.96 % shows as 99.9, not 100)."""
    low, high = np.floor(1000 * ci[0]) / 10, np.ceil(1000 * ci[1]) / 10
    return f"[{low:.1f}, {high:.1f}]"
