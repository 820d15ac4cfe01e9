"""Monte-Carlo studies: the paper's unicycle from 100,000 starts, FAT against the baselines,
the loop under process noise, and how often a sequential study's interval covers."""

from __future__ import annotations

import functools
import os

import numpy as np

from . import tuning
from ._core import ROOT, TOLERANCE, Claim, cli, close, fmt, interval, percent, within


def _unicycle() -> dict:
    info = cli("montecarlo", "unicycle", "--n", "100000")
    quantiles = {s: {q: info["final_abs_quantiles"][s][q] for q in ("p50", "p99")} for s in info["state_names"]}
    keys = ("n", "n_failed", "converged_fraction", "converged_fraction_ci95")
    return {key: info[key] for key in keys} | {"final_abs_quantiles": quantiles}


def _unicycle_check(published, measured) -> list[str]:
    problems = within(published["converged_fraction_ci95"], measured["converged_fraction"], "converged_fraction")
    problems += close(published["n_failed"], measured["n_failed"], where="n_failed")
    return problems + close(published["final_abs_quantiles"], measured["final_abs_quantiles"], rel=2e-2)


def _unicycle_render(published) -> str:
    q = published["final_abs_quantiles"]
    states = " | ".join(f"\\|{name}(t1)\\| p50 / p99" for name in q)
    quantiles = " | ".join(f"{fmt(v['p50'])} / {fmt(v['p99'])}" for v in q.values())
    rows = [f"| starts | failed | every state within 1e-2 at t1 | 95 % interval | {states} |"]
    rows.append("| ---: | ---: | ---: | ---: | " + " | ".join("---:" for _ in q) + " |")
    rows.append(
        f"| {published['n']:,} | {published['n_failed']} | **{percent(published['converged_fraction'])}** | "
        f"{interval(published['converged_fraction_ci95'])} | {quantiles} |"
    )
    return "\n".join(rows)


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


def _converged_and(published, measured, keys: tuple[str, ...], rel: float) -> list[str]:
    """Over a table `{row: {column: cell}}`: each cell's converged fraction inside its published
    interval, and its `keys` close to the published ones."""
    problems = []
    for name, cells in measured.items():
        for column, cell in cells.items():
            was, where = published[name][column], f"{name}, {column}"
            problems += within(was["converged_ci95"], cell["converged"], f"{where}: converged")
            problems += [p for key in keys for p in close(was[key], cell[key], rel=rel, where=f"{where}: {key}")]
    return problems


def _compare_check(published, measured) -> list[str]:
    return _converged_and(published, measured, ("final_error_p50", "final_error_p90", "peak_input"), rel=1e-2)


def _compare_render(published) -> str:
    rows = [
        "| plant | controller | converged | final error p50 | p90 | settling (s) | peak \\|u\\| | steps |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for system, label in COMPARED.items():
        for name, row in published[system].items():
            settling = "-" if row["settling_time"] is None else f"{row['settling_time']:.1f}"
            rows.append(
                f"| {label} | {name} | {row['converged']:.2f} | {fmt(row['final_error_p50'])} | "
                f"{fmt(row['final_error_p90'])} | {settling} | {fmt(row['peak_input'])} | {row['steps']:.0f} |"
            )
    return "\n".join(rows)


# The unicycle under process noise `dx = (G u) dt + sigma dW`: each controller's converged
# fraction at t1 = 10 within 1e-2 as sigma grows (benchmarks/noise.py checks the noisy studies
# against an independent Euler-Maruyama loop and plots this table).
NOISE_SIGMAS = ("0", "0.01", "0.02", "0.05", "0.1")
NOISE_N = "512"
NOISE_CONTROLLERS = {
    "FAT (paper, Fig. 2)": (),
    "FAT tuned (converged; a, b, gamma, dhat0; seed 0)": (
        "--params",
        os.path.join("benchmarks", "results", "tuned", tuning.params_name(tuning.HEADLINE, 0)),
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


def _noise_render(published) -> str:
    header = " | ".join(f"sigma = {sigma}" for sigma in NOISE_SIGMAS)
    rows = [f"| controller | {header} |", "| --- |" + " ---: |" * len(NOISE_SIGMAS)]
    cell = lambda point: f"{percent(point['converged'])} {interval(point['converged_ci95'])}"
    rows += [f"| {name} | {' | '.join(cell(points[s]) for s in NOISE_SIGMAS)} |" for name, points in published.items()]
    return "\n".join(rows)


# A sequential study (`stop=fatjax.UntilInterval(H)`) adds members a look of `chunk_size` at a
# time until the converged fraction's Wilson interval has half-width <= H; looking repeatedly
# can move the final interval's coverage from its nominal 95 %. Measured on Bernoulli(p)
# members with fatjax's own interval and rule, against fixed-size studies of the median size.
COVERAGE_CASES = [(p, h, look) for p in (0.02, 0.13, 0.5) for h in (0.02, 0.01) for look in (64, 512)]
COVERAGE_REPLICATIONS, COVERAGE_CAP = 4000, 200_000


def _coverage() -> dict:
    from fatjax.statistics import wilson_interval

    rng, rows = np.random.default_rng(0), []
    for p, h, look in COVERAGE_CASES:
        counts = np.cumsum(rng.binomial(look, p, size=(COVERAGE_REPLICATIONS, COVERAGE_CAP // look)), axis=1)
        stopped, covered = [], []
        for path in counts:
            for k, successes in enumerate(path):
                low, high = wilson_interval(int(successes), look * (k + 1))
                if (high - low) / 2 <= h or k == len(path) - 1:
                    stopped.append(look * (k + 1))
                    covered.append(low <= p <= high)
                    break
        median = int(np.median(stopped))
        draws = rng.binomial(median, p, size=COVERAGE_REPLICATIONS)
        fixed = float(np.mean([low <= p <= high for low, high in (wilson_interval(int(k), median) for k in draws)]))
        sequential = float(np.mean(covered))
        rows.append(dict(p=p, half_width=h, look=look, median_n=median, sequential=sequential, fixed=fixed))
    return {"replications": COVERAGE_REPLICATIONS, "rows": rows}


def _coverage_render(published) -> str:
    se = np.sqrt(0.95 * 0.05 / published["replications"])
    rows = [
        f"| true fraction | half-width H | look every | median size | coverage, sequential | fixed size (+-{se:.3f}) |",
        "| ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in published["rows"]:
        rows.append(
            f"| {r['p']:g} | {r['half_width']:g} | {r['look']} | {r['median_n']:,} | "
            f"{100 * r['sequential']:.1f} % | {100 * r['fixed']:.1f} % |"
        )
    return "\n".join(rows)


CLAIMS = (
    Claim(
        "montecarlo-unicycle",
        "fatjax montecarlo unicycle --n 100000 --json",
        _unicycle,
        _unicycle_check,
        _unicycle_render,
    ),
    Claim("compare", "fatjax compare SYSTEM --n 32 --json", _compare, _compare_check, _compare_render),
    Claim(
        "noise",
        f"fatjax montecarlo unicycle --n {NOISE_N} --tol 0.01 [--controller C | --params F] --noise SIGMA --json",
        _noise,
        functools.partial(_converged_and, keys=("failed",), rel=1e-3),
        _noise_render,
        after=(tuning.claim_name(tuning.HEADLINE),),  # it studies the headline row's seed-0 parameters
    ),
    Claim(
        "sequential-coverage",
        "python benchmarks/claims --only sequential-coverage",
        _coverage,
        lambda published, measured: close(published, measured, rel=1e-12),  # one seeded generator
        _coverage_render,
    ),
)
