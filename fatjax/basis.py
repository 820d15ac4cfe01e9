"""Basis functions `psi(t, x) -> (size,)` that approximate the mismatch `d` (eqs. 7-8).

The paper uses `psi_i = t^i` (eq. 19). Monomials grow like `t^N` and are badly
conditioned over long horizons, so better-conditioned families sit beside them:
Legendre and Chebyshev polynomials on a time window, a Fourier series, and Gaussian
bumps in time. Structure (order, number of functions) is static; windows, periods and
centres are arrays, so changing them never recompiles.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _defaults
from ._checks import check_finite, check_int, check_positive

__all__ = [
    "AbstractBasis",
    "BASIS_NAMES",
    "Chebyshev",
    "Fourier",
    "GaussianBumps",
    "Legendre",
    "Polynomial",
    "make_basis",
]


class AbstractBasis(eqx.Module):
    """Scalar basis functions `psi_i(x, t)`, i = 0..size-1, evaluated together."""

    @property
    @abc.abstractmethod
    def size(self) -> int:
        """Number of basis functions (the paper's `N + 1`)."""

    @abc.abstractmethod
    def __call__(self, t, x: Float[Array, " m"]) -> Float[Array, " size"]:
        """All basis functions at `(t, x)`."""


def _as_float(value) -> Array:
    return jnp.asarray(value, dtype=jnp.result_type(float))


class Polynomial(AbstractBasis):
    """`psi_i = t^i`, i = 0..order (eq. 19, the paper's choice)."""

    order: int = eqx.field(static=True)

    def __check_init__(self):
        check_int("order", self.order, minimum=0)

    @property
    def size(self):
        return self.order + 1

    def __call__(self, t, x):
        # A running product, not t**i: it is cheaper, and its derivative is finite at t = 0.
        t = jnp.asarray(t, dtype=x.dtype)
        return jnp.cumprod(jnp.concatenate([jnp.ones(1, x.dtype), jnp.full(self.order, t)]))


def _window(value) -> Array:
    check_positive("window", value)
    return _as_float(value)


def _window_coordinate(t, window, dtype) -> Array:
    """Map `t` in `[0, window]` to `s` in `[-1, 1]`, held at 1 after the window ends."""
    return jnp.clip(2 * jnp.asarray(t, dtype) / window - 1, -1, 1)


class _WindowPolynomial(AbstractBasis):
    """Polynomials of degree 0..order in `s = 2 t / window - 1`, built by a three-term
    recurrence; after the window, `s` is held at 1."""

    order: eqx.AbstractVar[int]
    window: eqx.AbstractVar[Float[Array, ""]]

    def __check_init__(self):
        check_int("order", self.order, minimum=0)

    @property
    def size(self):
        return self.order + 1

    @abc.abstractmethod
    def _next(self, k: int, s, current, previous):
        """The polynomial of degree `k + 1` from those of degrees `k` and `k - 1`."""

    def __call__(self, t, x):
        s = _window_coordinate(t, self.window, x.dtype)
        values = [jnp.ones_like(s), s]
        for k in range(1, self.order):
            values.append(self._next(k, s, values[k], values[k - 1]))
        return jnp.stack(values[: self.size])


class Legendre(_WindowPolynomial):
    """Legendre polynomials `P_i(s)`, `s = 2 t / window - 1`, i = 0..order.

    Orthogonal on the window, so the adaptation sees well-separated directions where
    monomials are nearly collinear. After the window, `s` is held at 1.
    """

    order: int = eqx.field(static=True)
    window: Float[Array, ""] = eqx.field(default=10.0, converter=_window)

    def _next(self, k, s, current, previous):
        return ((2 * k + 1) * s * current - k * previous) / (k + 1)


class Chebyshev(_WindowPolynomial):
    """Chebyshev polynomials `T_i(s)`, `s = 2 t / window - 1`, i = 0..order; bounded by 1."""

    order: int = eqx.field(static=True)
    window: Float[Array, ""] = eqx.field(default=10.0, converter=_window)

    def _next(self, k, s, current, previous):
        return 2 * s * current - previous


class Fourier(AbstractBasis):
    """`1, cos(w t), sin(w t), ..., cos(H w t), sin(H w t)`, `w = 2 pi / period`; size 2H+1."""

    harmonics: int = eqx.field(static=True)
    period: Float[Array, ""]

    def __init__(self, harmonics: int, period=10.0):
        check_int("harmonics", harmonics, minimum=0)
        check_positive("period", period)
        self.harmonics = harmonics
        self.period = _as_float(period)

    @property
    def size(self):
        return 2 * self.harmonics + 1

    def __call__(self, t, x):
        angle = 2 * jnp.pi * jnp.asarray(t, x.dtype) / self.period
        k = jnp.arange(1, self.harmonics + 1, dtype=x.dtype)
        waves = jnp.stack([jnp.cos(k * angle), jnp.sin(k * angle)], axis=-1).reshape(-1)
        return jnp.concatenate([jnp.ones(1, x.dtype), waves])


class GaussianBumps(AbstractBasis):
    """`exp(-((t - c_i) / width)^2 / 2)` for centres `c_i`: local in time, bounded by 1."""

    centers: Float[Array, " size"]
    width: Float[Array, ""]

    def __init__(self, centers, width):
        check_finite("centers", centers)
        check_positive("width", width)
        self.centers = jnp.atleast_1d(_as_float(centers))
        if self.centers.ndim != 1:
            raise ValueError(f"centers must be a 1-d array, got shape {self.centers.shape}")
        self.width = _as_float(width)

    @classmethod
    def on_window(cls, count: int, window=10.0) -> GaussianBumps:
        """`count` bumps spread evenly over `[0, window]`, each as wide as their spacing."""
        check_int("count", count, minimum=1)
        check_positive("window", window)
        spacing = window / max(count - 1, 1)
        return cls(jnp.linspace(0.0, window, count), spacing)

    @property
    def size(self):
        return self.centers.shape[0]

    def __call__(self, t, x):
        z = (jnp.asarray(t, x.dtype) - self.centers) / self.width
        return jnp.exp(-0.5 * z**2)


BASIS_NAMES = _defaults.BASIS_NAMES  # make_basis's names


def make_basis(name: str, order: int, window=10.0) -> AbstractBasis:
    """A basis by name, sized by one integer `order` (what the CLI's `--basis`/`--order` take).

    `polynomial`, `legendre`, `chebyshev`: degree `order` (`order + 1` functions);
    `fourier`: `order` harmonics of period `2 window` (`2 order + 1` functions; twice the
    window so that the series need not be periodic over it); `bumps`: `order + 1`
    Gaussian bumps over `[0, window]`.
    """
    check_int("order", order, minimum=0)
    if name == "polynomial":
        return Polynomial(order)
    if name == "legendre":
        return Legendre(order, window)
    if name == "chebyshev":
        return Chebyshev(order, window)
    if name == "fourier":
        return Fourier(order, 2 * window)
    if name == "bumps":
        return GaussianBumps.on_window(order + 1, window)
    raise ValueError(f"basis must be one of {', '.join(BASIS_NAMES)}; got {name!r}")
