"""`fatjax check SYSTEM`: the accessibility rank test of a plant at one state."""

from __future__ import annotations

from .._defaults import BRACKET_DEPTH, SYSTEM_NAMES
from ._errors import UsageError
from ._output import print_json
from ._setup import system_setup
from ._types import finite_float, positive_float, positive_int


def add_parser(subparsers):
    parser = subparsers.add_parser("check", help="Lie-bracket accessibility rank of a plant at a state")
    parser.add_argument("system", choices=sorted(SYSTEM_NAMES), help="which plant")
    parser.add_argument(
        "--at", type=finite_float, nargs="+", metavar="V", help="the state (default: the equilibrium, 0)"
    )
    parser.add_argument(
        "--depth",
        type=positive_int,
        default=BRACKET_DEPTH,
        help="bracket depth; 1 = the fields alone (default %(default)s)",
    )
    parser.add_argument(
        "--restructured", action="store_true", help="test the columns of P = G G* (the paper's g_i*) instead of G's"
    )
    parser.add_argument(
        "--rtol", type=positive_float, help="relative singular-value tolerance (default: sqrt of float64 epsilon)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args):
    import numpy as np

    from ..analysis import accessibility

    system = system_setup(args.system)().system
    m = system.state_dim
    at = np.zeros(m) if args.at is None else np.asarray(args.at, dtype=float)
    if at.shape != (m,):
        raise UsageError(f"--at takes {m} numbers for {args.system} ({', '.join(system.state_names)}), got {at.size}")
    result = accessibility(system, at, args.depth, restructured=args.restructured, rtol=args.rtol)
    fields = "columns of P = G G*" if args.restructured else "columns of G"
    info = {
        "system": args.system,
        "state_names": list(system.state_names),
        "at": at.tolist(),
        "fields": fields,
        "depth": args.depth,
        "num_fields": result.num_fields,
        "state_dim": m,
        "rank": int(result.rank),
        "full_rank": bool(result.full_rank),
        "singular_values": np.asarray(result.singular_values).tolist(),
        "tolerance": float(result.tolerance),
    }
    if args.json:
        print_json(info)
        return 0
    verdict = "locally accessible" if info["full_rank"] else "NOT full rank"
    print(f"{args.system} at ({', '.join(f'{v:g}' for v in at)}): rank {info['rank']} of {m}, {verdict}")
    print(f"  {info['num_fields']} fields and brackets up to depth {args.depth} of the {fields}")
    print(
        f"  singular values: {', '.join(f'{s:.4g}' for s in info['singular_values'])} "
        f"(tolerance {info['tolerance']:.3g})"
    )
    return 0
