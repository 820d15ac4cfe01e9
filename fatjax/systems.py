"""What a control-affine plant `xdot = G(x) u + xi(t, x)` is (the paper's eq. 1).

A system knows its input matrix `G(x)` (m x n, m > n), its names and units, and an
optional bounded disturbance `xi(t, x)`. It also gives the weighted pseudoinverse
`G* = (G^T W G)^-1 G^T W` (eq. 3) and the projection `P = G G*` that the restructured
plant (eqs. 4-6) moves along. Plants with closed forms for `W = I` give them through
`closed_form_pseudoinverse` / `closed_form_projector`, because the generic ones are slower
or singular; the others return `None`. The plants themselves are in `fatjax/_plants.py`;
`ControlAffine` makes one from a function `G(x)`.

Each plant class is final (equinox's abstract/final pattern): `AbstractSystem`'s concrete
methods are never overridden, and its abstract ones are implemented once per plant. Names
and units are class variables where they are fixed (`Unicycle.state_units`), so a
constructor cannot change them; `ControlAffine` and `ChainedForm(n)` set them per instance.

Systems know nothing of controllers.
"""

from __future__ import annotations

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["AbstractSystem", "ControlAffine", "weighted_pseudoinverse", "wrap_angle", "wrap_angles"]


def _wrapped(angle, xp):
    """The wrap's arithmetic in the array module `xp`: `jax.numpy` in a model, `numpy` on
    host arrays (`fatjax.statistics.final_error`). Both take the remainder the same way
    (C's `fmod`, then the divisor's sign), so the two give the same bits."""
    inside = (angle >= -xp.pi) & (angle < xp.pi)
    return xp.where(inside, angle, xp.mod(angle + xp.pi, 2 * xp.pi) - xp.pi)


@jax.custom_jvp
def wrap_angle(angle):
    """`angle` wrapped into `[-pi, pi)`; angles already there are returned exactly."""
    return _wrapped(angle, jnp)


@wrap_angle.defjvp
def _wrap_angle_jvp(primals, tangents):
    # The wrap moves an angle by whole turns, so its derivative is 1 wherever it has one
    # (what differentiating the branches gives too). Said directly, reverse mode keeps
    # none of the branches' masks: the tuning cost wraps the heading at every stage, and
    # the masks would be kernels of their own in the unicycle's backward step.
    (angle,), (tangent,) = primals, tangents
    return wrap_angle(angle), tangent


def wrap_angles(x: Float[Array, "... m"], state_units: tuple[str, ...]) -> Float[Array, "... m"]:
    """`x` with every state whose unit is `rad` wrapped into `[-pi, pi)`."""
    angular = np.array([unit == "rad" for unit in state_units])
    return jnp.where(angular, wrap_angle(x), x) if angular.any() else jnp.asarray(x)


def weighted_pseudoinverse(G: Float[Array, "m n"], weight: Float[Array, "m m"] | None = None) -> Float[Array, "n m"]:
    """`G* = (G^T W G)^-1 G^T W` (eq. 3), by a Cholesky solve, never an explicit inverse.

    `weight=None` means `W = I`. `G^T W G` is symmetric positive definite whenever `G`
    has full column rank and `W` is SPD, which is what makes Cholesky the right factor.
    """
    GtW = G.T if weight is None else G.T @ weight
    return _cholesky_solve(GtW @ G, GtW)


def _cholesky_solve(A: Float[Array, "n n"], B: Float[Array, "n k"]) -> Float[Array, "n k"]:
    """`A^-1 B` for SPD `A`, the factor and both substitutions written out entry by entry.

    `n` is a plant's number of inputs (2 across the zoo), so this is a few dozen scalar
    operations that XLA fuses into the field. LAPACK's `potrf`/`trsm` custom calls are
    not used on purpose: batched under `vmap` on the CPU they run on XLA's intra-op
    thread pool, and with two devices tuning at once both pool threads can block in
    `trsm` waiting on work queued to the same pool (a deadlock)."""
    n = A.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        L[j][j] = jnp.sqrt(A[j, j] - sum(L[j][k] ** 2 for k in range(j)))
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    y = []
    for i in range(n):
        y.append((B[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return jnp.stack(x)


class AbstractSystem(eqx.Module):
    """A plant `xdot = G(x) u + xi(t, x)` with `x` in R^m and `u` in R^n, m > n.

    Names and units are `AbstractVar`s, not `AbstractClassVar`s: a fixed plant gives them
    as `ClassVar`s (not constructor arguments), while `ControlAffine` and `ChainedForm(n)`
    give them as static fields set in `__init__`; `AbstractVar` admits both.
    """

    state_names: eqx.AbstractVar[tuple[str, ...]]
    input_names: eqx.AbstractVar[tuple[str, ...]]
    state_units: eqx.AbstractVar[tuple[str, ...]]
    input_units: eqx.AbstractVar[tuple[str, ...]]
    disturbance: eqx.AbstractVar[Callable | None]

    @abc.abstractmethod
    def input_matrix(self, x: Float[Array, " m"]) -> Float[Array, "m n"]:
        """`G(x)` of eq. (1)."""

    @abc.abstractmethod
    def closed_form_pseudoinverse(self, x: Float[Array, " m"]) -> Float[Array, "n m"] | None:
        """`G*(x)` for `W = I` in closed form, or `None` where the plant has none (then
        `pseudoinverse` solves the normal equations)."""

    @abc.abstractmethod
    def closed_form_projector(self, x: Float[Array, " m"]) -> Float[Array, "m m"] | None:
        """`P(x) = G G*` for `W = I` in closed form, or `None` (then `projector` uses `G G*`)."""

    @abc.abstractmethod
    def default_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """`(low, high)`: where studies sample initial states unless told otherwise (a plant
        without one raises `ValueError`, naming `fatjax.Box(low, high)` as the fix)."""

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def input_dim(self) -> int:
        return len(self.input_names)

    def _closed_form(self, method, x):
        """`method(self, x)` (a `closed_form_*`), rematerialised under reverse mode: its
        entries are then recomputed inside their own transpose, where XLA fuses them,
        instead of each being stored for it as an array of its own. Under `vmap` this
        cuts the kernels of the rolling ball's field's `jax.vjp`, and with them its
        tuning gradient's cost against its forward pass (the benchmarks page has the
        measurement, docs/benchmarks.md); a pass with no reverse mode is unchanged."""
        # Only the arrays are arguments: a plant may hold functions (a user's field).
        arrays, rest = eqx.partition(self, eqx.is_array)
        return jax.checkpoint(lambda a, x: method(eqx.combine(a, rest), x))(arrays, x)

    def pseudoinverse(self, x: Float[Array, " m"], weight: Float[Array, "m m"] | None = None) -> Float[Array, "n m"]:
        """`G*(x)` of eq. (3): the closed form where `W = I` and the plant has one."""
        if weight is None:
            closed = self._closed_form(type(self).closed_form_pseudoinverse, x)
            if closed is not None:
                return closed
        return weighted_pseudoinverse(self.input_matrix(x), weight)

    def projector(self, x: Float[Array, " m"], weight: Float[Array, "m m"] | None = None) -> Float[Array, "m m"]:
        """`P(x) = G G*`: the rank-n projection the restructured plant (4) moves along."""
        if weight is None:
            closed = self._closed_form(type(self).closed_form_projector, x)
            if closed is not None:
                return closed
        return self.input_matrix(x) @ self.pseudoinverse(x, weight)

    def error(self, x: Float[Array, "... m"]) -> Float[Array, "... m"]:
        """The deviation from the goal `x = 0` that costs and convergence tests measure:
        `x` with every state whose unit is `rad` wrapped into `[-pi, pi)`, since a heading
        of `2 pi` is the goal's heading (the polar law reaches it only modulo `2 pi`)."""
        return wrap_angles(x, self.state_units)

    def xi(self, t, x: Float[Array, " m"]) -> Float[Array, " m"]:
        """The disturbance `xi(t, x)` of eq. (1); zero when none was given."""
        if self.disturbance is None:
            return jnp.zeros_like(x)
        return jnp.broadcast_to(self.disturbance(t, x), x.shape).astype(x.dtype)


def _names(given, default_prefix: str, count: int, argument: str) -> tuple[str, ...]:
    if given is None:
        return tuple(f"{default_prefix}{i}" for i in range(count))
    names = tuple(str(n) for n in given)
    if len(names) != count:
        raise ValueError(f"{argument} has {len(names)} names, expected {count}")
    return names


class ControlAffine(AbstractSystem):
    """A user's plant given as a function `G(x) -> (state_dim, input_dim)` array.

    ```python
    car = fatjax.ControlAffine(
        input_matrix=lambda x: jnp.array([[jnp.cos(x[2]), 0.0], [jnp.sin(x[2]), 0.0], [0.0, 1.0]]),
        state_dim=3, input_dim=2)
    ```
    `disturbance`, if given, is a function `xi(t, x) -> (state_dim,)` (eq. 1).
    """

    fn: Callable
    state_names: tuple[str, ...] = eqx.field(static=True)
    input_names: tuple[str, ...] = eqx.field(static=True)
    state_units: tuple[str, ...] = eqx.field(static=True)
    input_units: tuple[str, ...] = eqx.field(static=True)
    disturbance: Callable | None

    def __init__(
        self,
        input_matrix: Callable,
        state_dim: int,
        input_dim: int,
        *,
        disturbance: Callable | None = None,
        state_names=None,
        input_names=None,
        state_units=None,
        input_units=None,
    ):
        if not callable(input_matrix):
            raise TypeError(f"input_matrix must be a function x -> G(x), got {input_matrix!r}")
        if disturbance is not None and not callable(disturbance):
            raise TypeError(f"disturbance must be a function (t, x) -> xi, got {disturbance!r}")
        for name, value in (("state_dim", state_dim), ("input_dim", input_dim)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if input_dim >= state_dim:
            raise ValueError(
                f"input_dim ({input_dim}) must be smaller than state_dim ({state_dim}): "
                "the FAT method squares up an underactuated plant (m > n)"
            )
        shape = jax.eval_shape(input_matrix, jax.ShapeDtypeStruct((state_dim,), jnp.result_type(float))).shape
        if shape != (state_dim, input_dim):
            raise ValueError(
                f"input_matrix(x) returns shape {shape}, expected (state_dim, input_dim) = ({state_dim}, {input_dim})"
            )
        self.fn = input_matrix
        self.disturbance = disturbance
        self.state_names = _names(state_names, "x", state_dim, "state_names")
        self.input_names = _names(input_names, "u", input_dim, "input_names")
        self.state_units = _names(state_units or ("",) * state_dim, "", state_dim, "state_units")
        self.input_units = _names(input_units or ("",) * input_dim, "", input_dim, "input_units")

    def input_matrix(self, x):
        return jnp.asarray(self.fn(x), dtype=x.dtype)

    def closed_form_pseudoinverse(self, x):
        return None

    def closed_form_projector(self, x):
        return None

    def default_box(self):
        raise ValueError(f"no default box for {type(self).__name__}: pass fatjax.Box(low, high) as the sampler")
