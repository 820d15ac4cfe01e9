"""Feedback gains `t -> diag K(t)` (shape `(m,)`, or a scalar for all states).

Gain values are arrays, so changing them never recompiles and gradients flow to them.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check_finite, check_nonnegative, check_positive, concrete
from .constraints import NonNegative, Positive, Real, Tunable

__all__ = ["AbstractGain", "ConstantGain", "ExponentialGain", "gain_tunables"]


def _as_float(value) -> Array:
    return jnp.asarray(value, dtype=jnp.result_type(float))


class AbstractGain(eqx.Module):
    """The diagonal of the positive gain matrix `K(t)` in eq. (13).

    `tunables`: the parameters `fatjax.tune` may move, name -> `Tunable(get, constraint,
    shape)` with `get` taking the gain.
    """

    tunables: ClassVar[Mapping[str, Tunable]] = {}

    @abc.abstractmethod
    def __call__(self, t) -> Float[Array, "*m"]:
        """`diag K(t)`: shape `()` (one gain for every state) or `(m,)`."""


class ConstantGain(AbstractGain):
    """`K = diag(k)`, constant."""

    k: Float[Array, "*m"]

    tunables: ClassVar[Mapping[str, Tunable]] = {"k": Tunable(lambda g: g.k, Positive())}

    def __init__(self, k):
        check_positive("k", k)
        self.k = _as_float(k)

    def __call__(self, t):
        return self.k


class ExponentialGain(AbstractGain):
    """`K_j(t) = a_j + b_j exp(rate_j (t + t0))`: both of the paper's schedules.

    Fig. 2 (unicycle): `a = (5, 5, 0)`, `b = (0, 0, 1/50)`, `rate = 1`, `t0 = 0.5`.
    Fig. 4 (ball): `a = 0`, `b = (1/10, 1/10, 1/10, 1/2, 1/25)`, `rate = 1`, `t0 = 0.5`.
    `K_j(t) > 0` needs `a_j >= 0`, `b_j >= 0` and `a_j + b_j > 0`.
    """

    a: Float[Array, "*m"]
    b: Float[Array, "*m"]
    rate: Float[Array, "*m"]
    t0: Float[Array, "*m"]

    tunables: ClassVar[Mapping[str, Tunable]] = {
        "a": Tunable(lambda g: g.a, NonNegative()),
        "b": Tunable(lambda g: g.b, NonNegative()),
        "rate": Tunable(lambda g: g.rate, Real()),
    }

    def __init__(self, a=0.0, b=1.0, rate=1.0, t0=0.0):
        check_nonnegative("a", a)
        check_nonnegative("b", b)
        check_finite("rate", rate)
        check_finite("t0", t0)
        self.a, self.b, self.rate, self.t0 = map(_as_float, (a, b, rate, t0))
        a, b = concrete(a), concrete(b)
        if a is not None and b is not None and np.any(a + b <= 0):
            raise ValueError(f"a + b must be > 0 in every component so that K(t) > 0, got {(a + b).tolist()}")

    def __call__(self, t):
        return self.a + self.b * jnp.exp(self.rate * (t + self.t0))


def _through_gain(get):
    return lambda controller: get(controller.gain)


def gain_tunables(*classes: type[AbstractGain]) -> dict[str, Tunable]:
    """The `tunables` entries of a controller with a `gain` field: those of each gain
    class in `classes` (default `ConstantGain`, `ExponentialGain`), reached through the
    controller and marked with their gain class (tunable only while the gain is one)."""
    classes = classes or (ConstantGain, ExponentialGain)
    return {
        name: Tunable(_through_gain(entry.get), entry.constraint, entry.shape, part=("gain", cls))
        for cls in classes
        for name, entry in cls.tunables.items()
    }
