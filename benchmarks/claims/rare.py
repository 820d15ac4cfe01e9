"""Rare failures: the paper's unicycle's chance of ending more than 5.0, 5.1 and 5.2 m away,
by subset simulation against a stratified reference and a million plain starts, and the
tuned controller's failure rate at the study's tolerance."""

from __future__ import annotations

import math
import os

import numpy as np

from . import tuning
from ._core import Claim, cli, close, in_process

THRESHOLDS = (5.0, 5.1, 5.2)
SEEDS = range(5)
PLAIN = 1_000_000
# The reference's strata. The tail lies where the unicycle starts near |y| = 5 m heading
# along x, which it cannot leave sideways: TAIL (|y0| > 4.85, |theta0| < 0.15) holds every
# start of the million above 5.1 m, SHELL (|y0| > 4.5, |theta0| < 0.3, less TAIL) the rest
# of those above 4.8 m; the rest of the box must end below 5.0 m in the million (checked).
TAIL, SHELL = (4.85, 0.15, 200_000), (4.5, 0.3, 100_000)
CURVE = np.round(np.arange(3.5, 5.3, 0.05), 2)


def _in(x0, y: float, theta: float) -> np.ndarray:
    return (np.abs(x0[:, 1]) > y) & (np.abs(x0[:, 2]) < theta)


def _sample(y: float, theta: float, n: int, seed: int):
    """`n` uniform starts of the box with `|y0| > y`, `|theta0| < theta` (half with y0 > 0),
    and their final errors (inf where the solve failed)."""
    jax, fatjax = in_process()
    setup = fatjax.paper.unicycle()
    (x_low, y_low, _), (x_high, y_high, _) = setup.system.default_box()
    x0s, errors = [], []
    for half, (low, high) in enumerate(((y, y_high), (y_low, -y))):
        box = fatjax.Box([x_low, low, -theta], [x_high, high, theta])
        key = jax.random.key(seed + half)
        quiet = fatjax.Execution(progress=False)
        study = fatjax.montecarlo(*setup[:2], box, n // 2, key=key, t1=setup.t1, execution=quiet)
        x0s.append(np.asarray(study.x0))
        errors.append(np.where(study.successful, np.max(study.final_error, axis=1), np.inf))
    return np.concatenate(x0s), np.concatenate(errors)


def _share(y: float, theta: float) -> float:
    """The share of the default box (|x|, |y| <= 5, |theta| <= pi) with |y0| > y, |theta0| < theta."""
    return (5 - y) / 5 * theta / math.pi


def _reference(plain_x0, plain_errors) -> dict:
    """P(final error > E) by stratified sampling: TAIL and SHELL less TAIL, each with its
    share of the box and its Wilson interval, the interval the sum of theirs. The rest of the
    box adds nothing: none of its starts in the million ends above 5.0 m (the check fails
    otherwise), 0.2 m and more below every threshold, and every worst start the worst-case
    search finds lies in TAIL."""
    from fatjax.statistics import wilson_interval

    _, tail = _sample(*TAIL, seed=1)
    shell_x0, shell = _sample(*SHELL, seed=3)
    strata = (tail, shell[~_in(shell_x0, *TAIL[:2])])
    weights = (_share(*TAIL[:2]), _share(*SHELL[:2]) - _share(*TAIL[:2]))
    rows = {}
    for threshold in THRESHOLDS:
        counts = [int(np.sum(s > threshold)) for s in strata]
        bounds = [wilson_interval(k, s.size) for k, s in zip(counts, strata)]
        rows[str(threshold)] = {
            "p": sum(w * k / s.size for w, k, s in zip(weights, counts, strata)),
            "ci95": [sum(w * b[i] for w, b in zip(weights, bounds)) for i in (0, 1)],
            "counts": counts,
        }
    rest = plain_errors[~_in(plain_x0, *SHELL[:2])]
    return {"rows": rows, "sizes": [s.size for s in strata], "rest_largest": float(np.max(rest))}


def _plain(x0, errors) -> dict:
    from fatjax.statistics import wilson_interval

    rows = {}
    for threshold in THRESHOLDS:
        k = int(np.sum(errors > threshold))
        rows[str(threshold)] = {"p": k / errors.size, "ci95": list(wilson_interval(k, errors.size)), "count": k}
    return {"n": int(errors.size), "rows": rows, "curve": [int(np.sum(errors > e)) for e in CURVE]}


def _rare(threshold: float, seed: int) -> dict:
    info = cli("rare", "unicycle", "--above", str(threshold), "--seed", str(seed))
    keep = ("probability", "probability_ci95", "solves", "plain_solves", "reached", "largest")
    return {k: info[k] for k in keep} | {"levels": [[lv["threshold"], lv["fraction"]] for lv in info["levels"]]}


def _measure() -> dict:
    import tempfile

    table = os.path.join(tempfile.mkdtemp(prefix="claims-rare-"), "plain.npz")
    cli("montecarlo", "unicycle", "--n", str(PLAIN), "--table", table)
    with np.load(table) as columns:
        x0 = np.stack([columns[f"x0_{name}"] for name in ("x", "y", "theta")], axis=1)
        errors = np.where(np.isnan(columns["final_error"]), np.inf, columns["final_error"])
    return {
        "reference": _reference(x0, errors),
        "plain": _plain(x0, errors),
        "rare": {str(t): {str(s): _rare(t, s) for s in SEEDS} for t in THRESHOLDS},
    }


def _width(ci) -> float:
    return ci[1] / ci[0] if ci[0] > 0 else math.inf


def _check(published, measured) -> list[str]:
    """The reference's premise (nothing outside the strata above 5.0 m), the reference and the
    plain million within their published intervals, seed 0's estimate within its own, and what
    the guide says: seed 0's interval holds the reference and is no wider than a factor of 3,
    and at the deepest threshold costs at most 1 % of plain sampling's solves for that width
    (above it plain sampling is cheap enough to check it, and the share is larger)."""
    reference = measured["reference"]
    problems = []
    if not reference["rest_largest"] < THRESHOLDS[0]:
        problems.append(f"a start outside the strata ends {reference['rest_largest']:.4g} m away: widen SHELL")
    for t in map(str, THRESHOLDS):
        for kind in ("reference", "plain"):
            low, high = published[kind]["rows"][t]["ci95"]
            if not low <= measured[kind]["rows"][t]["p"] <= high:
                problems.append(f"{kind} at {t}: {measured[kind]['rows'][t]['p']:.3g} outside [{low:.3g}, {high:.3g}]")
        ours, was, p = measured["rare"][t]["0"], published["rare"][t]["0"], reference["rows"][t]["p"]
        low, high = was["probability_ci95"]
        if not low <= ours["probability"] <= high:
            problems.append(f"rare {t} seed 0: {ours['probability']:.3g} outside [{low:.3g}, {high:.3g}]")
        low, high = ours["probability_ci95"]
        cheap = ours["solves"] <= 0.01 * ours["plain_solves"] or t != str(THRESHOLDS[-1])
        if not (low <= p <= high and _width(ours["probability_ci95"]) <= 3 and cheap):
            problems.append(f"rare {t} seed 0: [{low:.3g}, {high:.3g}] from {ours['solves']} solves, reference {p:.3g}")
    return problems


def _e(value: float) -> str:
    return f"{value:.2e}"


def _ci(ci) -> str:
    return f"[{_e(ci[0])}, {_e(ci[1])}]"


def _render(published) -> str:
    rows = [
        "| final error above | reference (stratified) | plain, 1,000,000 starts | subset simulation, seed 0 "
        "| its width (high / low) | its solves | share of plain's solves for that width "
        "| seeds 0-4 whose interval holds the reference |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for t in map(str, THRESHOLDS):
        ref, plain, runs = published["reference"]["rows"][t], published["plain"]["rows"][t], published["rare"][t]
        ours, p = runs["0"], ref["p"]
        held = sum(r["probability_ci95"][0] <= p <= r["probability_ci95"][1] for r in runs.values())
        rows.append(
            f"| {t} m | {_e(p)} {_ci(ref['ci95'])} | {_e(plain['p'])} {_ci(plain['ci95'])} "
            f"| {_e(ours['probability'])} {_ci(ours['probability_ci95'])} | {_width(ours['probability_ci95']):.2f} "
            f"| {ours['solves']:,} | {100 * ours['solves'] / ours['plain_solves']:.2g} % | {held} of {len(runs)} |"
        )
    return "\n".join(rows)


def _draw(published, path: str) -> None:
    import _common  # benchmarks/, on the path once the package is imported

    from fatjax.statistics import wilson_interval

    figure, axes = _common.pyplot().subplots(figsize=(7, 4.5))
    plain = published["plain"]
    counts = np.asarray(plain["curve"], dtype=float)
    low, high = np.array([wilson_interval(int(k), plain["n"]) for k in counts]).T
    seen = counts > 0
    axes.fill_between(CURVE[seen], low[seen], high[seen], alpha=0.4, label="plain, 1,000,000 starts (95 %)")
    for seed, run in published["rare"][str(THRESHOLDS[-1])].items():
        levels = np.asarray(run["levels"])
        axes.plot(levels[:-1, 0], np.cumprod(levels[:-1, 1]), "o", ms=3, color="C1",
                  label="subset simulation's levels, seeds 0-4" if seed == "0" else None)  # fmt: skip
    for t in THRESHOLDS:
        ours, ref = published["rare"][str(t)]["0"], published["reference"]["rows"][str(t)]
        axes.errorbar(t, ours["probability"], yerr=[[ours["probability"] - ours["probability_ci95"][0]],
                      [ours["probability_ci95"][1] - ours["probability"]]], fmt="o", color="C1", capsize=3)  # fmt: skip
        axes.errorbar(t + 0.01, ref["p"], yerr=[[ref["p"] - ref["ci95"][0]], [ref["ci95"][1] - ref["p"]]], fmt="s",
                      color="C2", capsize=3, label="stratified reference" if t == THRESHOLDS[0] else None)  # fmt: skip
    axes.set(yscale="log", xlabel="E (m)", ylabel="P(final error at t1 = 10 s > E)", xlim=(CURVE[0], 5.3),
             title="The paper's unicycle over its default box")  # fmt: skip
    axes.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


TUNED = os.path.join(tuning.PARAMS, tuning.params_name(tuning.HEADLINE, 0))


def _tuned() -> dict:
    options = ("--params", TUNED, "--t1", "10")
    rare = cli("rare", "unicycle", "--above", "0.01", *options)
    worst = cli("worst-case", "unicycle", "--budget", "512", *options)
    keep = ("probability", "probability_ci95", "solves", "reached", "largest")
    return {k: rare[k] for k in keep} | {"levels": len(rare["levels"]), "worst_case": worst["final_error"]}


def _tuned_check(published, measured) -> list[str]:
    problems = close(published["largest"], measured["largest"], rel=1e-2, where="largest")
    if not (measured["probability"] == 0 and max(measured["largest"], measured["worst_case"]) < 0.01):
        problems.append(f"a start fails: P {measured['probability']:.3g}, worst {measured['worst_case']:.4g}")
    return problems


def _tuned_render(published) -> str:
    return "\n".join(
        [
            "| P(final error > 1e-2) | 95 % interval | levels | solves | largest final error: the levels' | "
            "the worst-case search's |",
            "| ---: | ---: | ---: | ---: | ---: | ---: |",
            f"| {published['probability']:.3g} | {_ci(published['probability_ci95'])} | {published['levels']} "
            f"| {published['solves']:,} | {_e(published['largest'])} | {_e(published['worst_case'])} |",
        ]
    )


CLAIMS = (
    Claim(
        "rare-unicycle",
        "fatjax rare unicycle --above E --seed S --json (E = 5.0, 5.1, 5.2; S = 0..4); "
        "fatjax montecarlo unicycle --n 1000000 --table F; python benchmarks/claims --only rare-unicycle",
        _measure,
        _check,
        _render,
        draw=_draw,
    ),
    Claim(
        "rare-tuned",
        f"fatjax rare unicycle --above 0.01 --params {os.path.relpath(TUNED, tuning.ROOT)} --t1 10 --json; "
        f"fatjax worst-case unicycle --budget 512 --params {os.path.relpath(TUNED, tuning.ROOT)} --t1 10 --json",
        _tuned,
        _tuned_check,
        _tuned_render,
        after=(tuning.claim_name(tuning.HEADLINE),),
    ),
)
