"""The options that describe a closed loop (the plant, its FAT controller or a baseline, the
basis, the horizon, a parameter file) and how each rollout is integrated, and the setup and
solve options they build. The defaults are the library's (`fatjax._defaults`)."""

from __future__ import annotations

import argparse

from .. import _defaults
from .._defaults import (
    BASIS,
    BASIS_NAMES,
    CONTROLLER,
    CONTROLLER_NAMES,
    DELTA,
    ROBUST,
    ROBUST_NAMES,
    SOLVER,
    SOLVER_NAMES,
    SYSTEM_NAMES,
)
from ._errors import UsageError
from ._types import finite_float, nonnegative_float, nonnegative_int, positive_float


def system_setup(name: str):
    """The setup builder of the named system (fatjax.zoo.SETUPS)."""
    from .. import zoo

    return zoo.SETUPS[name]


def add_setup_arguments(
    parser: argparse.ArgumentParser,
    *,
    x0: bool = True,
    controller: bool = True,
    t1: float = _defaults.T1,
    t1_why: str = "",
) -> None:
    """The options that pick a plant and a FAT controller (defaults: the paper's setups).
    A command whose horizon is not the setups' gives its `t1` and the reason, `t1_why`,
    which its --help shows."""
    parser.add_argument("system", choices=sorted(SYSTEM_NAMES), help="which plant")
    if controller:
        parser.add_argument(
            "--controller",
            choices=CONTROLLER_NAMES,
            default=CONTROLLER,
            help="FAT or a baseline to compare with (default %(default)s)",
        )
    parser.add_argument(
        "--order", type=nonnegative_int, default=_defaults.ORDER, help="basis order N (default %(default)s)"
    )
    parser.add_argument(
        "--basis", choices=BASIS_NAMES, default=BASIS, help="basis family (default %(default)s, the paper's t^i)"
    )
    t1_help = "final time in s (default %(default)s" + (f": {t1_why})" if t1_why else ")")
    parser.add_argument("--t1", type=positive_float, default=t1, help=t1_help)
    if x0:
        parser.add_argument(
            "--x0", type=finite_float, nargs="+", metavar="V", help="initial state (default: the paper's)"
        )
    parser.add_argument(
        "--robust", choices=ROBUST_NAMES, default=ROBUST, help="robust term's shape (default %(default)s)"
    )
    parser.add_argument(
        "--width", type=positive_float, default=_defaults.WIDTH, help="boundary-layer width for saturation/tanh"
    )
    parser.add_argument(
        "--delta", type=nonnegative_float, default=DELTA, help="robust-term bound (default %(default)s, the paper's)"
    )
    parser.add_argument(
        "--radius", type=positive_float, help=f"ball radius R in m (rolling-ball only; default {_defaults.RADIUS})"
    )
    parser.add_argument(
        "--params", metavar="FILE", help="controller parameters to use (JSON written by fatjax tune --out)"
    )


def add_solve_arguments(
    parser, pcoeff: float = _defaults.PCOEFF, icoeff: float = _defaults.ICOEFF, step_control_why: str = ""
) -> None:
    """How each rollout is integrated: the method (unrolled), its tolerances and its step
    control (`pcoeff`, `icoeff`: the command's default, as its Python entry point's; a
    command whose step control is not the studies' says why in `step_control_why`). A
    study records them in its configuration, so a resume refuses a changed method."""
    parser.add_argument(
        "--solver", choices=SOLVER_NAMES, default=SOLVER, help="explicit Runge-Kutta, unrolled (default %(default)s)"
    )
    parser.add_argument(
        "--rtol", type=positive_float, default=_defaults.RTOL, help="relative tolerance (default %(default)s)"
    )
    parser.add_argument(
        "--atol", type=positive_float, default=_defaults.ATOL, help="absolute tolerance (default %(default)s)"
    )
    parser.add_argument(
        "--pcoeff",
        type=nonnegative_float,
        default=pcoeff,
        help="the step control's proportional coefficient (default %(default)s; 0 with --icoeff 1 is diffrax's "
        f"integral controller, {_defaults.PCOEFF} with {_defaults.ICOEFF} the studies' PI controller: fewer steps "
        "on a stiff loop" + (f"; {step_control_why})" if step_control_why else ")"),
    )
    parser.add_argument(
        "--icoeff",
        type=positive_float,
        default=icoeff,
        help="the step control's integral coefficient (default %(default)s)",
    )


def solve_options(args, base):
    """`base` (a `fatjax.SolveOptions`) with the solver, tolerances and step control the
    options name."""
    from ..solvers import make_solver

    return base.replace(
        solver=make_solver(args.solver), rtol=args.rtol, atol=args.atol, pcoeff=args.pcoeff, icoeff=args.icoeff
    )


def setup_from_args(args):
    """Build the `(system, controller, x0, t1)` the options describe."""
    import numpy as np

    from .. import zoo
    from ..basis import make_basis
    from ..robust import make_robust

    options = dict(order=args.order, t1=args.t1, delta=args.delta, robust=make_robust(args.robust, args.width))
    if args.radius is not None:
        if args.system != "rolling-ball":
            raise UsageError("--radius applies only to rolling-ball")
        options["radius"] = args.radius
    # A state basis is sized by the plant: the setup's plant first, then its basis.
    plant = system_setup(args.system)(**options).system
    setup = system_setup(args.system)(**options, basis=make_basis(args.basis, args.order, args.t1, plant))
    x0 = getattr(args, "x0", None)
    if x0 is not None:
        m = setup.system.state_dim
        if len(x0) != m:
            names = ", ".join(setup.system.state_names)
            raise UsageError(f"--x0 takes {m} numbers for {args.system} ({names}), got {len(x0)}")
        setup = setup._replace(x0=np.asarray(x0, dtype=float))
    setup = setup._replace(controller=zoo.controller(getattr(args, "controller", CONTROLLER), setup))
    if getattr(args, "params", None) is not None:
        from ..tune import load_params

        setup = setup._replace(controller=load_params(args.params, setup.controller, setup.system))
    return setup
