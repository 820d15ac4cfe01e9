"""Where the members start, for the commands that draw them (`montecarlo`, `rare`): the
plant's default box or a Gaussian around the paper's start, and, for a study, a grid."""

from __future__ import annotations

import argparse

from .._defaults import GAUSS_SPREAD, GRID_STATES, SAMPLER
from ._errors import UsageError
from ._types import nonnegative_float, nonnegative_int


def add_sampler_arguments(parser: argparse.ArgumentParser, *, grid: bool) -> None:
    """`--sampler` and `--std` (and, with `grid`, the grid sampler and `--grid-states`)."""
    parser.add_argument(
        "--sampler",
        choices=("box", "gauss", "grid") if grid else ("box", "gauss"),
        default=SAMPLER,
        help="box: uniform on the default box; gauss: normal around the paper's x0 (--std)"
        + ("; grid: a square grid over two states (--grid-states), the others at the paper's x0" if grid else ""),
    )
    parser.add_argument(
        "--std",
        type=nonnegative_float,
        nargs="+",
        metavar="S",
        help=f"--sampler gauss std, one or one per state (default {GAUSS_SPREAD:g} x the box width)",
    )
    if grid:
        parser.add_argument(
            "--grid-states",
            type=nonnegative_int,
            nargs=2,
            default=GRID_STATES,
            metavar=("I", "J"),
            help=f"--sampler grid: the two states spanned (default {GRID_STATES[0]} {GRID_STATES[1]})",
        )


def random_sampler(args, setup):
    """The `fatjax.Box` or `fatjax.Gaussian` that `--sampler box|gauss` and `--std` name."""
    import numpy as np

    from ..samplers import Box, Gaussian, default_box

    if args.sampler == "box":
        return Box.default(setup.system)
    m = setup.system.state_dim
    std = GAUSS_SPREAD * np.subtract(*default_box(setup.system)[::-1]) if args.std is None else np.asarray(args.std)
    if std.shape not in ((1,), (m,)):
        raise UsageError(f"--std takes 1 or {m} numbers for {args.system}, got {std.size}")
    return Gaussian(setup.x0, np.broadcast_to(std, (m,)))
