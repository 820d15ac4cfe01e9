"""The paper's two case studies as ready-made setups.

`fatjax.simulate(*fatjax.paper.unicycle())` reproduces Fig. 2, and
`fatjax.simulate(*fatjax.paper.rolling_ball())` Fig. 4. The paper leaves the basis
order `N`, `delta`, the radius `R` and the final time open; the defaults here are
documented on the site's defaults page and every one can be set.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _defaults
from ._checks import check_positive
from ._plants import RollingBall, Unicycle
from .basis import AbstractBasis, Polynomial
from .controller import AbstractController, FATController
from .gains import ExponentialGain
from .systems import AbstractSystem

__all__ = ["Setup", "rolling_ball", "unicycle"]


class Setup(NamedTuple):
    """`(system, controller, x0, t1)`, in the order `fatjax.simulate` takes them."""

    system: AbstractSystem
    controller: AbstractController
    x0: Float[Array, " m"]
    t1: float


def unicycle_gain() -> ExponentialGain:
    """Fig. 2's `K(t) = diag{5, 5, e^(t + 0.5) / 50}`."""
    return ExponentialGain(a=jnp.array([5.0, 5.0, 0.0]), b=jnp.array([0.0, 0.0, 1 / 50]), rate=1.0, t0=0.5)


def rolling_ball_gain() -> ExponentialGain:
    """Fig. 4's `K(t) = diag{e^(t+0.5)/10, e^(t+0.5)/10, e^(t+0.5)/10, e^(t+0.5)/2, e^(t+0.5)/25}`."""
    return ExponentialGain(a=0.0, b=jnp.array([1 / 10, 1 / 10, 1 / 10, 1 / 2, 1 / 25]), rate=1.0, t0=0.5)


def _controller(basis, order, gain, **options) -> FATController:
    return FATController(Polynomial(order) if basis is None else basis, gain, **options)


def unicycle(
    *,
    order: int = _defaults.ORDER,
    basis: AbstractBasis | None = None,
    t1: float = _defaults.T1,
    x0=(5.0, 5.0, jnp.pi),
    **options,
) -> Setup:
    """Fig. 2: the unicycle from `x0 = (5 m, 5 m, pi rad)` under Fig. 2's gains.

    `basis` overrides `Polynomial(order)`; `options` go to `FATController` (`delta`,
    `gamma`, `robust` (e.g. `fatjax.Tanh(0.05)`), `weight`).
    """
    check_positive("t1", t1)
    controller = _controller(basis, order, unicycle_gain(), **options)
    return Setup(Unicycle(), controller, jnp.asarray(x0, dtype=jnp.result_type(float)), t1)


def rolling_ball(
    *,
    order: int = _defaults.ORDER,
    basis: AbstractBasis | None = None,
    t1: float = _defaults.T1,
    radius: float = _defaults.RADIUS,
    x0=(1.0, 1.0, jnp.pi, jnp.pi, jnp.pi),
    **options,
) -> Setup:
    """Fig. 4: the rolling ball from `x0 = (1 m, 1 m, pi, pi, pi)` under Fig. 4's gains."""
    check_positive("t1", t1)
    controller = _controller(basis, order, rolling_ball_gain(), **options)
    return Setup(RollingBall(radius), controller, jnp.asarray(x0, dtype=jnp.result_type(float)), t1)
