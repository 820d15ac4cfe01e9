"""How a tunable parameter is constrained, and where it lives in its controller.

A controller class (and a gain or basis class) declares the parameters `fatjax.tune` may
move as a class-level table `tunables`: name -> `Tunable(get, constraint, shape)`. The
constraint maps the parameter to an unconstrained value that an optimiser can move
freely, and back, so that no step can leave the set the parameter must stay in:

- `Positive()`: `log` (`k`, `gamma`, `width`, the baselines' gains);
- `NonNegative()`: `log` of the entries that start positive; entries that start at
  exactly 0 are structural zeros (as in the paper's `K`) and stay 0;
- `Real()`: as it is (`rate`, `dhat0`);
- `SPD()`: a Cholesky factor with a log-diagonal, so it stays symmetric positive
  definite (`W`).

A controller of your own joins tuning by such a table (the extending guide, "a
controller"), e.g. `tunables: ClassVar = {"k": Tunable(lambda c: c.k, Positive())}`.
Whatever the unconstrained values, the constrained ones stay in their set:

```python
from fatjax.constraints import SPD, Positive
gains = jnp.array([0.5, 2.0])
theta = Positive().unconstrain(gains)  # log
assert jnp.allclose(Positive().constrain(theta, gains), gains)
weight = SPD().constrain(jnp.array([[-3.0, 0.0], [4.0, 2.0]]), None)  # any lower triangle
assert jnp.allclose(weight, weight.T) and jnp.all(jnp.linalg.eigvalsh(weight) > 0)
```

The same constraint checks a parameter file's values before `fatjax.tune.load_params` puts
them in (`problem`). This module knows nothing of the optimiser; `fatjax.tune` reads the
tables.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["SPD", "AbstractConstraint", "NonNegative", "Positive", "Real", "Tunable"]


class AbstractConstraint:
    """A constrained set and a smooth bijection onto it from an unconstrained space:
    `constrain(unconstrain(value), start) == value`. A subclass overrides the maps (the
    identity here) and says what its set is: `bound`, the words after "must be finite" in
    a loaded value's error (e.g. `" and > 0"`), and which values it admits."""

    bound: str = ""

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
    """Any finite value, tuned as it is (the identity)."""


class Positive(AbstractConstraint):
    """Entries `> 0`, tuned through `log` (a step changes them by a factor, never past 0)."""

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
    """A symmetric positive definite matrix, tuned through its Cholesky factor with the
    diagonal's log (any unconstrained lower triangle gives one); `None` fields start at `I`."""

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
    """One entry of a `tunables` table: where a parameter is and how it is tuned.

    - `get`: owner -> the field (`None` where it defaults, e.g. `W`), the path
      `eqx.tree_at` puts tuned values back along.
    - `constraint`: its `AbstractConstraint`.
    - `shape`: the shape it is tuned and saved in: `"state"` one per state `(m,)` (a scalar
      field is broadcast), `"scalar"` `()`, `"matrix"` `(m, m)`, `"table"` `(N + 1, m)`
      (`dhat0`), `"own"` the field's own shape (a basis's centres).
    - `part`: for a controller's entry taken from one of its parts (its gain, its basis),
      the part's attribute and the class it must be for the entry to apply, e.g.
      `("gain", ExponentialGain)`; `None` for the controller's own fields.
    """

    get: Callable
    constraint: AbstractConstraint
    shape: str = "state"
    part: tuple[str, type | tuple[type, ...]] | None = None
