"""What a Monte-Carlo member is drawn from: its initial state and, optionally, its plant.

A sampler maps `(key, index) -> x0` for one member, where `key` is the member's own key
(`fold_in(root_key, index)`) and `index` its global index. Drawing per member, never per
batch, is what makes a study independent of chunk size and device count. Random samplers
use the key; the grid and user arrays use the index.

A perturbation maps `(key, system) -> system`: a random disturbance `xi` (eq. 1) or a
scaled plant parameter (the ball's radius). Both only ever see one member at a time, so
under `vmap` they give a batch of plants.

A *batch source* (`box_batches`) is what tuning draws from: `key -> x0s`, a whole batch
from one key, a fresh one each step if asked.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check_finite, check_int, check_nonnegative, concrete
from .disturbances import Sinusoid, add_disturbance, with_bias
from .systems import AbstractSystem

__all__ = [
    "AbstractPerturbation",
    "AbstractSampler",
    "Box",
    "Gaussian",
    "Grid",
    "InitialStates",
    "RandomBias",
    "RandomSinusoid",
    "ScaleParameter",
    "box_batches",
    "default_box",
    "initial_states",
    "member_keys",
]


def _as_float(value) -> Array:
    return jnp.asarray(value, dtype=jnp.result_type(float))


def default_box(system: AbstractSystem) -> tuple[np.ndarray, np.ndarray]:
    """`(low, high)` of the plant's default initial-state box (its `default_box()`)."""
    low, high = (np.asarray(bound, dtype=float) for bound in system.default_box())
    _check_box(low, high)
    return low, high


def _check_box(low, high) -> None:
    if low.shape != high.shape or low.ndim != 1:
        raise ValueError(f"low and high must be 1-d arrays of one shape, got shapes {low.shape} and {high.shape}")
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low <= high)):
        raise ValueError(f"need finite low <= high in every state, got low {low.tolist()}, high {high.tolist()}")


def _check_state_dim(name: str, size: int, system: AbstractSystem) -> None:
    if size != system.state_dim:
        raise ValueError(
            f"{name} draws states of size {size}, but {type(system).__name__} has {system.state_dim} "
            f"({', '.join(system.state_names)})"
        )


class AbstractSampler(eqx.Module):
    """Initial states: `sampler(key, index) -> x0` for the member with global `index`."""

    @abc.abstractmethod
    def __call__(self, key, index) -> Float[Array, " m"]:
        """The initial state of member `index`, drawn with its own `key`."""

    @abc.abstractmethod
    def check(self, system: AbstractSystem) -> None:
        """Raise `ValueError` if the states drawn do not fit `system`."""

    @property
    @abc.abstractmethod
    def size(self) -> int | None:
        """How many distinct members there are (`None`: as many as asked for)."""


class Box(AbstractSampler):
    """Uniform on the box `low <= x0 <= high` (the default; see `default_box`)."""

    low: Float[Array, " m"]
    high: Float[Array, " m"]

    def __init__(self, low, high):
        _check_box(np.asarray(low, dtype=float), np.asarray(high, dtype=float))
        self.low, self.high = _as_float(low), _as_float(high)

    @classmethod
    def default(cls, system: AbstractSystem) -> Box:
        return cls(*default_box(system))

    @property
    def size(self):
        return None

    def check(self, system):
        _check_state_dim("Box", self.low.shape[0], system)

    def __call__(self, key, index):
        dtype = jnp.result_type(float)
        return jax.random.uniform(key, self.low.shape, dtype, self.low.astype(dtype), self.high.astype(dtype))


class Gaussian(AbstractSampler):
    """`x0 ~ N(mean, diag(std^2))`, independent per state."""

    mean: Float[Array, " m"]
    std: Float[Array, "*m"]

    def __init__(self, mean, std):
        check_finite("mean", mean)
        check_nonnegative("std", std)
        if np.ndim(mean) != 1:
            raise ValueError(f"mean must be a 1-d array (one value per state), got shape {np.shape(mean)}")
        if np.shape(std) not in ((), np.shape(mean)):
            raise ValueError(f"std must be a scalar or of mean's shape {np.shape(mean)}, got shape {np.shape(std)}")
        self.mean, self.std = _as_float(mean), _as_float(std)

    @property
    def size(self):
        return None

    def check(self, system):
        _check_state_dim("Gaussian", self.mean.shape[0], system)

    def __call__(self, key, index):
        dtype = jnp.result_type(float)
        return self.mean.astype(dtype) + self.std.astype(dtype) * jax.random.normal(key, self.mean.shape, dtype)


def _check_states(states, m: int) -> tuple[int, int]:
    states = tuple(states)
    if (
        len(states) != 2
        or len(set(states)) != 2
        or not all(isinstance(s, (int, np.integer)) and 0 <= s < m for s in states)
    ):
        raise ValueError(f"states must be two different state indices in [0, {m}), got {states!r}")
    return states


class Grid(AbstractSampler):
    """A regular `shape[0] x shape[1]` grid over two states, the others held at `fixed`
    (for region-of-attraction maps). Member `index` sits at row `index // shape[1]`
    (state `states[0]`) and column `index % shape[1]` (state `states[1]`)."""

    fixed: Float[Array, " m"]
    low: Float[Array, " 2"]
    high: Float[Array, " 2"]
    states: tuple[int, int] = eqx.field(static=True)
    shape: tuple[int, int] = eqx.field(static=True)

    def __init__(self, fixed, low, high, *, states=(0, 1), shape=(41, 41)):
        check_finite("fixed", fixed)
        if np.ndim(fixed) != 1:
            raise ValueError(f"fixed must be a full 1-d state, got shape {np.shape(fixed)}")
        states = _check_states(states, np.shape(fixed)[0])
        shape = tuple(shape)
        if len(shape) != 2:
            raise ValueError(f"shape must be (rows, columns), got {shape!r}")
        for count in shape:
            check_int("shape", count, minimum=1)
        _check_box(np.asarray(low, dtype=float), np.asarray(high, dtype=float))
        if np.shape(low) != (2,):
            raise ValueError(f"low and high take one value for each of the two states, got shape {np.shape(low)}")
        self.fixed, self.low, self.high = _as_float(fixed), _as_float(low), _as_float(high)
        self.states = (int(states[0]), int(states[1]))
        self.shape = (int(shape[0]), int(shape[1]))

    @classmethod
    def default(cls, system: AbstractSystem, fixed, *, states=(0, 1), shape=(41, 41)) -> Grid:
        """The grid over `states` spanning `default_box(system)`."""
        low, high = default_box(system)
        states = _check_states(states, system.state_dim)
        return cls(fixed, low[list(states)], high[list(states)], states=states, shape=shape)

    @property
    def size(self):
        return self.shape[0] * self.shape[1]

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """The grid's coordinates along `states[0]` and `states[1]`."""
        low, high = np.asarray(self.low), np.asarray(self.high)
        return np.linspace(low[0], high[0], self.shape[0]), np.linspace(low[1], high[1], self.shape[1])

    def check(self, system):
        _check_state_dim("Grid", self.fixed.shape[0], system)

    def __call__(self, key, index):
        dtype = jnp.result_type(float)
        row, column = jnp.divmod(index, self.shape[1])
        spacing = (self.high - self.low).astype(dtype) / jnp.maximum(jnp.asarray(self.shape, dtype) - 1, 1)
        values = self.low.astype(dtype) + spacing * jnp.stack([row, column]).astype(dtype)
        return self.fixed.astype(dtype).at[jnp.asarray(self.states)].set(values)


class InitialStates(AbstractSampler):
    """User-supplied initial states: member `index` starts at `x0s[index]`."""

    x0s: Float[Array, "count m"]

    def __init__(self, x0s):
        check_finite("x0s", x0s)
        if np.ndim(x0s) != 2 or np.shape(x0s)[0] < 1:
            raise ValueError(f"x0s must have shape (count, state_dim), got shape {np.shape(x0s)}")
        self.x0s = _as_float(x0s)

    @property
    def size(self):
        return self.x0s.shape[0]

    def check(self, system):
        _check_state_dim("InitialStates", self.x0s.shape[1], system)

    def __call__(self, key, index):
        return self.x0s[index].astype(jnp.result_type(float))


class AbstractPerturbation(eqx.Module):
    """A random change to one member's plant: `perturbation(key, system) -> system`.

    `parameters(key, system)` gives the numbers drawn with `key` (what a Monte-Carlo
    study's table lists per member); `__call__` draws through it, so the two agree.
    When `per_state` is true, each parameter is a vector with one entry per state.
    """

    per_state: ClassVar[bool] = False

    @abc.abstractmethod
    def parameters(self, key, system: AbstractSystem) -> dict[str, Array]:
        """`{name: value}`: what `__call__` draws with `key` for `system`."""

    @abc.abstractmethod
    def __call__(self, key, system: AbstractSystem) -> AbstractSystem:
        """`system`, perturbed with `key`."""

    @abc.abstractmethod
    def check(self, system: AbstractSystem) -> None:
        """Raise `ValueError` if this perturbation does not fit `system`."""


def _bound(name: str, value, system: AbstractSystem) -> None:
    check_nonnegative(name, value)
    if np.shape(value) not in ((), (system.state_dim,)):
        raise ValueError(f"{name} must be a scalar or of shape ({system.state_dim},), got shape {np.shape(value)}")


class RandomBias(AbstractPerturbation):
    """A constant disturbance `xi = b`, `b_j` uniform in `[-bound_j, bound_j]` (so `|xi_j| <= bound_j`)."""

    per_state: ClassVar[bool] = True
    bound: Float[Array, "*m"]

    def __init__(self, bound):
        check_nonnegative("bound", bound)
        self.bound = _as_float(bound)

    def check(self, system):
        _bound("bound", self.bound, system)

    def parameters(self, key, system):
        dtype = jnp.result_type(float)
        bound = jnp.broadcast_to(self.bound.astype(dtype), (system.state_dim,))
        return {"bias": jax.random.uniform(key, bound.shape, dtype, -bound, bound)}

    def __call__(self, key, system):
        return with_bias(system, self.parameters(key, system)["bias"])


class RandomSinusoid(AbstractPerturbation):
    """`xi_j = amplitude_j sin(2 pi frequency_j t + phase_j)`, `phase_j` uniform in `[0, 2 pi)`."""

    per_state: ClassVar[bool] = True
    amplitude: Float[Array, "*m"]
    frequency: Float[Array, "*m"]

    def __init__(self, amplitude, frequency=1.0):
        check_nonnegative("amplitude", amplitude)
        check_nonnegative("frequency", frequency)
        self.amplitude, self.frequency = _as_float(amplitude), _as_float(frequency)

    def check(self, system):
        _bound("amplitude", self.amplitude, system)
        _bound("frequency", self.frequency, system)

    def parameters(self, key, system):
        dtype = jnp.result_type(float)
        return {"phase": jax.random.uniform(key, (system.state_dim,), dtype, 0.0, 2 * jnp.pi)}

    def __call__(self, key, system):
        return add_disturbance(system, Sinusoid(self.amplitude, self.frequency, self.parameters(key, system)["phase"]))


class ScaleParameter(AbstractPerturbation):
    """Scale the plant's array field `name` by a factor uniform in `[1 - spread, 1 + spread]`
    (`ScaleParameter("radius", 0.1)`: the ball's radius +-10%)."""

    spread: Float[Array, ""]
    name: str = eqx.field(static=True)

    def __init__(self, name: str, spread=0.1):
        if not isinstance(name, str):
            raise TypeError(f"name must be the name of a plant parameter (e.g. 'radius'), got {name!r}")
        check_nonnegative("spread", spread)
        if np.ndim(spread) != 0 or not concrete(spread) < 1:
            raise ValueError(f"spread must be a scalar in [0, 1), got {spread!r}")
        self.name = name
        self.spread = _as_float(spread)

    def check(self, system):
        if not isinstance(getattr(system, self.name, None), jax.Array):
            raise ValueError(f"{type(system).__name__} has no array parameter {self.name!r} to perturb")

    def parameters(self, key, system):
        value = getattr(system, self.name)
        spread = self.spread.astype(value.dtype)
        return {f"scale_{self.name}": jax.random.uniform(key, value.shape, value.dtype, 1 - spread, 1 + spread)}

    def __call__(self, key, system):
        factor = self.parameters(key, system)[f"scale_{self.name}"]
        return eqx.tree_at(lambda s: getattr(s, self.name), system, getattr(system, self.name) * factor)


def member_keys(key, index):
    """`(state key, plant key)` of study member `index`: both from `fold_in(key, index)`, so
    that what a member draws depends on the study's key and its index alone."""
    return jax.random.split(jax.random.fold_in(key, index))


def noise_key(key, index):
    """The key of study member `index`'s Brownian path (`fatjax.ProcessNoise`): from
    `fold_in(key, index)` like `member_keys`, by another derivation (`fold_in`, not
    `split`), so that adding noise to a study leaves every member's `x0` and plant as
    they were."""
    return jax.random.fold_in(jax.random.fold_in(key, index), 0)


def initial_states(sampler: AbstractSampler, key, n: int):
    """The initial states of members `0..n-1` exactly as `fatjax.montecarlo(system,
    controller, sampler, key=key)` draws them (`member_keys`), shape `(n, m)`: to run the
    same members elsewhere (a baseline, a benchmark)."""
    if not isinstance(sampler, AbstractSampler):
        raise TypeError(f"sampler must be a fatjax sampler (Box, Gaussian, Grid, InitialStates), got {sampler!r}")
    check_int("n", n, minimum=1)
    indices = jnp.arange(n, dtype=jnp.result_type(int))
    return jax.jit(jax.vmap(lambda i: sampler(member_keys(key, i)[0], i)))(indices)


def box_batches(low, high, size: int, bias: float = 0.0):
    """A batch source for `fatjax.tune.tune`: `key -> x0s`, `size` initial states drawn
    uniformly from the box `[low, high]`; with `bias > 0`, `key -> (x0s, biases)`, each
    member also getting a constant disturbance drawn uniformly from `[-bias, bias]^m`
    (added to the plant's own, as `RandomBias` adds it in a study)."""
    low, high = (np.asarray(v, dtype=float) for v in (low, high))
    if low.ndim != 1 or low.shape != high.shape or not np.all(low <= high):
        raise ValueError(
            f"low and high must be 1-d, of one shape, with low <= high; got {low.tolist()} and {high.tolist()}"
        )
    check_int("size", size, minimum=1)
    check_nonnegative("bias", bias)

    def sample(key):
        dtype = jnp.result_type(float)
        state_key, bias_key = jax.random.split(key)
        x0s = jax.random.uniform(state_key, (size,) + low.shape, dtype, low, high)
        if bias == 0:
            return x0s
        return x0s, jax.random.uniform(bias_key, x0s.shape, dtype, -bias, bias)

    return sample
