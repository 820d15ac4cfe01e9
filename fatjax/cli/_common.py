"""What the subcommands share: one-line usage errors, checked argument types, the
plant/controller options every study takes, and JSON output."""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from .. import paper, zoo
from ..basis import BASIS_NAMES, make_basis
from ..tune import load_params


class UsageError(Exception):
    """Bad command-line input: printed as one line on stderr, exit code 2."""

    def __init__(self, message: str, prog: str = "fatjax"):
        super().__init__(message)
        self.prog = prog


class ArgumentParser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message, self.prog)


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def nonnegative_float(text: str) -> float:
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def _integer(text: str, minimum: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
    return value


def nonnegative_int(text: str) -> int:
    return _integer(text, 0)


def positive_int(text: str) -> int:
    return _integer(text, 1)


# Each named system: its paper setup builder and whether it takes a radius.
SYSTEMS = {
    "unicycle": paper.unicycle,
    "rolling-ball": paper.rolling_ball,
    "brockett": zoo.brockett,
    "chained": zoo.chained,
    "car": zoo.car,
    "trailer": zoo.trailer,
}


def add_setup_arguments(parser: argparse.ArgumentParser, *, x0: bool = True, controller: bool = True) -> None:
    """The options that pick a plant and a FAT controller (defaults: the paper's setups)."""
    parser.add_argument("system", choices=sorted(SYSTEMS), help="which plant")
    if controller:
        parser.add_argument(
            "--controller",
            choices=zoo.CONTROLLER_NAMES,
            default="fat",
            help="FAT or a baseline to compare with (default %(default)s)",
        )
    parser.add_argument(
        "--order", type=nonnegative_int, default=paper.DEFAULT_ORDER, help="basis order N (default %(default)s)"
    )
    parser.add_argument(
        "--basis", choices=BASIS_NAMES, default="polynomial", help="basis family (default %(default)s, the paper's t^i)"
    )
    parser.add_argument(
        "--t1", type=positive_float, default=paper.DEFAULT_T1, help="final time in s (default %(default)s)"
    )
    if x0:
        parser.add_argument(
            "--x0", type=finite_float, nargs="+", metavar="V", help="initial state (default: the paper's)"
        )
    parser.add_argument(
        "--delta", type=nonnegative_float, default=0.0, help="robust-term bound delta (default 0, the paper's)"
    )
    parser.add_argument("--robust", choices=("sign", "saturation", "tanh"), default="sign", help="robust term's shape")
    parser.add_argument("--width", type=positive_float, default=0.05, help="boundary-layer width for saturation/tanh")
    parser.add_argument(
        "--radius", type=positive_float, help=f"ball radius R in m (rolling-ball only; default {paper.DEFAULT_RADIUS})"
    )
    parser.add_argument(
        "--params", metavar="FILE", help="controller parameters to use (JSON written by fatjax tune --out)"
    )


def setup_from_args(args) -> paper.Setup:
    """Build the `(system, controller, x0, t1)` the options describe."""
    options = dict(
        order=args.order,
        basis=make_basis(args.basis, args.order, args.t1),
        t1=args.t1,
        delta=args.delta,
        robust=args.robust,
        width=args.width,
    )
    if args.radius is not None:
        if args.system != "rolling-ball":
            raise UsageError("--radius applies only to rolling-ball")
        options["radius"] = args.radius
    setup = SYSTEMS[args.system](**options)
    x0 = getattr(args, "x0", None)
    if x0 is not None:
        m = setup.system.state_dim
        if len(x0) != m:
            names = ", ".join(setup.system.state_names)
            raise UsageError(f"--x0 takes {m} numbers for {args.system} ({names}), got {len(x0)}")
        setup = setup._replace(x0=np.asarray(x0, dtype=float))
    setup = setup._replace(controller=zoo.controller(getattr(args, "controller", "fat"), setup))
    if getattr(args, "params", None) is not None:
        setup = setup._replace(controller=load_params(args.params, setup.controller, setup.system))
    return setup


def jsonable(value):
    """Arrays to lists; non-finite floats to None (JSON has no inf or nan)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (np.ndarray, np.generic)) or hasattr(value, "__array__"):
        return jsonable(np.asarray(value).tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def print_json(value) -> None:
    json.dump(jsonable(value), sys.stdout, indent=2)
    sys.stdout.write("\n")
