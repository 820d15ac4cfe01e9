"""Work against precision for a study: which method and step control give a study's answer
at the least cost.

    python benchmarks/work_precision.py [--quick | --smoke] [--out DIR]

For each paper plant (t1 = 10), `n` members of the default box (key 0) are solved by
`fatjax.montecarlo` in lockstep with each unrolled explicit method (Tsit5, Dopri5, Dopri8,
Bosh3), each `rtol` (`atol = rtol / 100`) and two step controls: diffrax's integral controller
(`I`) and a PI controller (`pcoeff = 0.4, icoeff = 0.3`). Accuracy is what a study reports
against every member alone at Dopri8, rtol 1e-12: the largest final-error difference, and how
many members a `tol = 1e-2` decision puts on the other side. Work is the study's time per
member, compile apart. The candidates (per plant the cheapest at least as accurate as the bar,
Tsit5, I, rtol 1e-6, and the best for both) are then timed against the bar in five paired
rounds, and `choose` picks the configuration whose slower plant is fastest.

Writes `DIR/work_precision.json` as rows are measured (a run started again measures only the
configurations missing there) and `work_precision.png` (time per member against accuracy, a
panel a plant; the bar starred, the choice ringed).
"""

from __future__ import annotations

import itertools
import os
import statistics
import sys

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import numpy as np  # noqa: E402

import fatjax  # noqa: E402
from fatjax import _defaults  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

METHODS = {"Tsit5": diffrax.Tsit5, "Dopri5": diffrax.Dopri5, "Dopri8": diffrax.Dopri8, "Bosh3": diffrax.Bosh3}
CONTROLS = {"I": {}, "PI": {"pcoeff": _defaults.PCOEFF, "icoeff": _defaults.ICOEFF}}
PLANTS = {"unicycle": fatjax.paper.unicycle, "rolling-ball": fatjax.paper.rolling_ball}
_run_s = lambda result: result.seconds - result.compile_seconds  # a study's time, compile apart
_key = lambda row: (row["method"], row["control"], row["rtol"])  # a configuration
TOL = _common.TOL  # the decision `_common.accuracy` counts misclassified members by
# The bar every row is held to: Tsit5 with diffrax's integral controller at rtol 1e-6 / atol
# 1e-8, diffrax's own default step control at fatjax's tolerances.
DEFAULT = ("Tsit5", "I", 1e-6)
# fatjax's default, timed in the paired rounds wherever it is as accurate as the bar: the
# diagram either confirms it or names what should replace it.
IN_USE = (next(m for m in METHODS if m.lower() == _defaults.SOLVER), "PI", _defaults.RTOL)


def _study(setup, n, method, control, rtol):
    """The study of one configuration, as a function of nothing (each call solves it again)."""
    step_control = diffrax.PIDController(rtol=rtol, atol=rtol / 100, **CONTROLS[control])
    options = fatjax.SolveOptions(fatjax.Unrolled(METHODS[method]()), step_control, max_steps=200_000)
    # One group of 1,024 on one device, the same for every configuration: the diagram
    # compares methods, not group sizes (benchmarks/groups.py does).
    execution = fatjax.Execution(chunk_size=1024, progress=False)
    key = jax.random.key(0)
    return lambda: fatjax.montecarlo(
        setup.system, setup.controller, None, n, key=key, t1=setup.t1, options=options, execution=execution
    )


def _configuration(setup, n, method, control, rtol, reference, repeats) -> dict:
    study = _study(setup, n, method, control, rtol)
    first = study()  # compiles
    times = [study() for _ in range(repeats)]
    seconds = statistics.median(_run_s(r) for r in times)
    result = times[-1]
    ok = result.successful
    errors = np.where(ok, _common.final_errors(setup.system, result.final_state), np.nan)
    return {
        "method": method,
        "control": control,
        "rtol": rtol,
        "atol": rtol / 100,
        **_common.accuracy(errors, reference),  # a failed member's error is nan
        "us_per_member": 1e6 * seconds / n,
        "compile_s": first.compile_seconds,
        "steps_p50": float(np.median(result.num_steps[ok])) if ok.any() else None,
    }


def run(quick: bool = False, smoke: bool = False, out: str | None = None) -> dict:
    """Every configuration on both plants; started again into the same `out` at the same size, it resumes."""
    n = 16 if smoke else 128 if quick else 1024
    repeats = 1 if smoke else 3
    rtols = (1e-6,) if smoke else (1e-4, 1e-5, 1e-6, 1e-7, 1e-8)
    methods = ("Tsit5", "Dopri8") if smoke else tuple(METHODS)
    results = {"n": n, "tol": TOL, "default": list(DEFAULT), "rows": []}
    path = None if out is None else os.path.join(out, "work_precision.json")
    if path is not None and os.path.exists(path):
        earlier = _common.load(path)["results"]
        if earlier.get("n") == n:
            results |= {key: earlier[key] for key in ("rows", "confirm") if key in earlier}
    done = {(r["system"], r["method"], r["control"], r["rtol"]) for r in results["rows"]}
    for name, make in PLANTS.items():
        setup = make()
        x0s = fatjax.initial_states(fatjax.Box.default(setup.system), jax.random.key(0), n)
        reference = None
        for method, control, rtol in itertools.product(methods, CONTROLS, rtols):
            if (name, method, control, rtol) in done:
                continue
            if reference is None:
                reference = _common.tight_reference(setup, x0s)
            results.pop("confirm", None)  # a new row: the confirmation is done again
            row = _configuration(setup, n, method, control, rtol, reference, repeats)
            results["rows"].append({"system": name, **row})
            print(_line(results["rows"][-1]), file=sys.stderr, flush=True)
            _common.save(out, "work_precision", results)
    if "confirm" not in results:
        results["confirm"] = confirm(results, rounds=1 if smoke else 5)
    results["choice"] = choose(results["confirm"])
    if out is not None:
        plot(results, os.path.join(out, "work_precision.png"))
    return results


def confirm(results: dict, rounds: int = 5, candidates: int = 3) -> dict:
    """The candidates timed again against the bar in rounds (each round every configuration
    once, the order rotated): the median of each one's time over the bar's in the same round,
    since single timings minutes apart move more than a paired ratio. The candidates, by the
    single timings: on each plant its `candidates` cheapest at least as accurate as the bar,
    the `candidates` best for both plants (`choose`'s order), and fatjax's default."""
    single = _key_ratios(results["rows"])
    slower = _slower_plant(single)
    for_both = sorted((k for k in slower if k != DEFAULT), key=slower.get)
    out = {}
    for name, make in PLANTS.items():
        here = sorted((k for k in single if name in single[k] and k != DEFAULT), key=lambda k: single[k][name])
        in_use = [IN_USE] if name in single.get(IN_USE, {}) else []
        keys = [DEFAULT, *dict.fromkeys(in_use + here[:candidates] + for_both[:candidates])]
        setup = make()
        studies = {key: _study(setup, results["n"], *key) for key in keys}
        for study in studies.values():
            study()  # compiles
        ratios = {key: [] for key in keys[1:]}
        for r in range(rounds):
            order = keys[r % len(keys) :] + keys[: r % len(keys)]
            seconds = {key: _run_s(studies[key]()) for key in order}
            for key in keys[1:]:
                ratios[key].append(seconds[key] / seconds[DEFAULT])
        out[name] = [
            {"method": k[0], "control": k[1], "rtol": k[2], "ratios": v, "time_vs_bar": statistics.median(v)}
            for k, v in ratios.items()
        ]
        for row in out[name]:
            where = f"{name:<13} {row['method']:<7} {row['control']:<3} rtol {row['rtol']:.0e}"
            print(f"{where}: {row['time_vs_bar']:.2f}x the bar's time, paired", file=sys.stderr, flush=True)
    return out


def _as_good(row, bar) -> bool:
    """Whether `row` is at least as accurate as the bar's row of its plant, by both measures."""
    return (
        row["failed"] == 0
        and row["max_final_error_difference"] is not None
        and row["max_final_error_difference"] <= bar["max_final_error_difference"]
        and row["misclassified"] <= bar["misclassified"]
    )


def _key_ratios(rows) -> dict:
    """`{(method, control, rtol): {plant: time over the bar's}}` from the single timings, for
    each configuration on each plant where it is at least as accurate as the bar."""
    bar = {row["system"]: row for row in rows if _key(row) == DEFAULT}
    ratios = {}
    for row in rows:
        if _as_good(row, bar[row["system"]]):
            ratios.setdefault(_key(row), {})[row["system"]] = row["us_per_member"] / bar[row["system"]]["us_per_member"]
    return ratios


def _slower_plant(ratios: dict) -> dict:
    """Each configuration with a ratio on every plant, and its ratio on the slower one."""
    plants = {plant for by in ratios.values() for plant in by}
    return {key: max(by.values()) for key, by in ratios.items() if set(by) == plants}


def choose(confirmed: dict) -> dict:
    """From the paired rounds (`confirm`'s result), the configuration timed on both plants
    whose time over the bar's is least on its slower plant; the bar itself (1 on both)
    when none is faster on both. One default serves both plants, so it must not buy one
    plant's speed with the other's time, as the mean of the two ratios can."""
    ratios = {DEFAULT: {plant: 1.0 for plant in confirmed}}
    for plant, rows in confirmed.items():
        for row in rows:
            ratios.setdefault(_key(row), {})[plant] = row["time_vs_bar"]
    slower = _slower_plant(ratios)
    best = min(slower, key=slower.get)
    return {"both": {"method": best[0], "control": best[1], "rtol": best[2]}, "slower_plant_ratio": slower[best]}


def _line(row) -> str:
    diff = row["max_final_error_difference"]
    return (
        f"{row['system']:<13} {row['method']:<7} {row['control']:<3} rtol {row['rtol']:.0e}: "
        f"{row['us_per_member']:9.1f} us/member, max |de| {'-' if diff is None else f'{diff:.2e}'}, "
        f"misclassified {row['misclassified']}, failed {row['failed']}, steps p50 {row['steps_p50']}"
    )


def plot(results: dict, path: str) -> None:
    plt = _common.pyplot()
    systems = sorted({row["system"] for row in results["rows"]})
    figure, axes = plt.subplots(1, len(systems), figsize=(6 * len(systems), 6), squeeze=False)
    for axis, system in zip(axes[0], systems):
        for (method, control), style in zip(((m, c) for m in METHODS for c in CONTROLS), ("-", "--") * len(METHODS)):
            rows = [r for r in results["rows"] if (r["system"], r["method"], r["control"]) == (system, method, control)]
            rows = [r for r in rows if r["max_final_error_difference"] is not None]
            if rows:
                xy = [r["max_final_error_difference"] for r in rows], [r["us_per_member"] for r in rows]
                axis.loglog(*xy, style, marker="o", label=f"{method}, {control}")
        by_key = {_key(r): r for r in results["rows"] if r["system"] == system}
        bar = by_key[DEFAULT]
        axis.axvline(bar["max_final_error_difference"], color="grey", linestyle=":", linewidth=1)
        bar_label = "the bar: {}, {}, rtol {:.0e}".format(*DEFAULT)
        axis.plot(bar["max_final_error_difference"], bar["us_per_member"], "k*", markersize=14, label=bar_label)
        if results["choice"]:
            key = _key(results["choice"]["both"])
            paired = next((r["time_vs_bar"] for r in results["confirm"][system] if _key(r) == key), 1.0)
            xy = by_key[key]["max_final_error_difference"], by_key[key]["us_per_member"]
            label = f"chosen for both plants: {paired:.2f}x the bar, paired"
            axis.plot(*xy, "kD", markersize=9, fillstyle="none", label=label)
        title = f"{system}: work against precision"
        axis.set(xlabel="largest final-error difference to the reference", ylabel="time per member [us]", title=title)
        axis.legend(fontsize="small", ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.14))
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


if __name__ == "__main__":
    _common.script_main(__doc__, run, "work_precision")
