"""Explicit against implicit solvers on the paper's two setups: steps, time, accuracy.

    python benchmarks/solvers.py [--quick] [--out DIR]

For each solver: the compile time (first call) apart from the run time (median of
repeats), the number of accepted steps, and the largest final-state error against a
Dopri8 reference at rtol = atol = 1e-12. All at fatjax's default tolerances.
"""

from __future__ import annotations

import os
import statistics
import sys

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import numpy as np  # noqa: E402

import fatjax  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

SOLVERS = {
    "Tsit5Unrolled": fatjax.Tsit5Unrolled,  # fatjax's default: diffrax's Tsit5, stages unrolled
    "Tsit5": diffrax.Tsit5,
    "Dopri5": diffrax.Dopri5,
    "Dopri8": diffrax.Dopri8,
    "Bosh3": diffrax.Bosh3,
    "Kvaerno3": diffrax.Kvaerno3,
    "Kvaerno5": diffrax.Kvaerno5,
}


def run(quick: bool = False) -> dict:
    repeats = 3 if quick else 7
    results = {}
    for name, make in (("unicycle", fatjax.paper.unicycle), ("rolling-ball", fatjax.paper.rolling_ball)):
        setup = make()
        reference = fatjax.simulate(
            *setup, options=fatjax.SolveOptions(diffrax.Dopri8(), rtol=1e-12, atol=1e-12, max_steps=10**6)
        ).final_state
        for solver_name, solver in SOLVERS.items():
            options = fatjax.SolveOptions(solver())
            rollout, compile_and_run = _common.timed(lambda: fatjax.simulate(*setup, options=options))
            times = [_common.timed(lambda: fatjax.simulate(*setup, options=options))[1] for _ in range(repeats)]
            results[f"{name}/{solver_name}"] = {
                "system": name,
                "solver": solver_name,
                "result": fatjax.result_name(rollout.result),
                "num_steps": int(rollout.num_steps),
                "compile_s": compile_and_run - statistics.median(times),
                "run_ms_median": 1e3 * statistics.median(times),
                "run_ms_spread": 1e3 * (max(times) - min(times)),
                "final_error": float(np.max(np.abs(np.asarray(rollout.final_state) - np.asarray(reference)))),
            }
    return results


def print_table(results: dict) -> None:
    print(f"{'system':<13} {'solver':<13} {'steps':>7} {'run ms':>9} {'spread':>8} {'compile s':>9} {'final err':>10}")
    for row in results.values():
        print(
            f"{row['system']:<13} {row['solver']:<13} {row['num_steps']:>7} {row['run_ms_median']:>9.1f} "
            f"{row['run_ms_spread']:>8.1f} {row['compile_s']:>9.2f} {row['final_error']:>10.1e}"
        )


def main():
    _common.script_main(__doc__, run, print_table, "solvers", smoke=False)


if __name__ == "__main__":
    main()
