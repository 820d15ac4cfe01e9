"""How a tunable parameter is constrained, and where it lives in its controller.

A controller class (and a gain class) declares the parameters `fatjax.tune` may move as
a class-level table `tunables`: name -> `Tunable(get, constraint, shape)`. The
constraint maps the parameter to an unconstrained value that an optimiser can move
freely, and back:

- `Positive()`: `log` (`k`, `gamma`, `width`, the baselines' gains);
- `NonNegative()`: `log` of the entries that start positive; entries that start at
  exactly 0 are structural zeros (as in the paper's `K`) and stay 0;
- `Real()`: as it is (`rate`, `dhat0`);
- `SPD()`: a Cholesky factor with a log-diagonal, so it stays symmetric positive
  definite (`W`).

This module knows nothing of the optimiser; `fatjax.tune` reads the tables.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["SPD", "AbstractConstraint", "NonNegative", "Positive", "Real", "Tunable"]


class AbstractConstraint:
    """A constrained set and a smooth bijection (onto it) from an unconstrained space."""

    bound: str = ""  # what a loaded value must also be, after "finite"

    def unconstrain(self, value: jax.Array) -> jax.Array:
        """The unconstrained value that `constrain` maps back to `value`."""
        return value

    def constrain(self, theta: jax.Array, start: jax.Array) -> jax.Array:
        """The constrained value of `theta`; `start` is the value tuning began from."""
        return theta

    def default(self, shape: tuple[int, ...], dtype) -> jax.Array:
        """The value of a field left at `None`."""
        return jnp.zeros(shape, dtype)

    def check_start(self, name: str, value: np.ndarray) -> None:
        """Raise `ValueError` if tuning cannot start from `value`."""

    def problem(self, value: np.ndarray) -> str | None:
        """Why a loaded `value` is not in the set (`None` if it is)."""
        if not np.all(np.isfinite(value)) or not self._admits(value):
            return f"must be finite{self.bound}, got {value.tolist()}"
        return None

    def _admits(self, value: np.ndarray) -> bool:
        return True

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    def __eq__(self, other) -> bool:
        return type(self) is type(other)

    def __hash__(self) -> int:
        return hash(type(self))


class Real(AbstractConstraint):
    """Any finite value: the identity."""


class Positive(AbstractConstraint):
    """Entries `> 0`, through `log`."""

    bound = " and > 0"

    def unconstrain(self, value):
        return jnp.log(value)

    def constrain(self, theta, start):
        return jnp.exp(theta)

    def _admits(self, value):
        return bool(np.all(value > 0))


class NonNegative(AbstractConstraint):
    """Entries `>= 0`: those that start positive through `log`, those that start at
    exactly 0 kept at 0 (structural zeros; start them small and positive to tune them)."""

    bound = " and >= 0"

    def unconstrain(self, value):
        # Zeros get log 1 = 0, and `constrain` masks them.
        return jnp.log(jnp.where(value > 0, value, jnp.ones_like(value)))

    def constrain(self, theta, start):
        return jnp.where(start > 0, jnp.exp(theta), jnp.zeros_like(theta))

    def check_start(self, name, value):
        if not np.any(np.asarray(value) > 0):
            raise ValueError(
                f"{name!r} is 0 in every state, and zeros stay zero when tuned; give it a small positive start"
            )

    def _admits(self, value):
        return bool(np.all(value >= 0))


class SPD(AbstractConstraint):
    """A symmetric positive definite matrix, through a Cholesky factor with a log-diagonal."""

    def unconstrain(self, value):
        factor = jnp.linalg.cholesky(value)
        return jnp.tril(factor, -1) + jnp.diag(jnp.log(jnp.diag(factor)))

    def constrain(self, theta, start):
        factor = jnp.tril(theta, -1) + jnp.diag(jnp.exp(jnp.diag(theta)))
        return factor @ factor.T

    def default(self, shape, dtype):
        return jnp.eye(shape[0], dtype=dtype)

    def problem(self, value):
        if not np.all(np.isfinite(value)):
            return f"must be finite, got {value.tolist()}"
        if not np.allclose(value, value.T) or np.any(np.linalg.eigvalsh(value) <= 0):
            return "must be symmetric positive definite"
        return None


class Tunable(NamedTuple):
    """One entry of a `tunables` table."""

    get: Callable  # owner -> the field (None where it defaults)
    constraint: AbstractConstraint
    # tuned as: "state" one per state (m,); "scalar" (); "matrix" (m, m); "table" (N + 1, m);
    # "own" the field's own shape (a basis's centres)
    shape: str = "state"
    # for a controller's entry taken from one of its parts (its gain, its basis): the part's
    # attribute and the class it must be for the entry to apply, e.g. ("gain", ExponentialGain)
    part: tuple[str, type | tuple[type, ...]] | None = None
