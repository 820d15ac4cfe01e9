"""The paper's claim "every state converges to zero", checked over the basis order N and
the final time t1 on both paper setups.

    python benchmarks/claims.py [--quick] [--out DIR]

Prints, per (system, t1, N), how many states end within 1e-2 of zero, the largest
|x_j(t1)|, and the solver's step count (or its failure).
"""

from __future__ import annotations

import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import fatjax  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

TOLERANCE = 1e-2


def run(quick: bool = False) -> list[dict]:
    rows = []
    final_times = (5.0, 10.0) if quick else (5.0, 10.0, 15.0)
    for name, make in (("unicycle", fatjax.paper.unicycle), ("rolling-ball", fatjax.paper.rolling_ball)):
        for t1 in final_times:
            for order in range(5):
                rollout = fatjax.simulate(*make(order=order, t1=t1), options=fatjax.SolveOptions(max_steps=200_000))
                final = np.abs(np.asarray(rollout.final_state))
                ok = bool(rollout.successful)
                rows.append(
                    {
                        "system": name,
                        "t1": t1,
                        "order": order,
                        "result": fatjax.result_name(rollout.result),
                        "num_steps": int(rollout.num_steps),
                        "states_within_tol": int(np.sum(final < TOLERANCE)) if ok else None,
                        "state_dim": len(final),
                        "max_abs_final": float(final.max()) if ok else None,
                        "abs_final": final.tolist() if ok else None,
                    }
                )
    return rows


def print_table(rows: list[dict]) -> None:
    print(f"{'system':<13} {'t1':>4} {'N':>2} {'within 1e-2':>11} {'max |x(t1)|':>12} {'steps':>7}")
    for row in rows:
        if row["states_within_tol"] is None:
            print(f"{row['system']:<13} {row['t1']:>4g} {row['order']:>2} {row['result']:>32}")
        else:
            print(
                f"{row['system']:<13} {row['t1']:>4g} {row['order']:>2} "
                f"{row['states_within_tol']:>5}/{row['state_dim']:<5} "
                f"{row['max_abs_final']:>12.1e} {row['num_steps']:>7}"
            )


def main():
    _common.script_main(__doc__, run, print_table, "claims.json", smoke=False)


if __name__ == "__main__":
    main()
