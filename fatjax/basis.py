"""Basis functions `psi(t, x) -> (size,)` that approximate the mismatch `d` (eqs. 7-8).

The paper uses `psi_i = t^i` (eq. 19). Monomials grow like `t^N` and are badly
conditioned over long horizons, so better-conditioned families sit beside them:
Legendre and Chebyshev polynomials on a time window, a Fourier series, and Gaussian
bumps in time. Structure (order, number of functions) is static; windows, periods and
centres are arrays, so changing them never recompiles.

The paper's approximation is `d ~ sum_i d_i psi_i(x, t)`: a basis may use the state.
`StateProduct` multiplies a time basis by chosen states (`x_j psi_k(t)`), `StateFourier`
is `x_j cos(w t), x_j sin(w t)` with a tunable frequency, `Radial` are Gaussian bumps in
the state with tunable centres, and `Custom` takes any function `psi(t, x)`. The update
law `dhat_i' = Gamma x psi_i(x, t)` is unchanged; but the paper's Lyapunov argument bounds
the estimates assuming a bounded `psi`, and `x_j psi_k` is bounded only while the state
is: a loop that drives the state away can then drive the estimates away with it, which a
study reports as the failures (non-finite or out of steps) they are. `Radial` is bounded.

A basis declares what `fatjax.tune` may move in it as a class-level `tunables` table
(like a gain's); `basis_tunables()` gives a controller's entries for them.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _defaults
from ._checks import check_finite, check_int, check_positive
from .constraints import Positive, Real, Tunable

__all__ = [
    "AbstractBasis",
    "BASIS_NAMES",
    "Chebyshev",
    "Custom",
    "Fourier",
    "GaussianBumps",
    "Legendre",
    "Polynomial",
    "Radial",
    "StateFourier",
    "StateProduct",
    "basis_tunables",
    "make_basis",
]


class AbstractBasis(eqx.Module):
    """Scalar basis functions `psi_i(x, t)`, i = 0..size-1, evaluated together.

    `tunables`: the parameters `fatjax.tune` may move, name -> `Tunable(get, constraint,
    shape)` with `get` taking the basis.
    """

    tunables: ClassVar[Mapping[str, Tunable]] = {}

    def check(self, state_dim: int) -> None:
        """Raise `ValueError` if the basis does not fit a plant of `state_dim` states (a
        time-only basis fits any)."""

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

    tunables: ClassVar[Mapping[str, Tunable]] = {"period": Tunable(lambda b: b.period, Positive(), "scalar")}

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


class StateProduct(AbstractBasis):
    """A time basis and its products with chosen states: `psi = (b(t), x_j b(t) for j in
    states)`, size `b.size * (1 + len(states))`. With `b = Polynomial(N)` the first
    `N + 1` functions are the paper's (eq. 19); the rest feed the state into the estimate."""

    basis: AbstractBasis
    states: tuple[int, ...] = eqx.field(static=True)

    def __init__(self, basis: AbstractBasis, states):
        if not isinstance(basis, AbstractBasis):
            raise TypeError(f"basis must be a fatjax basis (e.g. Polynomial(2)), got {basis!r}")
        states = tuple(int(j) for j in states)
        if not states or min(states) < 0 or len(set(states)) != len(states):
            raise ValueError(f"states must name distinct state indices >= 0, got {states}")
        self.basis, self.states = basis, states

    @property
    def size(self):
        return self.basis.size * (1 + len(self.states))

    def check(self, state_dim: int) -> None:
        """Raise `ValueError` if a state index is past the plant's."""
        if max(self.states) >= state_dim:
            raise ValueError(f"states {self.states} name a state past the plant's {state_dim}")

    def __call__(self, t, x):
        b = self.basis(t, x)
        return jnp.concatenate([b, *(x[j] * b for j in self.states)])


class StateFourier(AbstractBasis):
    """`1, x_j cos(w t), x_j sin(w t)` for each `j` in `states`, `w = 2 pi / period`:
    the state fed back through a time-varying excitation (the turn a time-only basis
    cannot give the unicycle), `period` tunable. Size `1 + 2 len(states)`."""

    period: Float[Array, ""]
    states: tuple[int, ...] = eqx.field(static=True)

    tunables: ClassVar[Mapping[str, Tunable]] = {"period": Tunable(lambda b: b.period, Positive(), "scalar")}

    def __init__(self, states, period=10.0):
        states = tuple(int(j) for j in states)
        if not states or min(states) < 0 or len(set(states)) != len(states):
            raise ValueError(f"states must name distinct state indices >= 0, got {states}")
        check_positive("period", period)
        self.states, self.period = states, _as_float(period)

    @property
    def size(self):
        return 1 + 2 * len(self.states)

    def check(self, state_dim: int) -> None:
        """Raise `ValueError` if a state index is past the plant's."""
        if max(self.states) >= state_dim:
            raise ValueError(f"states {self.states} name a state past the plant's {state_dim}")

    def __call__(self, t, x):
        angle = 2 * jnp.pi * jnp.asarray(t, x.dtype) / self.period
        chosen = x[jnp.asarray(self.states)]
        return jnp.concatenate([jnp.ones(1, x.dtype), chosen * jnp.cos(angle), chosen * jnp.sin(angle)])


class Radial(AbstractBasis):
    """Gaussian bumps in the state, `exp(-|x - c_k|^2 / (2 radius^2))` for centres `c_k`
    (shape `(K, m)`), and a constant: bounded by 1, as the paper's argument wants; the
    centres and `radius` tunable."""

    centers: Float[Array, "count m"]
    radius: Float[Array, ""]

    tunables: ClassVar[Mapping[str, Tunable]] = {
        "centers": Tunable(lambda b: b.centers, Real(), "own"),
        "radius": Tunable(lambda b: b.radius, Positive(), "scalar"),
    }

    def __init__(self, centers, radius=1.0):
        check_finite("centers", centers)
        check_positive("radius", radius)
        self.centers = _as_float(centers)
        if self.centers.ndim != 2:
            raise ValueError(f"centers must have shape (count, m), got {self.centers.shape}")
        self.radius = _as_float(radius)

    @classmethod
    def on_box(cls, low, high, per_state: int = 2) -> Radial:
        """Centres on a grid of `per_state` points a state over the box `[low, high]`,
        `radius` the grid's spacing (its smallest)."""
        check_int("per_state", per_state, minimum=1)
        low, high = jnp.asarray(low, float), jnp.asarray(high, float)
        axes = [jnp.linspace(a, b, per_state) for a, b in zip(low, high)]
        grid = jnp.stack([axis.reshape(-1) for axis in jnp.meshgrid(*axes, indexing="ij")], axis=-1)
        spacing = jnp.min(jnp.where(high > low, (high - low) / max(per_state - 1, 1), jnp.inf))
        return cls(grid, jnp.where(jnp.isfinite(spacing), spacing, 1.0))

    @property
    def size(self):
        return 1 + self.centers.shape[0]

    def check(self, state_dim: int) -> None:
        """Raise `ValueError` if the centres are not points of the plant's state."""
        if self.centers.shape[1] != state_dim:
            raise ValueError(f"centers have {self.centers.shape[1]} coordinates, the plant's state {state_dim}")

    def __call__(self, t, x):
        squared = jnp.sum((x - self.centers.astype(x.dtype)) ** 2, axis=-1)
        bumps = jnp.exp(-0.5 * squared / self.radius.astype(x.dtype) ** 2)
        return jnp.concatenate([jnp.ones(1, x.dtype), bumps])


class Custom(AbstractBasis):
    """Any `psi(t, x) -> (size,)` of your own (a pure JAX function): `Custom(fn, size)`.
    Its parameters, if it has any, are the function's business: close over arrays."""

    fn: Callable = eqx.field(static=True)
    count: int = eqx.field(static=True)

    def __init__(self, fn: Callable, size: int):
        if not callable(fn):
            raise TypeError(f"fn must be a function psi(t, x) -> (size,), got {fn!r}")
        check_int("size", size, minimum=1)
        self.fn, self.count = fn, size

    @property
    def size(self):
        return self.count

    def __call__(self, t, x):
        return jnp.asarray(self.fn(t, x), x.dtype).reshape(self.count)


def _through_basis(get):
    return lambda controller: get(controller.basis)


def basis_tunables(*classes: type[AbstractBasis]) -> dict[str, Tunable]:
    """The `tunables` entries of a controller with a `basis` field: those of each basis
    class in `classes` (default every basis class here that has any), reached through the
    controller and marked with their class (tunable only while the basis is one)."""
    classes = classes or (Fourier, StateFourier, Radial)
    owners: dict[str, list] = {}
    for cls in classes:
        for name, entry in cls.tunables.items():
            owners.setdefault(name, []).append((cls, entry))
    # A name several classes share (a period) reads the same field in each: one entry, and
    # it applies while the basis is any of them.
    return {
        name: Tunable(
            _through_basis(entries[0][1].get),
            entries[0][1].constraint,
            entries[0][1].shape,
            part=("basis", tuple(cls for cls, _ in entries)),
        )
        for name, entries in owners.items()
    }


BASIS_NAMES = _defaults.BASIS_NAMES  # make_basis's names


def make_basis(name: str, order: int, window=10.0, system=None) -> AbstractBasis:
    """A basis by name, sized by one integer `order` (what the CLI's `--basis`/`--order` take).

    `polynomial`, `legendre`, `chebyshev`: degree `order` (`order + 1` functions);
    `fourier`: `order` harmonics of period `2 window` (`2 order + 1` functions; twice the
    window so that the series need not be periodic over it); `bumps`: `order + 1`
    Gaussian bumps over `[0, window]`. The state bases need the plant (`system`):
    `state-polynomial`, the polynomial times every state (`StateProduct`); `state-fourier`,
    every state times one harmonic of period `window` (`StateFourier`); `radial`, bumps on a
    grid of `order + 1` points a state over the plant's default box (`Radial.on_box`).
    """
    check_int("order", order, minimum=0)
    if name in ("state-polynomial", "state-fourier", "radial"):
        if system is None:
            raise ValueError(f"basis {name!r} uses the state: make_basis needs the plant (system=)")
        states = range(system.state_dim)
        if name == "state-polynomial":
            return StateProduct(Polynomial(order), states)
        if name == "state-fourier":
            return StateFourier(states, window)
        return Radial.on_box(*system.default_box(), per_state=order + 1)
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
