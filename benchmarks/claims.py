"""Every result the README states, computed: one entry a result, with the command that
gives it and how it is checked. Results, not timings (those are the benchmarks').

    python benchmarks/claims.py [--check | --update] [--quick] [--only NAME ...] [--jobs N] [--list]

- no flag: measure the claims and print what they give;
- `--check`: measure them again and compare with what is published, exit 1 naming each
  claim that no longer holds within its tolerance or interval. What is published is
  `benchmarks/results/claims.json` (the numbers, each with the command, date and commit
  that measured it), and the tables between `<!-- claim: NAME -->` and `<!-- /claim -->`
  in the README and the documentation site's pages are rendered from it: a table that
  differs from its rendering fails the check too, so no number is copied by hand;
- `--update`: measure, write `claims.json`, and rewrite the tables; `--render` only
  rewrites them from `claims.json` (after a change to how one is drawn);
- `--quick`: only the claims marked quick (a few minutes: what CI checks); `--only`
  names claims; `--jobs N` measures N claims at once (each tuning run takes one core,
  so on two cores `--jobs 2` keeps both busy; a claim that reads others' outputs, such as
  the stall table the tuned parameters, starts after them); `--list` lists them with
  their commands.

A claim is measured as a user would get it: through the CLI where the README gives a
command (a fresh process, as the user's), in process where it names a function. The
checks are tolerances on numbers that the code computes deterministically (rounding-level
changes pass, a different answer does not) and, for a fraction, the stated 95 % interval.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import datetime
import functools
import json
import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Callable

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

import _common  # noqa: E402

PUBLISHED = os.path.join(HERE, "results", "claims.json")
# Where published tables are: the README and the documentation site's pages.
DOCUMENTS = (
    os.path.join(ROOT, "README.md"),
    *sorted(
        os.path.join(folder, name)
        for folder, _, names in os.walk(os.path.join(ROOT, "docs"))
        for name in names
        if name.endswith(".md")
    ),
)
TOLERANCE = 1e-2  # the paper's figures' scale: "within 1e-2" throughout


@dataclasses.dataclass(frozen=True)
class Claim:
    """One published result: `measure()` gives its numbers (JSON-able), `check(published,
    measured)` lists what no longer holds, `render(published)` is its README table (or
    None: a claim stated in prose, checked all the same)."""

    name: str
    command: str
    measure: Callable[[], dict]
    check: Callable[[dict, dict], list[str]]
    render: Callable[[dict], str] | None = None
    quick: bool = False
    # Claims whose published output (e.g. parameter files) this one reads: measured after
    # them when they are measured in the same run.
    after: tuple[str, ...] = ()


# --- how results are compared -------------------------------------------------------------


def close(published, measured, *, rel: float = 1e-3, atol: float = 1e-9, where: str = "") -> list[str]:
    """Numbers equal within `rel`/`abs`, recursively through dicts and lists; other values
    (names, flags, counts given as strings) exactly."""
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
    if np.isnan(published) and np.isnan(measured):
        return []
    if np.isclose(measured, published, rtol=rel, atol=atol):
        return []
    return [f"{where}: published {published:.6g}, measured {measured:.6g} (rel {rel:g}, abs {atol:g})"]


def within(interval, value, where: str) -> list[str]:
    """A fraction measured again inside the 95 % interval published with it."""
    low, high = interval
    if low - 1e-12 <= value <= high + 1e-12:
        return []
    return [f"{where}: measured {value:.4f}, outside the published 95 % interval [{low:.4f}, {high:.4f}]"]


# --- how claims are measured --------------------------------------------------------------


def cli(*args: str, timeout: float = 7200) -> dict:
    """`fatjax ARGS --json` in a fresh interpreter, as a user runs it: its JSON."""
    done = subprocess.run(
        [sys.executable, "-m", "fatjax", *args, "--json"], capture_output=True, text=True, timeout=timeout
    )
    if done.returncode != 0:
        tail = done.stderr.strip().splitlines()[-1:] or [f"exit {done.returncode}"]
        raise RuntimeError(f"fatjax {' '.join(args)}: {tail[0]}")
    return json.loads(done.stdout)


def _jax():
    import jax

    jax.config.update("jax_enable_x64", True)
    import fatjax

    return jax, fatjax


def _fmt(value: float) -> str:
    """Three significant figures, scientific below 1e-2, as the README's tables have them."""
    if value is None or not np.isfinite(value):
        return "-"
    return f"{value:.2e}" if abs(value) < 1e-2 and value != 0 else f"{value:.3g}"


def _percent(fraction: float) -> str:
    return f"{100 * fraction:.1f} %"


def _interval(ci) -> str:
    """A 95 % interval in percent, its ends rounded outwards (99.96 % shows as 99.9, not 100)."""
    low, high = np.floor(1000 * ci[0]) / 10, np.ceil(1000 * ci[1]) / 10
    return f"[{low:.1f}, {high:.1f}]"


def _study_errors(system: str, *options: str) -> tuple[dict, np.ndarray]:
    """`fatjax montecarlo SYSTEM OPTIONS --table F`: its JSON, and each member's final error
    `max_j |e_j(t1)|` from the table (nan where the solve failed)."""
    table = os.path.join(tempfile.mkdtemp(prefix="claims-study-"), "study.csv")
    study = cli("montecarlo", system, *options, "--table", table)
    with open(table) as file:
        header = file.readline().strip().split(",")
        column = header.index("final_error")
        errors = np.array([float(line.split(",")[column] or "nan") for line in file])
    return study, errors


# --- the claims ---------------------------------------------------------------------------

# The paper's setups from their own starts: `fatjax paper`.


def _paper() -> dict:
    report = cli("paper", "--out", tempfile.mkdtemp(prefix="claims-paper-"))
    return {
        name: {
            "state_names": info["state_names"],
            "x0": info["x0"],
            "final_state": info["final_state"],
            "within_tol": [abs(value) < TOLERANCE for value in info["final_state"]],
            "num_steps": info["num_steps"],
        }
        for name, info in report.items()
    }


def _paper_check(published, measured) -> list[str]:
    return close(published, measured, rel=1e-3, atol=1e-9)


def _paper_render(published) -> str:
    rows = ["| system | state | x0 | x(t1) | within 1e-2 |", "| --- | --- | ---: | ---: | :---: |"]
    for system, info in published.items():
        for name, start, end, ok in zip(info["state_names"], info["x0"], info["final_state"], info["within_tol"]):
            start_text = "pi" if np.isclose(start, np.pi) else f"{start:g}"
            rows.append(f"| {system} | {name} | {start_text} | {end:.2e} | {'yes' if ok else '**no**'} |")
    return "\n".join(rows)


# The claim over the basis order and the horizon.

ORDERS, HORIZONS = range(5), (5.0, 10.0, 15.0)
BLOW_UP = 10.0  # a final error above this is a diverged loop: its size is not a result


def _order_horizon_check(published, measured) -> list[str]:
    problems = []
    for key, row in measured.items():
        was = dict(published[key])
        if was["max_abs_final"] is not None and row["max_abs_final"] is not None and was["max_abs_final"] > BLOW_UP:
            if row["max_abs_final"] <= BLOW_UP:
                problems.append(f"{key}: published a blow-up, measured {row['max_abs_final']:.3g}")
            was["max_abs_final"] = row["max_abs_final"]
        problems += close(was, row, rel=1e-2, atol=1e-6, where=key)
    return problems


def _order_horizon() -> dict:
    jax, fatjax = _jax()
    rows = {}
    for name, make in (("unicycle", fatjax.paper.unicycle), ("rolling-ball", fatjax.paper.rolling_ball)):
        for t1 in HORIZONS:
            for order in ORDERS:
                rollout = fatjax.simulate(*make(order=order, t1=t1), options=fatjax.SolveOptions(max_steps=200_000))
                final = np.abs(np.asarray(rollout.final_state))
                ok = bool(rollout.successful) and bool(np.all(np.isfinite(final)))
                rows[f"{name}/{t1:g}/{order}"] = {
                    "result": fatjax.result_name(rollout.result),
                    "within_tol": int(np.sum(final < TOLERANCE)) if ok else None,
                    "states": int(final.size),
                    "max_abs_final": float(final.max()) if ok else None,
                }
    return rows


def _order_horizon_render(published) -> str:
    header = "| system | t1 | " + " | ".join(f"N = {n}" for n in ORDERS) + " |"
    rows = [header, "| --- | --- | " + " | ".join("---" for _ in ORDERS) + " |"]
    for name in ("unicycle", "rolling-ball"):
        for t1 in HORIZONS:
            cells = []
            for order in ORDERS:
                row = published[f"{name}/{t1:g}/{order}"]
                if row["within_tol"] is None:
                    cells.append(row["result"].replace("_", " "))
                else:
                    largest = "blow-up (> 10)" if row["max_abs_final"] > BLOW_UP else _fmt(row["max_abs_final"])
                    cells.append(f"{row['within_tol']}/{row['states']}, {largest}")
            rows.append(f"| {name.replace('-', ' ')} | {t1:g} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


# The paper's unicycle from 100,000 starts.


def _montecarlo_unicycle() -> dict:
    info = cli("montecarlo", "unicycle", "--n", "100000")
    return {
        "n": info["n"],
        "n_failed": info["n_failed"],
        "converged_fraction": info["converged_fraction"],
        "converged_fraction_ci95": info["converged_fraction_ci95"],
        "final_abs_quantiles": {
            name: {q: info["final_abs_quantiles"][name][q] for q in ("p50", "p99")} for name in info["state_names"]
        },
    }


def _montecarlo_check(published, measured) -> list[str]:
    problems = within(published["converged_fraction_ci95"], measured["converged_fraction"], "converged_fraction")
    problems += close(published["n_failed"], measured["n_failed"], where="n_failed")
    return problems + close(published["final_abs_quantiles"], measured["final_abs_quantiles"], rel=2e-2)


def _montecarlo_render(published) -> str:
    q = published["final_abs_quantiles"]
    rows = [
        "| starts | failed | every state within 1e-2 at t1 | 95 % interval | "
        + " | ".join(f"\\|{name}(t1)\\| p50 / p99" for name in q)
        + " |",
        "| ---: | ---: | ---: | ---: | " + " | ".join("---:" for _ in q) + " |",
        f"| {published['n']:,} | {published['n_failed']} | **{_percent(published['converged_fraction'])}** | "
        f"{_interval(published['converged_fraction_ci95'])} | "
        + " | ".join(f"{_fmt(v['p50'])} / {_fmt(v['p99'])}" for v in q.values())
        + " |",
    ]
    return "\n".join(rows)


# Worst case on the paper's unicycle: three seeds and the corner sweep that bounds them.


def _worst_unicycle() -> dict:
    jax, fatjax = _jax()
    import jax.numpy as jnp

    system, controller, _, t1 = fatjax.paper.unicycle()
    rows = {}
    for seed in range(3):
        info = cli("worst-case", "unicycle", "--budget", "512", "--seed", str(seed))
        rows[str(seed)] = {
            "final_error": info["final_error"],
            "found_by": info["found_by"],
            "random": info["random"]["final_error"],
            "x0": info["x0"],
        }

    def final_error(x0):
        rollout = fatjax.simulate(system, controller, x0, t1, n_points=2)
        return jnp.max(jnp.abs(system.error(rollout.final_state)))

    sweep = jax.jit(jax.vmap(final_error))
    corners = np.array([[sx * 5.0, sy * 5.0] for sx in (-1, 1) for sy in (-1, 1)])
    headings = np.linspace(-np.pi, np.pi, 1001)
    x0s = np.column_stack([np.repeat(corners, headings.size, axis=0), np.tile(headings, 4)])
    errors = np.asarray(sweep(jnp.asarray(x0s)))
    worst = x0s[np.argmax(errors)]
    step = headings[1] - headings[0]
    fine = np.column_stack([np.tile(worst[:2], (201, 1)), worst[2] + np.linspace(-step, step, 201)])
    rows["corner_sweep"] = max(float(errors.max()), float(np.max(np.asarray(sweep(jnp.asarray(fine))))))
    return rows


def _worst_unicycle_check(published, measured) -> list[str]:
    problems = close(published, measured, rel=1e-4, atol=1e-6)
    sweep = measured["corner_sweep"]
    for seed in range(3):
        found = measured[str(seed)]["final_error"]
        if not sweep * (1 - 1e-3) <= found:
            problems.append(f"seed {seed}: {found:.5g} is not within 0.1 % of the corner sweep {sweep:.5g}")
    return problems


def _worst_unicycle_render(published) -> str:
    rows = ["| seed | worst found | by | random, same budget | x0 |", "| ---: | ---: | --- | ---: | --- |"]
    for seed in range(3):
        row = published[str(seed)]
        x0 = ", ".join(f"{v:.3g}" for v in row["x0"])
        rows.append(f"| {seed} | {row['final_error']:.5g} | {row['found_by']} | {row['random']:.4g} | ({x0}) |")
    rows.append(f"| | corner sweep: **{published['corner_sweep']:.5g}** | | | |")
    return "\n".join(rows)


# Worst case on every plant of the zoo, against random sampling and a 4x larger study.

ZOO = ("unicycle", "rolling-ball", "brockett", "chained", "car", "trailer")
STUDY_SEED = 100  # the study's seed, apart from the searches' 0-2


def _worst_zoo() -> dict:
    rows = {}
    for system in ZOO:
        study, errors = _study_errors(system, "--n", "1024", "--seed", str(STUDY_SEED))
        row = {"study_worst": float(np.nanmax(errors)), "study_failed": study["n_failed"], "seeds": {}}
        for seed in range(3):
            info = cli("worst-case", system, "--budget", "256", "--seed", str(seed))
            row["seeds"][str(seed)] = {
                "final_error": info["final_error"],
                "found_by": info["found_by"],
                "search": info["search"]["final_error"],
                "random": info["random"]["final_error"],
                "sensitive": info["sensitive"],
                "seconds": info["seconds"],
            }
        rows[system] = row
    return rows


def _worst_zoo_check(published, measured) -> list[str]:
    problems = []
    for system in ZOO:
        old, new = published[system], measured[system]
        for seed, found in new["seeds"].items():
            where = f"{system} seed {seed}"
            if found["final_error"] < found["random"]:
                problems.append(
                    f"{where}: reports {found['final_error']:.4g}, less than random's {found['random']:.4g}"
                )
            was = old["seeds"][seed]
            if not (found["sensitive"] or was["sensitive"]):  # a chaotic loop's numbers are samples
                problems += close(was["final_error"], found["final_error"], rel=1e-3, where=where)
    return problems


def _worst_zoo_render(published) -> str:
    rows = [
        "| plant | search, seeds 0 / 1 / 2 | by | random, same budget | worst of a 1,024-member study | "
        "search / study (worst seed) | sensitive | time (s) |",
        "| --- | --- | --- | --- | ---: | ---: | :---: | ---: |",
    ]
    for system in ZOO:
        row = published[system]
        seeds = [row["seeds"][str(s)] for s in range(3)]
        ratio = min(s["final_error"] for s in seeds) / row["study_worst"]
        found = " / ".join(f"{s['final_error']:.4g}" for s in seeds)
        by = " / ".join(s["found_by"] for s in seeds)
        random = " / ".join(f"{s['random']:.4g}" for s in seeds)
        sensitive = "yes" if any(s["sensitive"] for s in seeds) else "no"
        seconds = np.median([s["seconds"] for s in seeds])
        rows.append(
            f"| {system} | {found} | {by} | {random} | {row['study_worst']:.4g} | {ratio:.2f} | {sensitive} | "
            f"{seconds:.0f} |"
        )
    return "\n".join(rows)


# Tuning the unicycle at t1 = 10 to what a study measures, over seeds.

TUNING_SEEDS = range(5)
TUNE_OPTIONS = ("--tol", "0.01", "--t1", "10", "--steps", "60", "--batch", "64")
# The tuning table, a row per label: the plant, the options that shape the controller (a
# study of the tuned parameters needs them too), and what is tuned to which objective
# (the default names where no --tune).
TUNING_ROWS = {
    "converged, a, b, gamma, dhat0": ("unicycle", (), ("--objective", "converged")),
    "terminal, a, b, gamma, dhat0": ("unicycle", (), ("--objective", "terminal")),
    "running, a, b, gamma, rate": ("unicycle", (), ("--objective", "running", "--tune", "a,b,gamma,rate")),
    "converged, a, b, gamma": ("unicycle", (), ("--objective", "converged", "--tune", "a,b,gamma")),
    "converged, a, b, gamma, rate": ("unicycle", (), ("--objective", "converged", "--tune", "a,b,gamma,rate")),
    "converged, a, b, gamma, period, dhat0 (state-fourier basis)": (
        "unicycle",
        ("--basis", "state-fourier"),
        ("--objective", "converged", "--tune", "a,b,gamma,period,dhat0"),
    ),
    # The state basis with the heading gain's growth tuned too (the stall guide's argument:
    # a state feedback through the basis is divided by a gain that grows like e^t).
    "converged, a, b, gamma, rate, period, dhat0 (state-fourier basis)": (
        "unicycle",
        ("--basis", "state-fourier"),
        ("--objective", "converged", "--tune", "a,b,gamma,rate,period,dhat0"),
    ),
    # A bounded state basis (Gaussian bumps on a grid over the default box, 3 a state),
    # its centres and radius tuned with the gains and dhat0.
    "converged, a, b, gamma, centers, radius, dhat0 (radial basis)": (
        "unicycle",
        ("--basis", "radial"),
        ("--objective", "converged", "--tune", "a,b,gamma,centers,radius,dhat0"),
    ),
}
HEADLINE = "converged, a, b, gamma, dhat0"
PARAMS = os.path.join(HERE, "results", "tuned")
# Where the tuning claims write parameter files: PARAMS when publishing (`--update`); `main`
# points it at a scratch folder otherwise, so that a check never overwrites what is published.
_params_folder = PARAMS


def _slug(row: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", row.lower()).strip("-")


def _tuning_claim(row: str) -> str:
    """The claim's name (a row of another plant than the unicycle says so in its label)."""
    return f"tuning-{_slug(row)}"


def _params_name(row: str, seed: int) -> str:
    return f"{TUNING_ROWS[row][0]}-{_slug(row)}-seed{seed}.json"


def _tuning_command(row: str) -> str:
    system, setup, tuning = TUNING_ROWS[row]
    return " ".join(("fatjax", "tune", system, *TUNE_OPTIONS, *setup, *tuning, "--seed S --json (S = 0..4)"))


def _tuning(row: str) -> dict:
    """One row of the tuning table: the command for each seed, its held-out report, and for
    the headline row a 10,000-member study of each seed's parameters."""
    system, setup, tuning = TUNING_ROWS[row]
    seeds = {}
    os.makedirs(_params_folder, exist_ok=True)
    for seed in TUNING_SEEDS:
        out = os.path.join(_params_folder, _params_name(row, seed))
        info = cli("tune", system, *TUNE_OPTIONS, *setup, *tuning, "--seed", str(seed), "--out", out)
        tuned = info["heldout"]["tuned_sign"]
        entry = {
            "params_file": os.path.relpath(os.path.join(PARAMS, _params_name(row, seed)), ROOT),
            "heldout": tuned["converged_fraction"],
            "heldout_ci95": tuned["converged_fraction_ci95"],
            "start": info["heldout"]["start"]["converged_fraction"],
            "peak_input": tuned["peak_input"]["max"] if tuned["peak_input"] else None,
            "restarts": len(info["restarts"]),
            "seconds": info["tune_seconds"],
        }
        if row == HEADLINE:
            study = cli("montecarlo", system, "--n", "10000", "--params", out, "--tol", "0.01")
            entry["study"] = study["converged_fraction"]
            entry["study_ci95"] = study["converged_fraction_ci95"]
        seeds[str(seed)] = entry
    return seeds


def _tuning_check(published, measured) -> list[str]:
    problems = []
    for seed, entry in measured.items():
        was = published[seed]
        problems += within(was["heldout_ci95"], entry["heldout"], f"seed {seed}: held-out")
        if "study" in was:
            problems += within(was["study_ci95"], entry["study"], f"seed {seed}: 10,000-member study")
    return problems


def _tuning_render(published: dict) -> str:
    """The tuning table, a row per row claim (`published`: claim name -> its values)."""
    rows = [
        "| objective, tuned | held-out within 1e-2, start -> tuned: median | worst seed | each seed 0-4 | "
        "peak \\|u\\| (worst) | time (median) |",
        "| --- | --- | --- | --- | ---: | ---: |",
    ]
    for row in TUNING_ROWS:
        seeds = published[_tuning_claim(row)]
        entries = [seeds[str(s)] for s in TUNING_SEEDS]
        fractions = [e["heldout"] for e in entries]
        order = np.argsort(fractions)
        median, worst = entries[order[len(order) // 2]], entries[order[0]]
        peaks = [e["peak_input"] for e in entries if e["peak_input"] is not None]
        rows.append(
            f"| {row} | {_percent(entries[0]['start'])} -> **{_percent(median['heldout'])}** "
            f"{_interval(median['heldout_ci95'])} | {_percent(worst['heldout'])} {_interval(worst['heldout_ci95'])} | "
            + ", ".join(f"{100 * f:.0f}" for f in fractions)
            + f" % | {max(peaks):.0f} | {np.median([e['seconds'] for e in entries]):.0f} s |"
        )
    return "\n".join(rows)


def _tuned_study_render(published: dict) -> str:
    seeds = published[_tuning_claim(HEADLINE)]
    rows = [
        "| seed | held-out (256) within 1e-2 | 10,000-member study within 1e-2 | restarts |",
        "| ---: | ---: | ---: | ---: |",
    ]
    for seed in TUNING_SEEDS:
        e = seeds[str(seed)]
        rows.append(
            f"| {seed} | {_percent(e['heldout'])} {_interval(e['heldout_ci95'])} | "
            f"{_percent(e['study'])} {_interval(e['study_ci95'])} | {e['restarts']} |"
        )
    return "\n".join(rows)


# FAT against the baselines from the same starts: `fatjax compare`.

COMPARED = {"unicycle": "unicycle", "chained": "chained (n = 4)"}


def _compare() -> dict:
    rows = {}
    for system in COMPARED:
        info = cli("compare", system, "--n", "32")
        rows[system] = {
            name: {
                "converged": c["converged"],
                "converged_ci95": c["converged_ci95"],
                "final_error_p50": c["final_error"][0],
                "final_error_p90": c["final_error"][1],
                "settling_time": c["settling_time"],
                "peak_input": c["peak_input"],
                "steps": c["steps"],
            }
            for name, c in info["controllers"].items()
        }
    return rows


def _compare_check(published, measured) -> list[str]:
    problems = []
    for system, controllers in measured.items():
        for name, row in controllers.items():
            was = published[system][name]
            where = f"{system}, {name}"
            problems += within(was["converged_ci95"], row["converged"], f"{where}: converged")
            for key in ("final_error_p50", "final_error_p90", "peak_input"):
                problems += close(was[key], row[key], rel=1e-2, where=f"{where}: {key}")
    return problems


def _compare_render(published) -> str:
    rows = [
        "| plant | controller | converged | final error p50 | p90 | settling (s) | peak \\|u\\| | steps |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for system, label in COMPARED.items():
        for name, row in published[system].items():
            settling = "-" if row["settling_time"] is None else f"{row['settling_time']:.1f}"
            rows.append(
                f"| {label} | {name} | {row['converged']:.2f} | {_fmt(row['final_error_p50'])} | "
                f"{_fmt(row['final_error_p90'])} | {settling} | {_fmt(row['peak_input'])} | {row['steps']:.0f} |"
            )
    return "\n".join(rows)


# Tuning each plant's controllers on their defaults (t1 = 5, converged within 0.05), one
# start each: a comparison of the controllers under one optimisation budget (the tuning
# table's rows are what restarts add).

GAIN_TUNING = (
    ("unicycle", "fat"),
    ("unicycle", "plain"),
    ("unicycle", "polar"),
    ("rolling-ball", "fat"),
    ("chained", "fat"),
    ("chained", "plain"),
    ("chained", "samson"),
)


def _gain_tuning() -> dict:
    rows = {}
    for system, controller in GAIN_TUNING:
        info = cli("tune", system, "--controller", controller, "--seed", "0", "--restarts", "1")
        start, tuned = info["heldout"]["start"], info["heldout"]["tuned_sign" if controller == "fat" else "tuned"]
        rows[f"{system}/{controller}"] = {
            "tuned": info["tuned"],
            "training_loss": [info["initial_loss"], info["final_loss"]],
            "heldout_loss": [start["loss"], tuned["loss"]],
            "converged": [start["converged_fraction"], tuned["converged_fraction"]],
            "converged_ci95": tuned["converged_fraction_ci95"],
            "peak_input": [start["peak_input"]["max"], tuned["peak_input"]["max"]],
            "seconds": info["tune_seconds"],
        }
    return rows


def _gain_tuning_check(published, measured) -> list[str]:
    problems = []
    for row, entry in measured.items():
        was = published[row]
        problems += within(was["converged_ci95"], entry["converged"][1], f"{row}: converged")
        problems += close(was["heldout_loss"], entry["heldout_loss"], rel=1e-2, where=f"{row}: held-out loss")
    return problems


def _gain_tuning_render(published) -> str:
    rows = [
        "| plant, controller (tuned) | training loss | held-out cost, start -> tuned | converged, start -> tuned | "
        "peak \\|u\\| | time |",
        "| --- | --- | --- | --- | --- | ---: |",
    ]
    for key, entry in published.items():
        system, controller = key.split("/")
        pair = lambda v: f"{_fmt(v[0])} -> {_fmt(v[1])}"  # noqa: E731
        rows.append(
            f"| {system.replace('-', ' ')}, {controller} (`{', '.join(entry['tuned'])}`) | "
            f"{pair(entry['training_loss'])} | {pair(entry['heldout_loss'])} | "
            f"{_percent(entry['converged'][0])} -> {_percent(entry['converged'][1])} | {pair(entry['peak_input'])} | "
            f"{entry['seconds']:.0f} s |"
        )
    return "\n".join(rows)


# Accessibility: the paper's section III.


# The unicycle under process noise `dx = (G u) dt + sigma dW` (fatjax.noise): each
# controller's converged fraction at t1 = 10 within 1e-2 as sigma grows, one CLI study per
# point (benchmarks/noise.py checks the noisy studies against an Euler-Maruyama loop and
# plots this table).

NOISE_SIGMAS = ("0", "0.01", "0.02", "0.05", "0.1")
NOISE_N = "512"
NOISE_CONTROLLERS = {
    "FAT (paper, Fig. 2)": (),
    "FAT tuned (converged; a, b, gamma, dhat0; seed 0)": (
        "--params",
        os.path.join("benchmarks", "results", "tuned", _params_name(HEADLINE, 0)),
    ),
    "polar law": ("--controller", "polar"),
    "projected feedback (no FAT terms)": ("--controller", "plain"),
}


def _noise() -> dict:
    rows = {}
    for name, options in NOISE_CONTROLLERS.items():
        options = tuple(os.path.join(ROOT, o) if o.endswith(".json") else o for o in options)
        rows[name] = {}
        for sigma in NOISE_SIGMAS:
            noise = ("--noise", sigma) if float(sigma) > 0 else ()
            info = cli("montecarlo", "unicycle", "--n", NOISE_N, "--tol", str(TOLERANCE), *options, *noise)
            rows[name][sigma] = {
                "converged": info["converged_fraction"],
                "converged_ci95": info["converged_fraction_ci95"],
                "failed": info["n_failed"],
                "final_error_p50": {state: q["p50"] for state, q in info["final_abs_quantiles"].items()},
            }
    return rows


def _noise_check(published, measured) -> list[str]:
    problems = []
    for name, points in measured.items():
        for sigma, row in points.items():
            was = published[name][sigma]
            problems += within(was["converged_ci95"], row["converged"], f"{name}, sigma {sigma}: converged")
            problems += close(was["failed"], row["failed"], where=f"{name}, sigma {sigma}: failed")
    return problems


def _noise_render(published) -> str:
    header = " | ".join(f"sigma = {sigma}" for sigma in NOISE_SIGMAS)
    rows = [f"| controller | {header} |", "| --- |" + " ---: |" * len(NOISE_SIGMAS)]
    for name, points in published.items():
        cells = " | ".join(
            f"{_percent(points[s]['converged'])} {_interval(points[s]['converged_ci95'])}" for s in NOISE_SIGMAS
        )
        rows.append(f"| {name} | {cells} |")
    return "\n".join(rows)


# Beyond the stall: does a configuration converge, or stop small? A controller that
# converges asymptotically does better at t1 = 20 than at 10, and at 1e-4 as at 1e-2; one
# that stalls does not. Each configuration's fraction of all members within each tolerance
# (a failed solve counts as not converged) on 1,000 starts of the default box (seed 7) at
# each horizon; a tuned row is each of its seeds' parameters, and the worst seed stands for
# it. The best FAT row of each cell (its worst seed) is checked on 10,000 starts, beside the
# best baseline.

STALL_T1S = ("10", "20")
STALL_TOLERANCES = ("0.01", "0.001", "0.0001")
STALL_SEED = "7"
STALL_N, STALL_CHECK_N = "1000", "10000"
STALL_PAPER = {"unicycle": "FAT, paper (Fig. 2)", "rolling-ball": "FAT, paper (Fig. 4)"}
STALL_BASELINES = {
    "unicycle": {
        "polar law": ("--controller", "polar"),
        "Samson's law (chained coordinates)": ("--controller", "samson"),
        "projected feedback": ("--controller", "plain"),
    },
    "rolling-ball": {"projected feedback": ("--controller", "plain")},
}


# The tuning rows studied: the best of each kind (a time basis with and without dhat0 and
# the gain's rate; each state basis), not every objective.
STALL_TUNED = (
    "converged, a, b, gamma, dhat0",
    "converged, a, b, gamma, rate",
    "converged, a, b, gamma, period, dhat0 (state-fourier basis)",
    "converged, a, b, gamma, rate, period, dhat0 (state-fourier basis)",
    "converged, a, b, gamma, centers, radius, dhat0 (radial basis)",
)


def _stall_configurations(system: str) -> dict[str, list[tuple]]:
    """Name -> the options of each of its variants (a tuned row: one per seed)."""
    configurations = {STALL_PAPER[system]: [()]}
    for row in STALL_TUNED:
        plant, setup, _ = TUNING_ROWS[row]
        if plant == system:
            configurations[f"FAT tuned: {row}"] = [
                (*setup, "--params", os.path.join(PARAMS, _params_name(row, seed))) for seed in TUNING_SEEDS
            ]
    return configurations | {name: [options] for name, options in STALL_BASELINES[system].items()}


def _stall_study(system: str, t1: str, n: str, options: tuple) -> dict:
    from fatjax.statistics import wilson_interval

    study, errors = _study_errors(system, "--n", n, "--seed", STALL_SEED, "--t1", t1, *options)
    within = {tol: int(np.sum(np.nan_to_num(errors, nan=np.inf) < float(tol))) for tol in STALL_TOLERANCES}
    return {
        "failed": study["n_failed"],
        "fraction": {tol: count / errors.size for tol, count in within.items()},
        "ci95": {tol: list(wilson_interval(count, errors.size)) for tol, count in within.items()},
    }


def _worst_variant(variants: list[dict], t1: str, tol: str) -> int:
    return int(np.argmin([v[t1]["fraction"][tol] for v in variants]))


def _stall() -> dict:
    plants = {}
    for system in STALL_PAPER:
        configurations = _stall_configurations(system)
        rows = {
            name: [{t1: _stall_study(system, t1, STALL_N, options) for t1 in STALL_T1S} for options in variants]
            for name, variants in configurations.items()
        }
        best = {}
        for t1 in STALL_T1S:
            for tol in STALL_TOLERANCES:
                cell = {}
                for kind in ("FAT", "baseline"):
                    names = [n for n in rows if n.startswith("FAT") == (kind == "FAT")]
                    name = max(names, key=lambda n: rows[n][_worst_variant(rows[n], t1, tol)][t1]["fraction"][tol])
                    variant = _worst_variant(rows[name], t1, tol)
                    cell[kind] = {"name": name, "variant": variant, "options": list(configurations[name][variant])}
                best[f"{t1}/{tol}"] = cell
        # The 10,000-member checks, one study per (configuration, variant, t1).
        checked = {}
        for key, cell in best.items():
            t1 = key.split("/")[0]
            for entry in cell.values():
                study = (entry["name"], entry["variant"], t1)
                if study not in checked:
                    checked[study] = _stall_study(system, t1, STALL_CHECK_N, tuple(entry["options"]))
                tol = key.split("/")[1]
                entry |= {k: checked[study][k][tol] for k in ("fraction", "ci95")}
                entry["failed"] = checked[study]["failed"]
                entry["options"] = [os.path.relpath(o, ROOT) if o.endswith(".json") else o for o in entry["options"]]
        plants[system] = {"rows": rows, "best": best}
    return plants


def _stall_check(published, measured) -> list[str]:
    problems = []
    for system, plant in measured.items():
        was = published[system]
        for name, variants in plant["rows"].items():
            for i, variant in enumerate(variants):
                for t1, study in variant.items():
                    for tol, fraction in study["fraction"].items():
                        where = f"{system}, {name} [{i}], t1 {t1}, tol {tol}"
                        problems += within(was["rows"][name][i][t1]["ci95"][tol], fraction, where)
        for key, cell in plant["best"].items():
            for kind, entry in cell.items():
                where = f"{system}, best {kind} at t1/tol {key} ({STALL_CHECK_N} starts)"
                problems += within(was["best"][key][kind]["ci95"], entry["fraction"], where)
    return problems


def _stall_render(published) -> str:
    """Per plant: every configuration's fractions (a tuned row: its worst seed, the median
    in brackets), then the best FAT row and the best baseline of each cell on 10,000 starts."""
    columns = [(t1, tol) for t1 in STALL_T1S for tol in STALL_TOLERANCES]
    header = " | ".join(f"t1 {t1}, {float(tol):.0e}" for t1, tol in columns)
    lines = []
    for system, plant in published.items():
        lines += [f"**{system}**, {STALL_N} starts (seed {STALL_SEED}): within tol at t1, of all starts", ""]
        lines += [f"| configuration | {header} | failed at t1 20 |", "| --- |" + " ---: |" * (len(columns) + 1)]
        for name, variants in plant["rows"].items():
            cells = []
            for t1, tol in columns:
                fractions = sorted(v[t1]["fraction"][tol] for v in variants)
                median = f" ({100 * fractions[len(fractions) // 2]:.1f})" if len(fractions) > 1 else ""
                cells.append(f"{100 * fractions[0]:.1f}{median} %")
            failed = max(v["20"]["failed"] for v in variants)
            lines.append(f"| {name} | {' | '.join(cells)} | {failed} |")
        lines += ["", f"| t1, tol | best FAT (worst seed), {STALL_CHECK_N} starts | best baseline |"]
        lines.append("| --- | --- | --- |")
        for key, cell in plant["best"].items():
            t1, tol = key.split("/")
            fat, base = cell["FAT"], cell["baseline"]
            seed = f", seed {fat['variant']}" if fat["name"].startswith("FAT tuned") else ""
            lines.append(
                f"| {t1}, {float(tol):.0e} | {fat['name']}{seed}: **{_percent(fat['fraction'])}** "
                f"{_interval(fat['ci95'])} | {base['name']}: {_percent(base['fraction'])} {_interval(base['ci95'])} |"
            )
        lines.append("")
    return "\n".join(lines).rstrip("\n")


def _accessibility() -> dict:
    return {
        "unicycle": cli("check", "unicycle")["rank"],
        "rolling-ball": cli("check", "rolling-ball")["rank"],
        "rolling-ball restructured": cli("check", "rolling-ball", "--restructured")["rank"],
    }


CLAIMS = (
    Claim("paper", "fatjax paper --json", _paper, _paper_check, _paper_render, quick=True),
    Claim(
        "accessibility",
        "fatjax check unicycle; fatjax check rolling-ball [--restructured]",
        _accessibility,
        lambda published, measured: close(published, measured),
        quick=True,
    ),
    Claim(
        "order-horizon",
        "python benchmarks/claims.py --only order-horizon",
        _order_horizon,
        _order_horizon_check,
        _order_horizon_render,
    ),
    Claim(
        "montecarlo-unicycle",
        "fatjax montecarlo unicycle --n 100000 --json",
        _montecarlo_unicycle,
        _montecarlo_check,
        _montecarlo_render,
    ),
    Claim(
        "worst-case-unicycle",
        "fatjax worst-case unicycle --budget 512 --seed S --json (S = 0, 1, 2)",
        _worst_unicycle,
        _worst_unicycle_check,
        _worst_unicycle_render,
        quick=True,
    ),
    Claim(
        "worst-case-zoo",
        "fatjax worst-case SYSTEM --budget 256 --seed S --json; fatjax montecarlo SYSTEM --n 1024 --seed 100 --table F",
        _worst_zoo,
        _worst_zoo_check,
        _worst_zoo_render,
    ),
    Claim("compare", "fatjax compare SYSTEM --n 32 --json", _compare, _compare_check, _compare_render),
    Claim(
        "gain-tuning",
        "fatjax tune SYSTEM --controller NAME --seed 0 --restarts 1 --json",
        _gain_tuning,
        _gain_tuning_check,
        _gain_tuning_render,
    ),
    Claim(
        "noise",
        f"fatjax montecarlo unicycle --n {NOISE_N} --tol 0.01 [--controller C | --params F] --noise SIGMA --json",
        _noise,
        _noise_check,
        _noise_render,
        # It studies the headline row's seed-0 parameters.
        after=(_tuning_claim(HEADLINE),),
    ),
    *(
        Claim(_tuning_claim(row), _tuning_command(row), functools.partial(_tuning, row), _tuning_check)
        for row in TUNING_ROWS
    ),
    # It studies the tuning rows' published parameters.
    Claim(
        "beyond-the-stall",
        f"fatjax montecarlo SYSTEM --n {STALL_N} --seed {STALL_SEED} --t1 T [--controller C | --params F] "
        "--table F (T = 10, 20); the best of each cell again with --n 10000",
        _stall,
        _stall_check,
        _stall_render,
        after=tuple(_tuning_claim(row) for row in STALL_TUNED),
    ),
)
# Tables drawn from several claims' measurements (rendered, not measured twice): block name
# -> (the claims it reads, render({claim: values})).
_TUNING_CLAIMS = tuple(_tuning_claim(row) for row in TUNING_ROWS)
RENDERINGS = {
    "tuning": (_TUNING_CLAIMS, _tuning_render),
    "tuned-study": ((_tuning_claim(HEADLINE),), _tuned_study_render),
}


# --- the command line ---------------------------------------------------------------------


def load_published(path: str = PUBLISHED) -> dict:
    if not os.path.exists(path):
        return {}
    with open(path) as file:
        return json.load(file)


def renderings(published: dict) -> dict[str, str]:
    """Every README table, by its marker name, from the published numbers."""
    tables = {}
    for claim in CLAIMS:
        if claim.render is not None and claim.name in published:
            tables[claim.name] = claim.render(published[claim.name]["values"])
    for name, (sources, render) in RENDERINGS.items():
        if all(source in published for source in sources):
            tables[name] = render({source: published[source]["values"] for source in sources})
    return tables


_BLOCK = re.compile(r"(<!-- claim: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /claim -->)", re.S)


def rewrite(text: str, tables: dict[str, str]) -> str:
    """`text` with every marked block replaced by its table."""
    return _BLOCK.sub(
        lambda m: m.group(1) + tables.get(m.group("name"), m.group("body").rstrip("\n")) + "\n" + m.group(4), text
    )


def stale_documents(published: dict, documents=DOCUMENTS) -> list[str]:
    """Marked blocks that differ from their rendering, or name no claim."""
    tables, problems = renderings(published), []
    for path in documents:
        with open(path) as file:
            text = file.read()
        for match in _BLOCK.finditer(text):
            name = match.group("name")
            if name not in tables:
                problems.append(f"{os.path.basename(path)}: block {name!r} names no published claim")
            elif match.group("body").rstrip("\n") != tables[name]:
                problems.append(f"{os.path.basename(path)}: the {name!r} table is not what claims.json renders")
    return problems


def measured(claims, jobs: int = 1):
    """`(claim, values or the exception it raised)` for each claim, as each finishes, with
    up to `jobs` measured at once. Why: a claim's work is mostly `fatjax tune` processes,
    one CPU core each, so two claims can run side by side on two cores. A claim starts once
    the claims it reads (`after`) among `claims` have finished; if one of those failed, it
    fails too, as it would read their outputs of before."""
    names = {claim.name for claim in claims}

    def measure(claim):
        try:
            return claim, claim.measure()
        except Exception as error:  # reported by the caller: a claim that cannot be measured
            return claim, error

    pending, running, finished, failed = list(claims), set(), set(), set()
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        while pending or running:
            ready = [c for c in pending if all(n in finished or n not in names for n in c.after)]
            if not ready and not running:  # nothing to wait for: every pending claim waits on another
                raise ValueError(f"claims that read each other: {', '.join(c.name for c in pending)}")
            for claim in ready:
                pending.remove(claim)
                if broken := [n for n in claim.after if n in failed]:
                    failed.add(claim.name)
                    finished.add(claim.name)
                    yield claim, RuntimeError(f"it reads {', '.join(broken)}, which could not be measured")
                else:
                    running.add(pool.submit(measure, claim))
            if not running:
                continue
            done, running = concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
            for future in done:
                claim, values = future.result()
                finished.add(claim.name)
                if isinstance(values, Exception):
                    failed.add(claim.name)
                yield claim, values


def _unmeasured(error: Exception) -> str:
    return f"could not be measured: {type(error).__name__}: {error}"


def check(claims, published: dict, jobs: int = 1) -> dict[str, list[str]]:
    """Each claim measured again against its published numbers: `{name: problems}` for
    those that no longer hold (a claim never published, or one that fails to run, fails),
    in the order of `claims`."""
    failures = {claim.name: ["not published: run --update"] for claim in claims if claim.name not in published}
    for claim, values in measured([c for c in claims if c.name in published], jobs):
        if isinstance(values, Exception):  # a claim that cannot be measured does not hold
            failures[claim.name] = [_unmeasured(values)]
        elif problems := claim.check(published[claim.name]["values"], values):
            failures[claim.name] = problems
    return {claim.name: failures[claim.name] for claim in claims if claim.name in failures}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true", help="measure again and compare with what is published")
    mode.add_argument("--update", action="store_true", help="measure, publish, rewrite the README's tables")
    mode.add_argument("--render", action="store_true", help="rewrite the README's tables from what is published")
    mode.add_argument("--list", action="store_true", help="list the claims and their commands")
    parser.add_argument("--quick", action="store_true", help="only the quick claims (what CI checks)")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="only these claims")
    parser.add_argument("--jobs", type=int, default=1, metavar="N", help="claims measured at once (default 1)")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        print(f"claims.py: --jobs must be a positive integer, got {args.jobs}", file=sys.stderr)
        return 2
    claims = [c for c in CLAIMS if (not args.quick or c.quick) and (not args.only or c.name in args.only)]
    if args.only and len(claims) != len(set(args.only)):
        known = ", ".join(c.name for c in CLAIMS)
        print(f"claims.py: --only names claims of {known}", file=sys.stderr)
        return 2
    if args.list:
        for claim in claims:
            print(f"{claim.name}{' (quick)' if claim.quick else ''}: {claim.command}")
        return 0
    published = load_published()
    if args.render:
        _write_documents(published)
        return 0
    if not args.update:
        global _params_folder
        _params_folder = tempfile.mkdtemp(prefix="fatjax-claims-")
    if args.check:
        failures = check(claims, published, args.jobs)
        stale = stale_documents(published)
        for name, problems in failures.items():
            print(f"FAILS {name}:", *problems, sep="\n  ")
        for problem in stale:
            print(f"STALE {problem}")
        for claim in claims:
            if claim.name not in failures:
                print(f"holds {claim.name}")
        return 1 if failures or stale else 0
    stamp = {"date": datetime.date.today().isoformat(), "commit": _common.commit()}
    unmeasured = []
    for claim, values in measured(claims, args.jobs):
        if isinstance(values, Exception):
            print(f"FAILS {claim.name}: {_unmeasured(values)}", flush=True)
            unmeasured.append(claim.name)
            continue
        print(f"{claim.name}: {claim.command}", flush=True)
        print(json.dumps(values, indent=1) if claim.render is None else claim.render(values), flush=True)
        if args.update:
            # Published as soon as measured (a long update cut short keeps what it finished),
            # into what is published now (another run, of other claims, may have written).
            published = load_published() | {claim.name: {"command": claim.command, **stamp, "values": values}}
            os.makedirs(os.path.dirname(PUBLISHED), exist_ok=True)
            with open(PUBLISHED, "w") as file:
                json.dump(published, file, indent=1)
                file.write("\n")
            _write_documents(published)
    return 1 if unmeasured else 0


def _write_documents(published: dict) -> None:
    tables = renderings(published)
    for path in DOCUMENTS:
        with open(path) as file:
            text = file.read()
        with open(path, "w") as file:
            file.write(rewrite(text, tables))


if __name__ == "__main__":
    sys.exit(main())
