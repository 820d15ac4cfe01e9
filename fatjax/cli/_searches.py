"""What the commands that spend their rollouts batch by batch on the study engine (`worst-case`,
`rare`) share: a seed, a folder that keeps every batch so that the same command resumes, one
JSON object, the devices; and the arguments they hand on to the library."""

from __future__ import annotations

import argparse

from .. import _defaults
from ._machine import add_machine_arguments
from ._paths import output_dir
from ._setup import solve_options
from ._types import nonnegative_int


def add_search_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    """`--seed`, `--out DIR` (resuming `what` found there), `--json` and the device options."""
    parser.add_argument(
        "--seed", type=nonnegative_int, default=_defaults.SEED, help="random seed (default %(default)s)"
    )
    parser.add_argument(
        "--out",
        type=output_dir,
        metavar="DIR",
        help=f"write each finished batch of rollouts to DIR (made if missing); resume {what} found there",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_machine_arguments(parser, processes=False)


def search_arguments(args, setup) -> dict:
    """The root key, horizon, solve options and execution the options describe."""
    import jax

    from .._options import MONTECARLO_OPTIONS
    from .._settings import Execution

    return {
        "key": jax.random.key(args.seed),
        "t1": setup.t1,
        "options": solve_options(args, MONTECARLO_OPTIONS),
        "execution": Execution(out=args.out, progress=False),
    }
