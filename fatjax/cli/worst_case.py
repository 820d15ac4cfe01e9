"""`fatjax worst-case SYSTEM --budget B ...`: the worst initial state in the plant's default
box, found by exploring it and refining the worst points by compass search, against random
sampling with the same number of rollouts; as a table or JSON, and a figure of the worst
trajectory and of the search's progress. With `--out DIR` every batch of rollouts is kept in
DIR, and the same command run again resumes an interrupted search."""

from __future__ import annotations

from .. import _defaults
from ._errors import UsageError
from ._output import print_json
from ._paths import output_file
from ._searches import add_search_arguments, search_arguments
from ._setup import add_setup_arguments, add_solve_arguments, setup_from_args
from ._types import nonnegative_float, positive_float, positive_int

NAME = "worst-case"


def add_parser(subparsers):
    parser = subparsers.add_parser(
        NAME, help="search the default box for the initial state with the largest final error"
    )
    add_setup_arguments(parser, x0=False)
    add_solve_arguments(parser)
    parser.add_argument(
        "--budget",
        type=positive_int,
        default=_defaults.WORST_CASE_BUDGET,
        help="rollouts the search may use (default %(default)s)",
    )
    parser.add_argument(
        "--starts",
        type=positive_int,
        help="local searches, from the worst points explored (default: about 10 steps each)",
    )
    parser.add_argument(
        "--steps", type=positive_int, help="compass steps per start (default: what a quarter of the budget leaves)"
    )
    parser.add_argument(
        "--bias",
        type=nonnegative_float,
        metavar="B",
        help="also search a constant disturbance in [-B, B] per state",
    )
    parser.add_argument(
        "--tol",
        type=positive_float,
        default=_defaults.TOL,
        help="converged means max_j |e_j(t1)| < tol (default %(default)s)",
    )
    parser.add_argument(
        "--plot",
        type=output_file(plot=True),
        metavar="FILE",
        help="write a figure (PNG, PDF, ...) of the worst trajectory found and of the search's progress",
    )
    add_search_arguments(parser, "a search")


def _plan(args, system) -> tuple[int, int, int]:
    """`(starts, steps, exploration)`, or a usage error, before anything is compiled."""
    from .._worst_case_search import plan

    size = system.state_dim * (1 if args.bias is None else 2)
    try:
        return plan(args.budget, size, args.starts, args.steps)
    except ValueError as error:
        raise UsageError(f"--budget/--starts/--steps: {error}", f"fatjax {NAME}") from None


def _method(sample) -> dict:
    """One method's worst point, as JSON."""
    info = {
        "x0": sample.x0,
        "final_error": sample.final_error,
        "evaluations": sample.evaluations,
        "failed": sample.failed,
        "seconds": sample.seconds,
        "best_so_far": sample.best_so_far,
        "best_so_far_evaluations": sample.best_so_far_evaluations,
    }
    if sample.bias is not None:
        info["bias"] = sample.bias
    return info


def _info(args, setup, result) -> dict:
    names = list(setup.system.state_names)
    search = result.search
    info = {
        "system": args.system,
        "budget": args.budget,
        "seed": args.seed,
        "t1": float(setup.t1),
        "state_names": names,
        "x0": result.x0,
        "final_error": result.final_error,
        "found_by": result.found_by,
        "worst_state": names[result.worst_state],
        "final_abs_error": result.final_abs_error,
        "tight_final_error": result.tight_final_error,
        "sensitive": result.sensitive,
        "late_gain": result.late_gain,
        "evaluations": result.evaluations,
        "starts": search.starts,
        "boundary_starts": search.boundary_starts,
        "steps": search.steps,
        "exploration": search.exploration,
        "failed": search.failed + (0 if result.random is None else result.random.failed),
        "converged": result.converged,
        "tol": args.tol,
        "best_so_far": search.best_so_far,
        "seconds": search.seconds + (0.0 if result.random is None else result.random.seconds),
        "computed": result.computed,
        "devices": result.devices,
        "search": _method(search),
        "random": None if result.random is None else _method(result.random),
        "order": args.order,
        "basis": args.basis,
        "delta": args.delta,
    }
    if result.bias is not None:
        info["bias"] = result.bias
        info["bias_bound"] = args.bias
    return info


def _table(info: dict) -> str:
    def vector(v):
        return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"

    names = ", ".join(info["state_names"])
    search, random = info["search"], info["random"]
    lines = [
        f"{info['system']}: worst final error max_j |e_j(t1)| at t1 = {info['t1']:g} s, "
        f"budget {info['budget']} rollouts, seed {info['seed']}",
        f"  worst seen: {info['final_error']:.4g} in {info['worst_state']} (found by {info['found_by']}), "
        f"from ({names}) = {vector(info['x0'])}" + (f", bias {vector(info['bias'])}" if "bias" in info else ""),
        f"  search ({info['exploration']} explored, then {info['starts']} compass searches"
        + (f" and {info['boundary_starts']} from the failed region's boundary" if info["boundary_starts"] else "")
        + f" x {info['steps']} steps): "
        f"{search['final_error']:.4g}; its last quarter gained {100 * info['late_gain']:.2g} %",
    ]
    if random is not None:
        lines.append(f"  random sampling ({random['evaluations']} draws): {random['final_error']:.4g}")
    lines += [
        f"  {info['evaluations']} rollouts ({info['failed']} failed) in {info['seconds']:.1f} s (compile included), "
        f"{info['computed']} of the search's solved here on {info['devices']} device(s)",
        f"  solved again at 100x tighter tolerances: {info['tight_final_error']:.4g}"
        + (
            " (sensitive: read the worst case as a sample of a chaotic or diverging loop, not a bound)"
            if info["sensitive"]
            else ""
        ),
        f"  worst case within tol = {info['tol']:g}: {'yes' if info['converged'] else 'no'}",
    ]
    return "\n".join(lines)


def run(args):
    setup = setup_from_args(args)
    _plan(args, setup.system)  # before anything is compiled

    import numpy as np

    from .._worst_case import worst_case

    result = worst_case(
        setup.system,
        setup.controller,
        budget=args.budget,
        starts=args.starts,
        steps=args.steps,
        disturbance_bound=args.bias,
        tol=args.tol,
        **search_arguments(args, setup),
    )
    info = _info(args, setup, result)
    if args.plot:
        from .. import plot

        plot.worst_case_overview(result).savefig(args.plot, dpi=120)
    if args.json:
        print_json(info)
    else:
        print(_table(info))
    if not np.isfinite(result.final_error):
        return 1
    return 0
