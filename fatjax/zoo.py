"""Ready-made setups for the plants beyond the paper's two, and the baselines by name.

`SETUPS` is the registry of named setups, the paper's two among them: the command line
(`fatjax simulate NAME`), the tests' plant lists and the contract tests read it, so a new
plant joins by one entry here (and the command line's copy of the names).

Each setup builder returns a `fatjax.paper.Setup` `(system, controller, x0, t1)` with a
FAT controller, and takes the same keyword options as `fatjax.paper.unicycle` (`order`,
`basis`, `t1`, and `FATController`'s `delta`, `gamma`, `robust`, `weight`), plus
the plant's own parameter and `gain`. The paper gives no gains for these plants: the
default is the constant `K = I`, a neutral starting point rather than a tuned one.

`controller(name, setup)` swaps the setup's FAT controller for a baseline of
`fatjax.baselines` ("plain" keeps FAT's gains, so the two differ by the adaptation only).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax.numpy as jnp

from . import _defaults
from ._checks import check_positive
from ._plants import BrockettIntegrator, ChainedForm, KinematicCar, UnicycleTrailer
from .baselines import PolarUnicycle, ProjectedFeedback, SamsonChained
from .basis import AbstractBasis
from .controller import AbstractController
from .paper import Setup, _controller, rolling_ball, unicycle
from .systems import AbstractSystem

__all__ = ["CONTROLLER_NAMES", "SETUPS", "SYSTEM_NAMES", "brockett", "car", "chained", "controller", "trailer"]

CONTROLLER_NAMES = _defaults.CONTROLLER_NAMES


def _setup(
    system: AbstractSystem, x0, *, order: int, basis: AbstractBasis | None, t1: float, gain: Any, **options
) -> Setup:
    check_positive("t1", t1)
    return Setup(system, _controller(basis, order, gain, **options), jnp.asarray(x0, dtype=jnp.result_type(float)), t1)


def brockett(
    *, order: int = _defaults.ORDER, basis=None, t1: float = _defaults.T1, x0=(1.0, 1.0, 1.0), gain=1.0, **options
) -> Setup:
    """Brockett's integrator (`fatjax.BrockettIntegrator`) from `x0 = (1, 1, 1)`."""
    return _setup(BrockettIntegrator(), x0, order=order, basis=basis, t1=t1, gain=gain, **options)


def chained(
    *, n: int = 4, order: int = _defaults.ORDER, basis=None, t1: float = _defaults.T1, x0=None, gain=1.0, **options
) -> Setup:
    """The `n`-state chained form (`fatjax.ChainedForm`), by default from a pure offset of
    the last state, `x0 = (0, ..., 0, 1)`: the direction only brackets of depth `n - 1` reach."""
    system = ChainedForm(n)
    x0 = jnp.zeros(n).at[-1].set(1.0) if x0 is None else x0
    return _setup(system, x0, order=order, basis=basis, t1=t1, gain=gain, **options)


def car(
    *,
    wheelbase=1.0,
    order: int = _defaults.ORDER,
    basis=None,
    t1: float = _defaults.T1,
    x0=(2.0, 2.0, 0.0, 0.0),
    gain=1.0,
    **options,
) -> Setup:
    """The kinematic car (`fatjax.KinematicCar`) from `x0 = (2 m, 2 m, 0, 0)`: parallel to
    its goal heading, offset sideways and behind."""
    return _setup(KinematicCar(wheelbase), x0, order=order, basis=basis, t1=t1, gain=gain, **options)


def trailer(
    *,
    length=1.0,
    order: int = _defaults.ORDER,
    basis=None,
    t1: float = _defaults.T1,
    x0=(2.0, 2.0, 0.0, 0.0),
    gain=1.0,
    **options,
) -> Setup:
    """The unicycle with a trailer (`fatjax.UnicycleTrailer`) from `x0 = (2 m, 2 m, 0, 0)`."""
    return _setup(UnicycleTrailer(length), x0, order=order, basis=basis, t1=t1, gain=gain, **options)


# name -> setup builder: every named plant, each with its default setup.
SETUPS: dict[str, Callable[..., Setup]] = {
    "unicycle": unicycle,
    "rolling-ball": rolling_ball,
    "brockett": brockett,
    "chained": chained,
    "car": car,
    "trailer": trailer,
}
SYSTEM_NAMES = _defaults.SYSTEM_NAMES  # the registry's names (tests/test_cli.py checks them)


def controller(name: str, setup: Setup) -> AbstractController:
    """The controller `name` (one of `CONTROLLER_NAMES`) for `setup`'s plant, with defaults.

    `"fat"` is the setup's own controller; `"plain"` is `ProjectedFeedback` with its gains;
    `"polar"` (`PolarUnicycle`, unicycle only) and `"samson"` (`SamsonChained`, chained
    form and unicycle) raise `ValueError` for other plants.
    """
    if name == "fat":
        return setup.controller
    if name == "plain":
        return ProjectedFeedback(setup.controller.gain)
    if name in ("polar", "samson"):
        baseline = PolarUnicycle() if name == "polar" else SamsonChained()
        baseline.check(setup.system)
        return baseline
    raise ValueError(f"controller must be one of {', '.join(CONTROLLER_NAMES)}; got {name!r}")
