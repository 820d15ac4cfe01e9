"""`fatjax simulate SYSTEM ...`: one closed-loop rollout, as a table or JSON, and a plot."""

from __future__ import annotations

from ._output import print_json
from ._paths import output_file
from ._setup import add_setup_arguments, add_solve_arguments, setup_from_args, solve_options


def add_parser(subparsers):
    parser = subparsers.add_parser("simulate", help="simulate one closed loop")
    add_setup_arguments(parser)
    add_solve_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--plot", type=output_file(plot=True), metavar="FILE", help="write an overview figure (PNG, PDF, ...)"
    )


def summary(name: str, setup, rollout) -> dict:
    """The facts of one rollout that the CLI reports."""
    import numpy as np

    from .._results import result_name

    final = np.asarray(rollout.final_state)
    us = np.asarray(rollout.us)
    return {
        "system": name,
        "t1": float(setup.t1),
        "state_names": list(setup.system.state_names),
        "x0": np.asarray(setup.x0).tolist(),
        "final_state": final.tolist(),
        "peak_abs_input": np.max(np.abs(us), axis=0).tolist() if np.all(np.isfinite(us)) else None,
        "num_steps": int(rollout.num_steps),
        "result": result_name(rollout.result),
    }


def run(args):
    from .._options import SolveOptions
    from .._simulate import simulate

    setup = setup_from_args(args)
    rollout = simulate(*setup, options=solve_options(args, SolveOptions()))
    info = summary(args.system, setup, rollout) | {"order": args.order, "basis": args.basis, "delta": args.delta}
    if args.plot:
        from .. import plot

        plot.overview(rollout, setup.system).savefig(args.plot, dpi=120)
    if args.json:
        print_json(info)
        return 0
    print(f"{args.system}: {info['result']} in {info['num_steps']} steps, t1 = {info['t1']:g} s")
    for name, start, end in zip(info["state_names"], info["x0"], info["final_state"]):
        print(f"  {name:>8}: {start:+10.4f} -> {end:+12.4e}")
    return 0
