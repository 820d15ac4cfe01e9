"""The FAT controller's robust term: `u* = ... - delta * robust(x)` (eq. 15 and its smooth versions).

- `Sign()`: `sgn(x)`, the paper's (eq. 15);
- `Saturation(width)`: `clip(x / width, -1, 1)`, a boundary layer of half-width `width`;
- `Tanh(width)`: `tanh(x / width)`, a smooth boundary layer.

`width` is a scalar or one value per state, `> 0`, an array (changing it never recompiles;
gradients flow to it). `sgn` has a zero derivative almost everywhere, so tuning replaces it
by its smooth stand-in `term.smooth()`: `Sign(width).smooth() == Tanh(width)`. That is the
only use of a `Sign`'s `width` (default 0.05, as the others'); `sgn` itself has no layer.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _defaults
from ._checks import check_positive

__all__ = ["ROBUST_NAMES", "AbstractRobust", "Saturation", "Sign", "Tanh", "make_robust"]


def _width(width) -> Array:
    check_positive("width", width)
    return jnp.asarray(width, dtype=jnp.result_type(float))


class AbstractRobust(eqx.Module):
    """A bounded odd function of the state, `robust(x)` of the shape of `x`, `|robust| <= 1`."""

    width: eqx.AbstractVar[Float[Array, "*m"]]
    name: eqx.AbstractClassVar[str]  # what the command line's --robust calls it

    @abc.abstractmethod
    def __call__(self, x: Float[Array, " m"]) -> Float[Array, " m"]:
        """The robust term's shape at `x`, elementwise."""

    @abc.abstractmethod
    def smooth(self) -> AbstractRobust:
        """A version with an informative derivative (for tuning): itself if it has one."""


class Sign(AbstractRobust):
    """`sgn(x)` (eq. 15). `width` is only that of its smooth stand-in `Tanh(width)`."""

    width: Float[Array, "*m"]
    name: ClassVar[str] = "sign"

    def __init__(self, width=_defaults.WIDTH):
        self.width = _width(width)

    def __call__(self, x):
        return jnp.sign(x)

    def smooth(self):
        return Tanh(self.width)


class Saturation(AbstractRobust):
    """`clip(x / width, -1, 1)`: `sgn` outside the layer `|x| < width`, linear inside."""

    width: Float[Array, "*m"]
    name: ClassVar[str] = "saturation"

    def __init__(self, width=_defaults.WIDTH):
        self.width = _width(width)

    def __call__(self, x):
        return jnp.clip(x / self.width, -1, 1)

    def smooth(self):
        return self


class Tanh(AbstractRobust):
    """`tanh(x / width)`: smooth everywhere, `sgn` in the limit `width -> 0`."""

    width: Float[Array, "*m"]
    name: ClassVar[str] = "tanh"

    def __init__(self, width=_defaults.WIDTH):
        self.width = _width(width)

    def __call__(self, x):
        return jnp.tanh(x / self.width)

    def smooth(self):
        return self


_BY_NAME = {cls.name: cls for cls in (Sign, Saturation, Tanh)}
ROBUST_NAMES = _defaults.ROBUST_NAMES  # the registry's names (tests/test_cli.py checks them)


def make_robust(name: str, width=_defaults.WIDTH) -> AbstractRobust:
    """The robust term called `name` (one of `ROBUST_NAMES`) with boundary layer `width`."""
    if name not in _BY_NAME:
        raise ValueError(f"robust must be one of {', '.join(ROBUST_NAMES)}; got {name!r}")
    return _BY_NAME[name](width)
