"""Beyond the stall: does a configuration converge, or stop small? A controller that converges
asymptotically does better at t1 = 20 than at 10, and at 1e-4 as at 1e-2; one that stalls
does not."""

from __future__ import annotations

import os

import numpy as np

from . import tuning
from ._core import ROOT, Claim, interval, percent, study_errors, within

# Each configuration's fraction of all members within each tolerance (a failed solve counts
# as not converged) on 1,000 starts of the default box (seed 7) at each horizon; a tuned row is
# each of its seeds' parameters, and the worst seed stands for it. The best FAT row of each cell
# (its worst seed) is checked on 10,000 starts, beside the best baseline.
T1S = ("10", "20")
TOLERANCES = ("0.01", "0.001", "0.0001")
SEED = "7"
N, CHECK_N = "1000", "10000"
PAPER = {"unicycle": "FAT, paper (Fig. 2)", "rolling-ball": "FAT, paper (Fig. 4)"}
BASELINES = {
    "unicycle": {
        "polar law": ("--controller", "polar"),
        "Samson's law (chained coordinates)": ("--controller", "samson"),
        "projected feedback": ("--controller", "plain"),
    },
    "rolling-ball": {"projected feedback": ("--controller", "plain")},
}
# The tuning rows studied: the best of each kind (a time basis with and without dhat0 and
# the gain's rate; each state basis), not every objective.
TUNED = (
    "converged, a, b, gamma, dhat0",
    "converged, a, b, gamma, rate",
    "converged, a, b, gamma, period, dhat0 (state-fourier basis)",
    "converged, a, b, gamma, rate, period, dhat0 (state-fourier basis)",
    "converged, a, b, gamma, centers, radius, dhat0 (radial basis)",
)


def _configurations(system: str) -> dict[str, list[tuple]]:
    """Name -> the options of each of its variants (a tuned row: one per seed)."""
    configurations = {PAPER[system]: [()]}
    for row in TUNED:
        plant, setup, _ = tuning.ROWS[row]
        if plant == system:
            configurations[f"FAT tuned: {row}"] = [
                (*setup, "--params", os.path.join(tuning.PARAMS, tuning.params_name(row, seed)))
                for seed in tuning.SEEDS
            ]
    return configurations | {name: [options] for name, options in BASELINES[system].items()}


def _study(system: str, t1: str, n: str, options: tuple) -> dict:
    from fatjax.statistics import wilson_interval

    study, errors = study_errors(system, "--n", n, "--seed", SEED, "--t1", t1, *options)
    counts = {tol: int(np.sum(np.nan_to_num(errors, nan=np.inf) < float(tol))) for tol in TOLERANCES}
    ci95 = {tol: list(wilson_interval(count, errors.size)) for tol, count in counts.items()}
    return {"failed": study["n_failed"], "fraction": {tol: k / errors.size for tol, k in counts.items()}, "ci95": ci95}


def _stall() -> dict:
    worst_variant = lambda variants, t1, tol: int(np.argmin([v[t1]["fraction"][tol] for v in variants]))
    plants = {}
    for system in PAPER:
        configurations = _configurations(system)
        rows = {
            name: [{t1: _study(system, t1, N, options) for t1 in T1S} for options in variants]
            for name, variants in configurations.items()
        }
        best = {}
        for t1 in T1S:
            for tol in TOLERANCES:
                cell = {}
                for kind in ("FAT", "baseline"):
                    names = [n for n in rows if n.startswith("FAT") == (kind == "FAT")]
                    name = max(names, key=lambda n: rows[n][worst_variant(rows[n], t1, tol)][t1]["fraction"][tol])
                    variant = worst_variant(rows[name], t1, tol)
                    cell[kind] = {"name": name, "variant": variant, "options": list(configurations[name][variant])}
                best[f"{t1}/{tol}"] = cell
        # The 10,000-member checks, one study per (configuration, variant, t1).
        checked = {}
        for key, cell in best.items():
            t1, tol = key.split("/")
            for entry in cell.values():
                study = (entry["name"], entry["variant"], t1)
                if study not in checked:
                    checked[study] = _study(system, t1, CHECK_N, tuple(entry["options"]))
                entry |= {k: checked[study][k][tol] for k in ("fraction", "ci95")}
                entry["failed"] = checked[study]["failed"]
                entry["options"] = [os.path.relpath(o, ROOT) if o.endswith(".json") else o for o in entry["options"]]
        plants[system] = {"rows": rows, "best": best}
    return plants


def _check(published, measured) -> list[str]:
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
                where = f"{system}, best {kind} at t1/tol {key} ({CHECK_N} starts)"
                problems += within(was["best"][key][kind]["ci95"], entry["fraction"], where)
    return problems


def _render(published) -> str:
    """Per plant: every configuration's fractions (a tuned row: its worst seed, the median
    in brackets), then the best FAT row and the best baseline of each cell on 10,000 starts."""
    columns = [(t1, tol) for t1 in T1S for tol in TOLERANCES]
    header = " | ".join(f"t1 {t1}, {float(tol):.0e}" for t1, tol in columns)
    lines = []
    for system, plant in published.items():
        lines += [f"**{system}**, {N} starts (seed {SEED}): within tol at t1, of all starts", ""]
        lines += [f"| configuration | {header} | failed at t1 20 |", "| --- |" + " ---: |" * (len(columns) + 1)]
        for name, variants in plant["rows"].items():
            cells = []
            for t1, tol in columns:
                fractions = sorted(v[t1]["fraction"][tol] for v in variants)
                median = f" ({100 * fractions[len(fractions) // 2]:.1f})" if len(fractions) > 1 else ""
                cells.append(f"{100 * fractions[0]:.1f}{median} %")
            failed = max(v["20"]["failed"] for v in variants)
            lines.append(f"| {name} | {' | '.join(cells)} | {failed} |")
        lines += ["", f"| t1, tol | best FAT (worst seed), {CHECK_N} starts | best baseline |", "| --- | --- | --- |"]
        for key, cell in plant["best"].items():
            t1, tol = key.split("/")
            fat, base = cell["FAT"], cell["baseline"]
            seed = f", seed {fat['variant']}" if fat["name"].startswith("FAT tuned") else ""
            lines.append(
                f"| {t1}, {float(tol):.0e} | {fat['name']}{seed}: **{percent(fat['fraction'])}** "
                f"{interval(fat['ci95'])} | {base['name']}: {percent(base['fraction'])} {interval(base['ci95'])} |"
            )
        lines.append("")
    return "\n".join(lines).rstrip("\n")


CLAIMS = (
    Claim(
        "beyond-the-stall",
        f"fatjax montecarlo SYSTEM --n {N} --seed {SEED} --t1 T [--controller C | --params F] "
        "--table F (T = 10, 20); the best of each cell again with --n 10000",
        _stall,
        _check,
        _render,
        after=tuple(tuning.claim_name(row) for row in TUNED),  # it studies the tuning rows' parameters
    ),
)
