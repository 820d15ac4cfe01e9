"""Tuning: the unicycle tuned at t1 = 10 to what a study measures, each objective over five
seeds (with restarts), and each plant's controllers tuned once on their defaults."""

from __future__ import annotations

import functools
import os
import re

import numpy as np

from ._core import HERE, ROOT, Claim, cli, close, fmt, interval, percent, within

SEEDS = range(5)
OPTIONS = ("--tol", "0.01", "--t1", "10", "--steps", "60", "--batch", "64")
# A row per label: the plant, the options that shape the controller (a study of the tuned
# parameters needs them too), and what is tuned to which objective (default names where no --tune).
ROWS = {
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
    # A bounded state basis (Gaussian bumps on a grid over the default box, 3 a state), its
    # centres and radius tuned with the gains and dhat0.
    "converged, a, b, gamma, centers, radius, dhat0 (radial basis)": (
        "unicycle",
        ("--basis", "radial"),
        ("--objective", "converged", "--tune", "a,b,gamma,centers,radius,dhat0"),
    ),
}
HEADLINE = "converged, a, b, gamma, dhat0"
PARAMS = os.path.join(HERE, "results", "tuned")
# Where the tuning claims write parameter files: PARAMS when publishing (`--update`); a check
# points it at a scratch folder, so that it never overwrites what is published.
params_folder = PARAMS


def _slug(row: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", row.lower()).strip("-")


def claim_name(row: str) -> str:
    return f"tuning-{_slug(row)}"


def params_name(row: str, seed: int) -> str:
    return f"{ROWS[row][0]}-{_slug(row)}-seed{seed}.json"


def _measure(row: str) -> dict:
    """One row: each seed's held-out report, and for the headline row a 10,000-member study of its parameters."""
    system, setup, objective = ROWS[row]
    seeds = {}
    os.makedirs(params_folder, exist_ok=True)
    for seed in SEEDS:
        out = os.path.join(params_folder, params_name(row, seed))
        info = cli("tune", system, *OPTIONS, *setup, *objective, "--seed", str(seed), "--out", out)
        tuned = info["heldout"]["tuned_sign"]
        entry = {
            "params_file": os.path.relpath(os.path.join(PARAMS, params_name(row, seed)), ROOT),
            "heldout": tuned["converged_fraction"],
            "heldout_ci95": tuned["converged_fraction_ci95"],
            "start": info["heldout"]["start"]["converged_fraction"],
            "peak_input": tuned["peak_input"]["max"] if tuned["peak_input"] else None,
            "restarts": len(info["restarts"]),
        }
        if row == HEADLINE:
            study = cli("montecarlo", system, "--n", "10000", "--params", out, "--tol", "0.01")
            entry |= {"study": study["converged_fraction"], "study_ci95": study["converged_fraction_ci95"]}
        seeds[str(seed)] = entry
    return seeds


def _check(published, measured) -> list[str]:
    problems = []
    for seed, entry in measured.items():
        was = published[seed]
        problems += within(was["heldout_ci95"], entry["heldout"], f"seed {seed}: held-out")
        if "study" in was:
            problems += within(was["study_ci95"], entry["study"], f"seed {seed}: 10,000-member study")
    return problems


def _table(published: dict) -> str:
    """The tuning table, a row per row claim (`published`: claim name -> its values)."""
    rows = [
        "| objective, tuned | held-out within 1e-2, start -> tuned: median | worst seed | each seed 0-4 | "
        "peak \\|u\\| (worst) |",
        "| --- | --- | --- | --- | ---: |",
    ]
    for row in ROWS:
        entries = [published[claim_name(row)][str(s)] for s in SEEDS]
        fractions = [e["heldout"] for e in entries]
        order = np.argsort(fractions)
        median, worst = entries[order[len(order) // 2]], entries[order[0]]
        peaks = [e["peak_input"] for e in entries if e["peak_input"] is not None]
        rows.append(
            f"| {row} | {percent(entries[0]['start'])} -> **{percent(median['heldout'])}** "
            f"{interval(median['heldout_ci95'])} | {percent(worst['heldout'])} {interval(worst['heldout_ci95'])} | "
            + ", ".join(f"{100 * f:.0f}" for f in fractions)
            + f" % | {max(peaks):.0f} |"
        )
    return "\n".join(rows)


def _tuned_study(published: dict) -> str:
    seeds = published[claim_name(HEADLINE)]
    rows = [
        "| seed | held-out (256) within 1e-2 | 10,000-member study within 1e-2 | restarts |",
        "| ---: | ---: | ---: | ---: |",
    ]
    for seed in SEEDS:
        e = seeds[str(seed)]
        rows.append(
            f"| {seed} | {percent(e['heldout'])} {interval(e['heldout_ci95'])} | "
            f"{percent(e['study'])} {interval(e['study_ci95'])} | {e['restarts']} |"
        )
    return "\n".join(rows)


# Each plant's controllers tuned on their defaults, one start each: a comparison of the
# controllers under one optimisation budget (the tuning table's rows are what restarts add).
GAIN_TUNING = {"unicycle": ("fat", "plain", "polar"), "rolling-ball": ("fat",), "chained": ("fat", "plain", "samson")}


def _gain_tuning() -> dict:
    rows = {}
    for system, controller in ((system, c) for system, controllers in GAIN_TUNING.items() for c in controllers):
        info = cli("tune", system, "--controller", controller, "--seed", "0", "--restarts", "1")
        start, tuned = info["heldout"]["start"], info["heldout"]["tuned_sign" if controller == "fat" else "tuned"]
        rows[f"{system}/{controller}"] = {
            "tuned": info["tuned"],
            "training_loss": [info["initial_loss"], info["final_loss"]],
            "heldout_loss": [start["loss"], tuned["loss"]],
            "converged": [start["converged_fraction"], tuned["converged_fraction"]],
            "converged_ci95": tuned["converged_fraction_ci95"],
            "peak_input": [start["peak_input"]["max"], tuned["peak_input"]["max"]],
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
        "peak \\|u\\| |",
        "| --- | --- | --- | --- | --- |",
    ]
    pair = lambda v: f"{fmt(v[0])} -> {fmt(v[1])}"  # noqa: E731
    for key, entry in published.items():
        system, controller = key.split("/")
        rows.append(
            f"| {system.replace('-', ' ')}, {controller} (`{', '.join(entry['tuned'])}`) | "
            f"{pair(entry['training_loss'])} | {pair(entry['heldout_loss'])} | "
            f"{percent(entry['converged'][0])} -> {percent(entry['converged'][1])} | {pair(entry['peak_input'])} |"
        )
    return "\n".join(rows)


def _command(row: str) -> str:
    system, setup, objective = ROWS[row]
    return " ".join(("fatjax", "tune", system, *OPTIONS, *setup, *objective, "--seed S --json (S = 0..4)"))


CLAIMS = (
    Claim(
        "gain-tuning",
        "fatjax tune SYSTEM --controller NAME --seed 0 --restarts 1 --json",
        _gain_tuning,
        _gain_tuning_check,
        _gain_tuning_render,
    ),
    *(Claim(claim_name(row), _command(row), functools.partial(_measure, row), _check) for row in ROWS),
)
# Tables drawn from several claims' measurements: block name -> (the claims it reads, render).
RENDERINGS = {
    "tuning": (tuple(claim_name(row) for row in ROWS), _table),
    "tuned-study": ((claim_name(HEADLINE),), _tuned_study),
}
