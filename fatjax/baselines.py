"""Classical stabilisers behind the same interface as `FATController`, to compare against.

- `ProjectedFeedback`: `u = G* (-K x)`, FAT without its adaptation or robust term, so
  that what the adaptation adds is measurable;
- `PolarUnicycle`: the discontinuous polar-coordinate law of Aicardi et al. (1995) for
  the unicycle;
- `SamsonChained`: Samson's (1995) time-varying feedback for the chained form, and for
  the unicycle through its chained coordinates.

Each is stateless: its controller state is an empty array, so `simulate` and the batch
tools drive it unchanged. `Feedback.ustar` is the commanded velocity `G u` for all three.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._checks import check_positive
from ._plants import ChainedForm, Unicycle
from .constraints import Positive, Tunable
from .controller import AbstractController, Feedback
from .gains import AbstractGain, ConstantGain, gain_tunables
from .systems import AbstractSystem, wrap_angle

__all__ = ["PolarUnicycle", "ProjectedFeedback", "SamsonChained"]


def _as_float(value) -> Array:
    return jnp.asarray(value, dtype=jnp.result_type(float))


def _no_state(x) -> Array:
    """The controller state of a stateless controller (and its derivative)."""
    return jnp.zeros((0,), x.dtype)


def _positive_scalars(*names: str) -> dict[str, Tunable]:
    return {name: Tunable(operator.attrgetter(name), Positive(), "scalar") for name in names}


def _driven(system: AbstractSystem, x, u) -> Feedback:
    """Feedback for a plant input `u` that the law gives directly: `x' = G u`."""
    xdot = system.input_matrix(x) @ u
    return Feedback(u=u, ustar=xdot, xdot=xdot, zdot=_no_state(x))


def _require(controller, system, *kinds: type) -> None:
    if not isinstance(system, kinds):
        names = " or ".join(kind.__name__ for kind in kinds)
        raise ValueError(
            f"{type(controller).__name__} is a law for {names} plants, got {type(system).__name__}; "
            "use ProjectedFeedback or FATController for other plants"
        )


class ProjectedFeedback(AbstractController):
    """`u* = -K(t) x`, `u = G* u*` (eqs. 2-3 and 13 with `dhat = 0`, `delta = 0`, `W = I`).

    The FAT controller with its update law (11) and robust term (15) taken away: on the
    same plant and gains, the difference to `FATController` is what the adaptation buys.
    `gain` is an `AbstractGain` or a number/array (a `ConstantGain`).
    """

    gain: AbstractGain

    tunables: ClassVar[Mapping[str, Tunable]] = gain_tunables()

    def __init__(self, gain: AbstractGain | float = 1.0):
        self.gain = gain if isinstance(gain, AbstractGain) else ConstantGain(gain)

    def check(self, system):
        m = system.state_dim
        shape = eqx.filter_eval_shape(self.gain, 0.0).shape
        if shape not in ((), (m,)):
            raise ValueError(
                f"gain gives diag K(t) of shape {shape}, expected () or ({m},) for {type(system).__name__}"
            )

    def init(self, system, x0):
        return _no_state(x0)

    def __call__(self, t, x, z, system):
        ustar = -self.gain(t) * x
        return Feedback(
            u=system.pseudoinverse(x) @ ustar, ustar=ustar, xdot=system.projector(x) @ ustar, zdot=_no_state(x)
        )


class PolarUnicycle(AbstractController):
    """The polar-coordinate stabiliser of M. Aicardi, G. Casalino, A. Bicchi and
    A. Balestrino, "Closed loop steering of unicycle-like vehicles via Lyapunov
    techniques", IEEE Robotics & Automation Magazine 2(1), 1995.

    With `e` the distance to the goal, `theta_g = atan2(-y, -x)` the direction of the
    goal-minus-vehicle vector in the goal frame and `alpha = theta_g - theta` (wrapped),
    the plant is `e' = -v cos alpha`, `alpha' = -omega + v sin alpha / e`,
    `theta_g' = v sin alpha / e`, and the law is

        v = gamma e cos alpha,
        omega = k alpha + gamma (cos alpha sin alpha / alpha) (alpha + h theta_g),

    which makes `V = (lambda e^2 + alpha^2 + h theta_g^2) / 2` decrease,
    `V' = -lambda gamma e^2 cos^2 alpha - k alpha^2`. The change to polar coordinates is
    discontinuous at the goal (and `alpha`, `theta_g` jump where they wrap), as Brockett's
    condition requires of any time-invariant stabiliser. The vehicle parks at `(0, 0)`
    facing `+x`, with the heading reached modulo `2 pi`. `gamma`, `k`, `h > 0`; the
    defaults (chosen here) park every one of 32 states drawn from the unicycle's default
    box to within 1e-2 by `t1 = 10`.
    """

    gamma: Float[Array, ""]
    k: Float[Array, ""]
    h: Float[Array, ""]

    tunables: ClassVar[Mapping[str, Tunable]] = _positive_scalars("gamma", "k", "h")

    def __init__(self, gamma=3.0, k=6.0, h=1.0):
        for name, value in (("gamma", gamma), ("k", k), ("h", h)):
            check_positive(name, value)
        self.gamma, self.k, self.h = map(_as_float, (gamma, k, h))

    def check(self, system):
        _require(self, system, Unicycle)

    def init(self, system, x0):
        return _no_state(x0)

    def __call__(self, t, x, z, system):
        e = jnp.hypot(x[0], x[1])
        theta_g = jnp.arctan2(-x[1], -x[0])
        alpha = wrap_angle(theta_g - x[2])
        # sin(alpha) / alpha = sinc(alpha / pi): finite and smooth through alpha = 0.
        v = self.gamma * e * jnp.cos(alpha)
        omega = self.k * alpha + self.gamma * jnp.cos(alpha) * jnp.sinc(alpha / jnp.pi) * (alpha + self.h * theta_g)
        return _driven(system, x, jnp.stack([v, omega]))


class SamsonChained(AbstractController):
    """Time-varying point stabiliser for the chained form (`fatjax.ChainedForm`), after
    C. Samson, "Control of chained systems: application to path following and
    time-varying point-stabilization of mobile robots", IEEE TAC 40(1), 1995.

    With `xbar = (x2, ..., xn)` and `y_j = x_(n+1-j)` (so `y_1 = xn`, `y_(n-1) = x2`):

        u1 = -k1 x1 + h(xbar, t),   h = excitation |xbar| sin(frequency t),
        u2 = -|u1| sum_j c_j sgn(u1)^(n-1-j) y_j,   j = 1..n-1.

    For a frozen `u1` the chain `y_j' = u1 y_(j+1)`, `y_(n-1)' = u2` is, in the travelled
    distance `s` (`ds = |u1| dt`), linear with characteristic polynomial
    `lambda^(n-1) + c_(n-1) lambda^(n-2) + ... + c_1`, which is Hurwitz whatever the sign
    of `u1`; the `c_j` place all its roots at `-rate`. The term `h` keeps `u1` from dying
    while `xbar != 0` and vanishes with it, so that `x1 -> 0` too. For `n = 3`,
    `V = c_1 x3^2 + x2^2` has `V' = -2 c_2 |u1| x2^2` for either sign of `u1`.

    The unicycle `(x, y, theta)` is this chain for `n = 3` in the coordinates
    `z = (theta, x cos theta + y sin theta, x sin theta - y cos theta)`, with `omega = u1`
    and `v = u2 + z3 u1` (then `z2' = u2`, `z3' = z2 u1`), so the law drives it too; `z = 0`
    is the unicycle's goal.

    The law is continuous, smooth where `u1 != 0` and `xbar != 0`, and converges only
    asymptotically: the state shrinks by the loops `u1` drives, whose size shrinks with the
    state, so the final approach is slow (polynomial in time) -- the known price of
    smooth time-varying stabilisers, and what a comparison at a fixed `t1` shows.
    Defaults are chosen here (they converge fastest of a small grid on `n = 3, 4`);
    `k1`, `rate`, `excitation`, `frequency > 0`.
    """

    k1: Float[Array, ""]
    rate: Float[Array, ""]
    excitation: Float[Array, ""]
    frequency: Float[Array, ""]

    tunables: ClassVar[Mapping[str, Tunable]] = _positive_scalars("k1", "rate", "excitation", "frequency")

    def __init__(self, k1=2.0, rate=2.0, excitation=3.0, frequency=1.0):
        for name, value in (("k1", k1), ("rate", rate), ("excitation", excitation), ("frequency", frequency)):
            check_positive(name, value)
        self.k1, self.rate, self.excitation, self.frequency = map(_as_float, (k1, rate, excitation, frequency))

    def check(self, system):
        _require(self, system, ChainedForm, Unicycle)

    def init(self, system, x0):
        return _no_state(x0)

    def __call__(self, t, x, z, system):
        if isinstance(system, Unicycle):
            cos, sin = jnp.cos(x[2]), jnp.sin(x[2])
            chained = jnp.stack([x[2], x[0] * cos + x[1] * sin, x[0] * sin - x[1] * cos])
            u1, u2 = self._law(t, chained)
            return _driven(system, x, jnp.stack([u2 + chained[2] * u1, u1]))
        return _driven(system, x, jnp.stack(self._law(t, x)))

    def _law(self, t, x):
        """`(u1, u2)` for the chained-form state `x`."""
        n = x.shape[0]
        xbar = x[1:]
        u1 = -self.k1 * x[0] + self.excitation * jnp.linalg.norm(xbar) * jnp.sin(self.frequency * t)
        y = x[:0:-1]  # (xn, ..., x2)
        # (lambda + rate)^(n-1): c_j, the coefficient of lambda^(j-1), is C(n-1, j-1) rate^(n-j).
        j = jnp.arange(1, n)
        c = jnp.array([math.comb(n - 1, i) for i in range(n - 1)], x.dtype) * self.rate ** (n - j).astype(x.dtype)
        # |u1| sgn(u1)^(n-1-j): |u1| on every other term, counted from y_(n-1) = x2.
        scale = jnp.where((n - 1 - j) % 2 == 0, jnp.abs(u1), u1)
        u2 = -jnp.sum(c * scale * y)
        return u1, u2
