"""`fatjax worst-case SYSTEM --budget B ...`: the worst initial state in the plant's default
box found by gradient ascent through the closed loop, against random sampling with the
same number of rollouts; as a table or JSON, and a figure of the worst trajectory."""

from __future__ import annotations

from ._common import (
    UsageError,
    add_setup_arguments,
    nonnegative_float,
    nonnegative_int,
    output_file,
    positive_float,
    positive_int,
    print_json,
    setup_from_args,
)

NAME = "worst-case"


def add_parser(subparsers):
    parser = subparsers.add_parser(
        NAME, help="search the default box for the initial state with the largest final error"
    )
    add_setup_arguments(parser, x0=False)
    parser.add_argument(
        "--budget", type=positive_int, default=512, help="rollouts the search may use (default %(default)s)"
    )
    parser.add_argument(
        "--starts", type=positive_int, help="random starts of the ascent (default budget // 16; at most budget / 2)"
    )
    parser.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default %(default)s)")
    parser.add_argument(
        "--bias",
        type=nonnegative_float,
        metavar="B",
        help="also search a constant disturbance in [-B, B] per state",
    )
    parser.add_argument(
        "--lr", type=positive_float, default=0.05, help="Adam's step, in box widths (default %(default)s)"
    )
    parser.add_argument(
        "--temperature",
        type=positive_float,
        default=0.1,
        help="log-sum-exp temperature of the smooth max of log|e_j| (default %(default)s)",
    )
    parser.add_argument(
        "--tol", type=positive_float, default=1e-2, help="converged means max_j |e_j(t1)| < tol (default %(default)s)"
    )
    parser.add_argument(
        "--plot",
        type=output_file(plot=True),
        metavar="FILE",
        help="write an overview figure (PNG, PDF, ...) of the worst trajectory found",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _starts(args) -> int:
    starts = max(1, args.budget // 16) if args.starts is None else args.starts
    if args.budget < 2 * starts:
        raise UsageError(
            f"--budget must be at least 2 x the number of starts = {2 * starts} "
            f"(one ascent step and one exact re-evaluation per start), got {args.budget}",
            f"fatjax {NAME}",
        )
    return starts


def _info(args, setup, result) -> dict:
    names = list(setup.system.state_names)
    random = {
        "x0": result.random_x0,
        "final_error": result.random_final_error,
        "evaluations": result.random_evaluations,
        "failed": result.random_failed,
        "seconds": result.random_seconds,
    }
    if result.random_bias is not None:
        random["bias"] = result.random_bias
    info = {
        "system": args.system,
        "budget": args.budget,
        "seed": args.seed,
        "t1": float(setup.t1),
        "state_names": names,
        "x0": result.x0,
        "final_error": result.final_error,
        "worst_state": names[result.worst_state],
        "final_abs_error": result.final_abs_error,
        "evaluations": result.evaluations,
        "starts": result.starts,
        "steps": result.steps,
        "failed": result.failed,
        "converged": result.converged,
        "tol": args.tol,
        "best_so_far": result.best_so_far,
        "seconds": result.seconds,
        "random": random,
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
    random = info["random"]
    lines = [
        f"{info['system']}: worst final error max_j |e_j(t1)| at t1 = {info['t1']:g} s, "
        f"budget {info['budget']} rollouts, seed {info['seed']}",
        f"  gradient ascent ({info['starts']} starts x {info['steps']} steps + {info['starts']} exact): "
        f"{info['final_error']:.4g} in {info['worst_state']}, from ({names}) = {vector(info['x0'])}"
        + (f", bias {vector(info['bias'])}" if "bias" in info else ""),
        f"  random sampling ({random['evaluations']} draws): {random['final_error']:.4g} from {vector(random['x0'])}",
        f"  {info['evaluations']} rollouts ({info['failed']} failed) in {info['seconds']:.1f} s "
        f"(compile included); random {random['seconds']:.1f} s",
        f"  worst case within tol = {info['tol']:g}: {'yes' if info['converged'] else 'no'}",
    ]
    return "\n".join(lines)


def run(args):
    starts = _starts(args)  # before anything is built or compiled
    setup = setup_from_args(args)

    import jax
    import numpy as np

    from .._worst_case import worst_case

    result = worst_case(
        setup.system,
        setup.controller,
        key=jax.random.key(args.seed),
        budget=args.budget,
        starts=starts,
        t1=setup.t1,
        disturbance_bound=args.bias,
        temperature=args.temperature,
        learning_rate=args.lr,
        tol=args.tol,
    )
    info = _info(args, setup, result)
    if args.plot:
        from .. import plot

        plot.overview(result.rollout(), setup.system).savefig(args.plot, dpi=120)
    if args.json:
        print_json(info)
    else:
        print(_table(info))
    if not np.isfinite(result.final_error):
        return 1
    return 0
