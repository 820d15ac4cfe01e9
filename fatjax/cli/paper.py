"""`fatjax paper`: the paper's Figs. 2 and 4, and a table that checks its claims."""

from __future__ import annotations

import os

from .. import _defaults
from .._defaults import PAPER_FOLDER, TOL
from ._output import print_json
from ._paths import output_dir
from ._types import nonnegative_int, positive_float


def add_parser(subparsers):
    parser = subparsers.add_parser("paper", help="reproduce the paper's Figs. 2 and 4 and check its claims")
    parser.add_argument(
        "--out", type=output_dir, default=PAPER_FOLDER, help="folder for the figures (default %(default)s)"
    )
    parser.add_argument(
        "--order", type=nonnegative_int, default=_defaults.ORDER, help="polynomial order N (default %(default)s)"
    )
    parser.add_argument("--t1", type=positive_float, default=_defaults.T1, help="final time in s (default %(default)s)")
    parser.add_argument(
        "--radius", type=positive_float, default=_defaults.RADIUS, help="ball radius R (default %(default)s)"
    )
    parser.add_argument("--json", action="store_true", help="print the claims as one JSON object")


def _claims(info: dict) -> dict:
    import numpy as np

    final = np.abs(np.asarray(info["final_state"], dtype=float))
    return {name: bool(value < TOL) for name, value in zip(info["state_names"], final)}


def _table(info: dict, figure: str) -> str:
    lines = [
        f"{figure} -- {info['system']}: {info['result']}, {info['num_steps']} "
        f"steps, t1 = {info['t1']:g} s, N = {info['order']}",
        f"  {'state':>8} {'x0':>10} {'x(t1)':>12}  |x(t1)| < {TOL:g}",
    ]
    for name, start, end in zip(info["state_names"], info["x0"], info["final_state"]):
        lines.append(f"  {name:>8} {start:>10.4f} {end:>12.4e}  {'yes' if info['converged'][name] else 'NO'}")
    peak = info["peak_abs_input"]
    peak_text = ", ".join(f"{v:.3g}" for v in peak) if peak is not None else "non-finite"
    lines.append(f"  peak |u|: {peak_text}")
    held = sum(info["converged"].values())
    lines.append(f"  paper's claim (every state -> 0): {held} of {len(info['converged'])} states within {TOL:g} at t1")
    return "\n".join(lines)


def run(args):
    import matplotlib.pyplot as plt
    import numpy as np

    from .. import paper, plot
    from .._simulate import simulate
    from .simulate import summary

    os.makedirs(args.out, exist_ok=True)
    cases = [
        ("unicycle", "Fig. 2", paper.unicycle(order=args.order, t1=args.t1)),
        ("rolling-ball", "Fig. 4", paper.rolling_ball(order=args.order, t1=args.t1, radius=args.radius)),
    ]
    report = {}
    for name, figure, setup in cases:
        rollout = simulate(*setup)
        info = summary(name, setup, rollout) | {"order": args.order}
        info["converged"] = _claims(info)
        stem = os.path.join(args.out, name.replace("-", "_"))
        info["figures"] = []
        for panel, draw in (("a_states", plot.states), ("b_inputs", plot.inputs), ("c_trace", plot.trace)):
            axes = draw(rollout, setup.system)
            fig = np.atleast_1d(axes)[0].figure
            fig.suptitle(f"{figure}({panel[0]}): {name}, N = {args.order}")
            path = f"{stem}_{panel}.png"
            fig.savefig(path, dpi=120)
            plt.close(fig)
            info["figures"].append(path)
        report[name] = info
        if not args.json:
            print(_table(info, figure))
            print(f"  figures: {', '.join(info['figures'])}\n")
    if args.json:
        print_json(report)
    return 0
