"""`fatjax compare SYSTEM --n N`: FAT and the baselines from the same sampled initial states."""

from __future__ import annotations

import argparse

from .. import _defaults
from .._defaults import COMPARE_MEMBERS, CONTROLLER_NAMES, SEED
from ._errors import UsageError
from ._machine import add_machine_arguments
from ._output import print_json
from ._paths import output_dir
from ._setup import add_setup_arguments, add_solve_arguments, setup_from_args, solve_options
from ._types import nonnegative_int, positive_float, positive_int


def add_parser(subparsers):
    parser = subparsers.add_parser("compare", help="FAT against the baselines on one batch of initial states")
    add_setup_arguments(parser, x0=False, controller=False)
    add_solve_arguments(parser)
    parser.add_argument(
        "--controllers",
        nargs="+",
        choices=CONTROLLER_NAMES,
        metavar="NAME",
        help=f"which of {', '.join(CONTROLLER_NAMES)} (default: all that apply to the plant)",
    )
    parser.add_argument(
        "--n",
        type=positive_int,
        default=COMPARE_MEMBERS,
        help="initial states, uniform on the plant's default box (default %(default)s)",
    )
    parser.add_argument(
        "--seed",
        type=nonnegative_int,
        default=SEED,
        help="random seed for the initial states (default %(default)s)",
    )
    parser.add_argument(
        "--tol",
        type=positive_float,
        default=_defaults.TOL,
        help="converged: |x(t1)|_inf < tol, angles wrapped (default %(default)s)",
    )
    parser.add_argument(
        "--lockstep",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="--lockstep (the default) or --no-lockstep, as in fatjax montecarlo",
    )
    parser.add_argument(
        "--out",
        type=output_dir,
        metavar="DIR",
        help="keep each controller's study in DIR/NAME; resume the studies found there",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_machine_arguments(parser)


def initial_states(system, n: int, seed: int):
    """`n` states uniform on the plant's default box (a numpy array)."""
    import numpy as np

    from .. import samplers

    low, high = samplers.default_box(system)
    return np.random.default_rng(seed).uniform(low, high, size=(n, system.state_dim))


def _applicable(setup, names):
    from .. import zoo

    controllers = {}
    for name in names or zoo.CONTROLLER_NAMES:
        try:
            controllers[name] = zoo.controller(name, setup)
        except ValueError as error:
            if names:  # asked for by name: say why it does not apply
                raise UsageError(f"--controllers {name}: {error}") from None
    return controllers


def run(args):
    from .._compare import QUANTILES, compare
    from .._options import COMPARE_OPTIONS
    from .._settings import Execution, Independent, Lockstep

    setup = setup_from_args(args)
    controllers = _applicable(setup, args.controllers)
    x0s = initial_states(setup.system, args.n, args.seed)
    solving = Lockstep() if args.lockstep else Independent()
    execution = Execution(progress=False, out=args.out)
    options = solve_options(args, COMPARE_OPTIONS)
    summaries = compare(
        setup.system, controllers, x0s, setup.t1, tol=args.tol, options=options, solving=solving, execution=execution
    )
    if args.json:
        print_json(
            {
                "system": args.system,
                "n": args.n,
                "seed": args.seed,
                "t1": setup.t1,
                "tol": args.tol,
                "quantiles": list(QUANTILES),
                "controllers": {name: summary._asdict() for name, summary in summaries.items()},
            }
        )
        return 0
    print(
        f"{args.system}: {args.n} initial states (seed {args.seed}), "
        f"t1 = {setup.t1:g} s, converged: |x(t1)|_inf < {args.tol:g}"
    )
    print("  conv.: fraction of all members converged (a failure counts as not), with its 95 % Wilson interval")
    quantiles = " ".join(f"{'q' + format(q, 'g'):>9}" for q in QUANTILES)
    print(
        f"  {'controller':<10} {'conv.':>6} {'95 % interval':>14} {'failed':>6} {quantiles} "
        f"{'settle s':>9} {'peak |u|':>9} {'steps':>8}"
    )
    for name, s in summaries.items():
        finals = " ".join(f"{q:>9.2e}" for q in s.final_error)
        low, high = s.converged_ci95
        print(
            f"  {name:<10} {s.converged:>6.2f} {f'[{low:.2f}, {high:.2f}]':>14} {s.failed:>6d} {finals} "
            f"{s.settling_time:>9.3g} {s.peak_input:>9.3g} {s.steps:>8.0f}"
        )
    return 0
