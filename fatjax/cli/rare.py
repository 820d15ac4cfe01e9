"""`fatjax rare SYSTEM --above E ...`: the probability that a start drawn uniformly from the
plant's default box (or, with `--sampler gauss`, normally around the paper's start) ends with
a final error above E (default: the study's tolerance, the failure a study counts), by
subset simulation, with its 95 % interval and the rollouts it took. With `--out DIR` every
batch of rollouts is kept in DIR, and the same command run again resumes."""

from __future__ import annotations

from .. import _defaults
from ._errors import UsageError
from ._output import print_json
from ._paths import TABLE_FORMATS, output_file
from ._samplers import add_sampler_arguments, random_sampler
from ._searches import add_search_arguments, search_arguments
from ._setup import add_setup_arguments, add_solve_arguments, setup_from_args
from ._types import nonnegative_int, positive_float, positive_int

NAME = "rare"


def add_parser(subparsers):
    parser = subparsers.add_parser(NAME, help="the probability of a rare failure, far below what a study can see")
    add_setup_arguments(parser, x0=False)
    add_solve_arguments(parser)
    add_sampler_arguments(parser, grid=False)
    parser.add_argument(
        "--above",
        type=positive_float,
        default=_defaults.TOL,
        metavar="E",
        help="a failure is a final error max_j |e_j(t1)| above E, or a failed solve (default %(default)s)",
    )
    parser.add_argument(
        "--n", type=positive_int, default=_defaults.RARE_EVENT_N, help="samples a level (default %(default)s)"
    )
    parser.add_argument(
        "--p0",
        type=positive_float,
        default=_defaults.RARE_EVENT_P0,
        help="the share of a level that seeds the next (default %(default)s)",
    )
    parser.add_argument(
        "--max-levels",
        type=nonnegative_int,
        default=_defaults.RARE_EVENT_MAX_LEVELS,
        help="at most this many levels: probabilities down to about p0^levels (default %(default)s)",
    )
    parser.add_argument(
        "--table",
        type=output_file(formats=TABLE_FORMATS),
        metavar="FILE",
        help="write one row per sample of every level (level, x0, final error, above E) to FILE.csv, FILE.npz "
        '(numpy\'s, one array a column), or FILE.parquet (needs pandas and pyarrow: pip install "fatjax[tables]")',
    )
    add_search_arguments(parser, "a run")


def _check(args) -> None:
    """The sizes, before anything is compiled."""
    seeds = args.p0 * args.n
    if not (args.p0 < 1 and seeds >= 1 and seeds == round(seeds) and args.n % round(seeds) == 0):
        raise UsageError(
            f"--n/--p0: p0 * n must be a whole number of seeds that divides n, with p0 < 1 "
            f"(got --n {args.n} --p0 {args.p0})",
            f"fatjax {NAME}",
        )


def _info(args, setup, result) -> dict:
    return {
        "system": args.system,
        "above": result.threshold,
        "probability": result.probability,
        "probability_ci95": list(result.probability_ci95),
        "cov": result.cov,
        "solves": result.solves,
        "plain_solves": result.plain_solves,
        "reached": result.reached,
        "largest": result.largest,
        "levels": [
            {"threshold": lv.threshold, "fraction": lv.fraction, "acceptance": lv.acceptance, "solves": lv.solves}
            for lv in result.levels
        ],
        "failing_x0": result.failing_x0,
        "failing_final_error": result.failing_final_error,
        "n": args.n,
        "p0": args.p0,
        "seed": args.seed,
        "sampler": args.sampler,
        "t1": float(setup.t1),
        "state_names": list(setup.system.state_names),
        "computed": result.computed,
        "devices": result.devices,
        "order": args.order,
        "basis": args.basis,
        "delta": args.delta,
    }


def _table(info: dict) -> str:
    low, high = info["probability_ci95"]
    lines = [
        f"{info['system']}: P(final error max_j |e_j(t1)| > {info['above']:g} at t1 = {info['t1']:g} s) "
        f"over {'the default box' if info['sampler'] == 'box' else 'a Gaussian around the start'}, seed {info['seed']}",
        f"  {info['probability']:.3g}, 95 % interval [{low:.3g}, {high:.3g}], "
        f"from {info['solves']} rollouts in {len(info['levels'])} levels of {info['n']}",
        f"  plain sampling would need about {info['plain_solves']:.3g} for an interval as narrow",
        f"  {len(info['failing_x0'])} distinct failing starts found; "
        f"{info['computed']} rollouts solved here on {info['devices']} device(s)",
    ]
    if not info["reached"]:
        lines.append(
            "  the levels stopped climbing before the threshold (or ran out): no start that reaches it was found;"
            f" the largest final error found is {info['largest']:.4g}"
        )
    return "\n".join(lines)


def run(args):
    _check(args)
    setup = setup_from_args(args)

    from .._rare_event import rare_event

    result = rare_event(
        setup.system,
        setup.controller,
        args.above,
        sampler=random_sampler(args, setup),
        n=args.n,
        p0=args.p0,
        max_levels=args.max_levels,
        **search_arguments(args, setup),
    )
    info = _info(args, setup, result)
    if args.table:
        from ..export import write_table

        write_table(result, args.table)
    if args.json:
        print_json(info)
    else:
        print(_table(info))
    return 0
