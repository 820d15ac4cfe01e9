"""Work against precision for a study: which method and step control give a study's answer
at the least cost.

    python benchmarks/work_precision.py [--quick] [--smoke] [--out DIR]

For each plant of the paper (t1 = 10), `n` members from the default box (the same for every
configuration: `fatjax.initial_states`, key 0) are solved by `fatjax.montecarlo` (lockstep,
as a study runs) with each explicit method unrolled (`fatjax.Unrolled`: Tsit5, Dopri5,
Dopri8, Bosh3), each tolerance `rtol` (with `atol = rtol / 100`), and two step controls:
diffrax's `PIDController` defaults (an integral controller) and a PI controller
(`pcoeff = 0.4, icoeff = 0.3`). Accuracy is what a study reports, against a tight reference
of every member alone (Dopri8 at rtol 1e-12): the largest difference of the members'
final errors `max_j |e_j(t1)|`, and how many members a `tol = 1e-2` decision puts on the
other side. Work is the study's time per member, compile apart (the median of repeats).

Writes `work_precision.json` and `work_precision.png` (time per member against the
largest final-error difference, a line per method and step control, one panel a plant).
"""

from __future__ import annotations

import os
import statistics
import sys

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fatjax  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

METHODS = {"Tsit5": diffrax.Tsit5, "Dopri5": diffrax.Dopri5, "Dopri8": diffrax.Dopri8, "Bosh3": diffrax.Bosh3}
CONTROLS = {"I": {}, "PI": {"pcoeff": 0.4, "icoeff": 0.3}}
TOL = 1e-2
DEFAULT = ("Tsit5", "I", 1e-6)  # fatjax's default: Tsit5, diffrax's PID defaults, rtol 1e-6 / atol 1e-8


def _final_errors(system, final_state) -> np.ndarray:
    return np.max(np.abs(np.asarray(system.error(jnp.asarray(final_state)))), axis=-1)


def _reference(setup, x0s) -> np.ndarray:
    """Every member alone, Dopri8 at rtol 1e-12: the final errors a study should report."""
    options = fatjax.SolveOptions(diffrax.Dopri8(), rtol=1e-12, atol=1e-14, max_steps=2_000_000)
    final = jax.jit(
        jax.vmap(lambda x0: fatjax.simulate(setup.system, setup.controller, x0, setup.t1, n_points=2, options=options))
    )(x0s)
    assert bool(jnp.all(final.successful)), "the reference must not fail"
    return _final_errors(setup.system, final.final_state)


def _configuration(setup, n, method, control, rtol, reference, repeats) -> dict:
    options = fatjax.SolveOptions(
        fatjax.Unrolled(METHODS[method]()),
        diffrax.PIDController(rtol=rtol, atol=rtol / 100, **CONTROLS[control]),
        max_steps=200_000,
    )
    execution = fatjax.Execution(progress=False)

    def study():
        return fatjax.montecarlo(
            setup.system,
            setup.controller,
            None,
            n,
            key=jax.random.key(0),
            t1=setup.t1,
            options=options,
            execution=execution,
        )

    first = study()  # compiles
    times = [study() for _ in range(repeats)]
    seconds = statistics.median(r.seconds - r.compile_seconds for r in times)
    result = times[-1]
    ok = result.successful
    errors = np.where(ok, _final_errors(setup.system, result.final_state), np.nan)
    difference = np.abs(errors - reference)
    return {
        "method": method,
        "control": control,
        "rtol": rtol,
        "atol": rtol / 100,
        "failed": int(np.sum(~ok)),
        "max_final_error_difference": float(np.nanmax(difference)) if ok.any() else None,
        "misclassified": int(np.sum((errors < TOL) != (reference < TOL))),
        "us_per_member": 1e6 * seconds / n,
        "compile_s": first.compile_seconds,
        "steps_p50": float(np.median(result.num_steps[ok])) if ok.any() else None,
    }


def run(quick: bool = False, smoke: bool = False) -> dict:
    n = 16 if smoke else 128 if quick else 1024
    repeats = 1 if smoke else 3
    rtols = (1e-6,) if smoke else (1e-4, 1e-5, 1e-6, 1e-7, 1e-8)
    methods = ("Tsit5", "Dopri8") if smoke else tuple(METHODS)
    results = {"machine": _common.machine(), "n": n, "tol": TOL, "default": list(DEFAULT), "rows": []}
    for name, make in (("unicycle", fatjax.paper.unicycle), ("rolling-ball", fatjax.paper.rolling_ball)):
        setup = make()
        x0s = fatjax.initial_states(fatjax.Box.default(setup.system), jax.random.key(0), n)
        reference = _reference(setup, x0s)
        for method in methods:
            for control in CONTROLS:
                for rtol in rtols:
                    row = _configuration(setup, n, method, control, rtol, reference, repeats)
                    results["rows"].append({"system": name, **row})
                    print(_line(results["rows"][-1]), file=sys.stderr, flush=True)
    results["choice"] = choose(results["rows"])
    return results


def choose(rows) -> dict:
    """Per plant, the cheapest configuration at least as accurate as the default (both
    measures of accuracy no worse), and the cheapest that is so on both plants."""
    default = {row["system"]: row for row in rows if (row["method"], row["control"], row["rtol"]) == DEFAULT}

    def as_good(row):
        base = default[row["system"]]
        return (
            row["failed"] == 0
            and row["max_final_error_difference"] is not None
            and row["max_final_error_difference"] <= base["max_final_error_difference"]
            and row["misclassified"] <= base["misclassified"]
        )

    key = lambda row: (row["method"], row["control"], row["rtol"])  # noqa: E731
    good = {}
    for row in rows:
        good.setdefault(key(row), {})[row["system"]] = row if as_good(row) else None
    both = [k for k, by in good.items() if len(by) == len(default) and all(by.values())]
    cost = lambda k: sum(good[k][s]["us_per_member"] / default[s]["us_per_member"] for s in default)  # noqa: E731
    best = min(both, key=cost) if both else None
    return {
        "both": None if best is None else {"method": best[0], "control": best[1], "rtol": best[2]},
        "relative_cost": None if best is None else cost(best) / len(default),
    }


def _line(row) -> str:
    diff = row["max_final_error_difference"]
    return (
        f"{row['system']:<13} {row['method']:<7} {row['control']:<3} rtol {row['rtol']:.0e}: "
        f"{row['us_per_member']:9.1f} us/member, max |de| {'-' if diff is None else f'{diff:.2e}'}, "
        f"misclassified {row['misclassified']}, failed {row['failed']}, steps p50 {row['steps_p50']}"
    )


def print_table(results: dict) -> None:
    print(f"{results['n']} members per study; accuracy against Dopri8 at rtol 1e-12; tol {results['tol']:g}")
    for row in results["rows"]:
        print(_line(row))
    print("cheapest as accurate as the default on both plants:", results["choice"])


def plot(results: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    systems = sorted({row["system"] for row in results["rows"]})
    figure, axes = plt.subplots(1, len(systems), figsize=(6 * len(systems), 4.2), squeeze=False)
    for axis, system in zip(axes[0], systems):
        for method in METHODS:
            for control, style in zip(CONTROLS, ("-", "--")):
                rows = [
                    r
                    for r in results["rows"]
                    if (r["system"], r["method"], r["control"]) == (system, method, control)
                    and r["max_final_error_difference"] is not None
                ]
                if rows:
                    axis.loglog(
                        [r["max_final_error_difference"] for r in rows],
                        [r["us_per_member"] for r in rows],
                        style,
                        marker="o",
                        label=f"{method}, {control}",
                    )
        axis.set(
            xlabel="largest final-error difference to the reference",
            ylabel="time per member [us]",
            title=f"{system}: work against precision",
        )
        axis.legend(fontsize="small")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main():
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    results = run(args.quick, args.smoke)
    print_table(results)
    _common.save(args.out, "work_precision.json", results)
    os.makedirs(args.out, exist_ok=True)
    plot(results, os.path.join(args.out, "work_precision.png"))


if __name__ == "__main__":
    main()
