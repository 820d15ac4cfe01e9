"""Control-affine plants `xdot = G(x) u + xi(t, x)` (the paper's eq. 1).

A system knows its input matrix `G(x)` (m x n, m > n), its names and units, and an
optional bounded disturbance `xi(t, x)`. It also gives the weighted pseudoinverse
`G* = (G^T W G)^-1 G^T W` (eq. 3) and the projection `P = G G*` that the restructured
plant (eqs. 4-6) moves along. Plants with closed forms for `W = I` (the unicycle, the
rolling ball) give them through `closed_form_pseudoinverse` / `closed_form_projector`,
because the generic ones are slower or, for the ball, singular; the others return `None`.

Each plant class is final (equinox's abstract/final pattern): `AbstractSystem`'s concrete
methods are never overridden, and its abstract ones are implemented once per plant. Names
and units are class variables where they are fixed (`Unicycle.state_units`), so a
constructor cannot change them; `ControlAffine` and `ChainedForm(n)` set them per instance.

Systems know nothing of controllers.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check_positive

__all__ = [
    "AbstractSystem",
    "BrockettIntegrator",
    "ChainedForm",
    "ControlAffine",
    "KinematicCar",
    "RollingBall",
    "Unicycle",
    "UnicycleTrailer",
    "weighted_pseudoinverse",
    "wrap_angle",
    "wrap_angles",
]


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
    # the unicycle's backward step had 15 kernels more for them (benchmarks/README.md).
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
    thread pool and, with two devices tuning at once, both pool threads were seen
    blocked in `trsm` waiting on work queued to the same pool (a deadlock)."""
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
        halves the kernels of the rolling ball's field's `jax.vjp` (36 to 22 at batch
        32) and takes its tuning gradient from about 3.3x to 2.9x its forward pass
        (benchmarks/gradients.py); a pass with no reverse mode is unchanged."""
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


class Unicycle(AbstractSystem):
    """The unicycle, eqs. (20)-(22): `x = (x, y, theta)`, `u = (v, omega)`.

    `G = [[cos th, 0], [sin th, 0], [0, 1]]` has orthonormal columns, so with `W = I`
    `G* = G^T` and `P = G G^T`: both are used in closed form.
    """

    disturbance: Callable | None = None
    state_names: ClassVar[tuple[str, ...]] = ("x", "y", "theta")
    input_names: ClassVar[tuple[str, ...]] = ("v", "omega")
    state_units: ClassVar[tuple[str, ...]] = ("m", "m", "rad")
    input_units: ClassVar[tuple[str, ...]] = ("m/s", "rad/s")

    def default_box(self):
        """`|x|, |y| <= 5 m`, `|theta| <= pi`: Fig. 2's start `(5, 5, pi)` is a corner."""
        return (-5.0, -5.0, -np.pi), (5.0, 5.0, np.pi)

    def input_matrix(self, x):
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        zero, one = jnp.zeros_like(c), jnp.ones_like(c)
        return jnp.stack([jnp.stack([c, zero]), jnp.stack([s, zero]), jnp.stack([zero, one])])

    def closed_form_pseudoinverse(self, x):
        return self.input_matrix(x).T

    def closed_form_projector(self, x):
        # `G G^T` written out: entries XLA fuses with the field, where a matrix product is
        # a kernel of its own, forward and (twice) in reverse.
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        cs = c * s
        return _stack_rows([[c * c, cs, 0.0], [cs, s * s, 0.0], [0.0, 0.0, 1.0]])


class RollingBall(AbstractSystem):
    """A ball rolling on a plane, eqs. (25)-(28): `x = (u_b, v_b, u_o, v_o, psi)`,
    `u = (omega_x, omega_y, omega_z)`, radius `R`.

    `G` (eq. 28) has `1/cos v_o` entries and is singular at `v_o = pi/2`, but `G*` and
    `P = G G*` for `W = I` are smooth there: both are written in closed form (`P` is the
    repaired eq. 30; `G*` was derived the same way) with no division by `cos v_o`, so the
    closed loop stays finite through the singularity.
    """

    radius: Float[Array, ""]
    disturbance: Callable | None = None
    state_names: ClassVar[tuple[str, ...]] = ("u_b", "v_b", "u_o", "v_o", "psi")
    input_names: ClassVar[tuple[str, ...]] = ("omega_x", "omega_y", "omega_z")
    state_units: ClassVar[tuple[str, ...]] = ("m", "m", "rad", "rad", "rad")
    input_units: ClassVar[tuple[str, ...]] = ("rad/s", "rad/s", "rad/s")

    def __init__(self, radius=1.0, *, disturbance: Callable | None = None):
        check_positive("radius", radius)
        self.radius = jnp.asarray(radius, dtype=jnp.result_type(float))
        self.disturbance = disturbance

    def default_box(self):
        """`|u_b|, |v_b| <= 1 m`, angles within `pi`: Fig. 4's start `(1, 1, pi, pi, pi)` is a corner."""
        return (-1.0, -1.0, -np.pi, -np.pi, -np.pi), (1.0, 1.0, np.pi, np.pi, np.pi)

    def input_matrix(self, x):
        R = self.radius
        sp, cp = jnp.sin(x[4]), jnp.cos(x[4])
        cv, tv = jnp.cos(x[3]), jnp.tan(x[3])
        zero = jnp.zeros_like(sp)
        return jnp.stack(
            [
                jnp.stack([zero, R + zero, zero]),
                jnp.stack([-R + zero, zero, zero]),
                jnp.stack([-sp / cv, -cp / cv, zero]),
                jnp.stack([-cp, sp, zero]),
                jnp.stack([-sp * tv, -cp * tv, zero - 1]),
            ]
        )

    def _trig(self, x):
        """The shared factors of `G*` and `P`, with the denominators as reciprocals: XLA
        fuses a product into each entry that uses it but computes a division once and
        stores it, and a division's transpose is two more; under `vmap` the rolling ball's
        field and its `jax.vjp` then take fewer kernels (its tuning gradient about 20 %
        cheaper, benchmarks/gradients.py)."""
        R = self.radius
        sp, cp = jnp.sin(x[4]), jnp.cos(x[4])
        s, c = jnp.sin(x[3]), jnp.cos(x[3])
        gamma1 = 1 + R**2
        inv_e = 1 / (1 + R**2 * c**2)  # 1 / (gamma2 / 2) in the paper's notation
        inv_g = 1 / gamma1
        return R, sp, cp, s, c, gamma1, inv_g, inv_e

    def closed_form_pseudoinverse(self, x):
        R, sp, cp, s, c, gamma1, inv_g, inv_e = self._trig(x)
        inv_D = inv_g * inv_e
        zero = jnp.zeros_like(sp)
        return jnp.stack(
            [
                jnp.stack(
                    [
                        -R * sp * cp * s**2 * inv_D,
                        -R * (gamma1 * c**2 + cp**2 * s**2) * inv_D,
                        -sp * c * inv_e,
                        -cp * inv_g,
                        zero,
                    ]
                ),
                jnp.stack(
                    [
                        R * (1 + R**2 * c**2 - cp**2 * s**2) * inv_D,
                        R * sp * cp * s**2 * inv_D,
                        -cp * c * inv_e,
                        sp * inv_g,
                        zero,
                    ]
                ),
                jnp.stack([-R * cp * s * c * inv_e, R * sp * s * c * inv_e, s * inv_e, zero, zero - 1]),
            ]
        )

    def closed_form_projector(self, x):
        R, sp, cp, s, c, _, inv_g, inv_e = self._trig(x)
        inv_D = inv_g * inv_e
        zero, one = jnp.zeros_like(sp), jnp.ones_like(sp)
        off = R**2 * sp * cp * s**2 * inv_D
        p13, p23 = -R * cp * c * inv_e, R * sp * c * inv_e
        p14, p24 = R * sp * inv_g, R * cp * inv_g
        # P is symmetric (an orthogonal projection for W = I): rows equal columns g_i*.
        return jnp.stack(
            [
                jnp.stack([R**2 * (R**2 * c**2 + sp**2 + cp**2 * c**2) * inv_D, off, p13, p14, zero]),
                jnp.stack([off, R**2 * (1 + R**2 - R**2 * s**2 - sp**2 * s**2) * inv_D, p23, p24, zero]),
                jnp.stack([p13, p23, inv_e, zero, zero]),
                jnp.stack([p14, p24, zero, inv_g + zero, zero]),
                jnp.stack([zero, zero, zero, zero, one]),
            ]
        )


def _stack_rows(rows) -> Array:
    """An `m x n` matrix from rows of scalars that may be Python numbers or arrays.

    The Python numbers (the constant entries) take the arrays' shape and dtype, so that
    the matrix is built in the state's dtype under strict promotion.
    """
    like = next(entry for row in rows for entry in row if isinstance(entry, jax.Array))
    return jnp.stack(
        [jnp.stack([jnp.full_like(like, e) if not isinstance(e, jax.Array) else e for e in row]) for row in rows]
    )


class BrockettIntegrator(AbstractSystem):
    """Brockett's nonholonomic integrator: `x = (x1, x2, x3)`, `u = (u1, u2)`,

        x1' = u1,  x2' = u2,  x3' = x1 u2 - x2 u1,

    so `G = [[1, 0], [0, 1], [-x2, x1]]`. Source: R. W. Brockett, "Asymptotic stability
    and feedback stabilization", in Differential Geometric Control Theory (1983), the
    example that no continuous time-invariant feedback stabilises. `[g1, g2] = (0, 0, 2)`.
    Dimensionless.
    """

    disturbance: Callable | None = None
    state_names: ClassVar[tuple[str, ...]] = ("x1", "x2", "x3")
    input_names: ClassVar[tuple[str, ...]] = ("u1", "u2")
    state_units: ClassVar[tuple[str, ...]] = ("", "", "")
    input_units: ClassVar[tuple[str, ...]] = ("", "")

    def input_matrix(self, x):
        return _stack_rows([[1.0, 0.0], [0.0, 1.0], [-x[1], x[0]]])

    def closed_form_pseudoinverse(self, x):
        return None

    def closed_form_projector(self, x):
        return None

    def default_box(self):
        """Where to sample initial states: `|x1|, |x2| <= 1`, `|x3| <= 1`."""
        return (-1.0,) * 3, (1.0,) * 3


class ChainedForm(AbstractSystem):
    """The chained form with two inputs and `n >= 3` states: `u = (u1, u2)`,

        x1' = u1,  x2' = u2,  xk' = x(k-1) u1  for k = 3..n,

    so `G = [[1, 0], [0, 1], [x2, 0], ..., [x(n-1), 0]]`. Source: R. M. Murray and
    S. S. Sastry, "Nonholonomic motion planning: steering using sinusoids", IEEE TAC 38(5),
    1993. Brackets of depth `n - 1` are needed for full rank: `ad_{g1}^k g2 = (-1)^k e_(k+2)`.
    The kinematic car and the unicycle with trailers convert to it (Sordalen 1993).
    `n` is static (it fixes the shapes). Dimensionless.
    """

    n: int = eqx.field(static=True)
    disturbance: Callable | None
    state_names: tuple[str, ...] = eqx.field(static=True)
    input_names: tuple[str, ...] = eqx.field(static=True)
    state_units: tuple[str, ...] = eqx.field(static=True)
    input_units: tuple[str, ...] = eqx.field(static=True)

    def __init__(self, n: int = 3, *, disturbance: Callable | None = None):
        if not isinstance(n, int) or isinstance(n, bool) or n < 3:
            raise ValueError(f"n (the number of states of the chained form) must be an integer >= 3, got {n!r}")
        self.n = n
        self.disturbance = disturbance
        self.state_names = tuple(f"x{k}" for k in range(1, n + 1))
        self.input_names = ("u1", "u2")
        self.state_units = ("",) * n
        self.input_units = ("", "")

    def input_matrix(self, x):
        one, zero = jnp.ones_like(x[0]), jnp.zeros_like(x[0])
        first = jnp.concatenate([jnp.stack([one, zero]), x[1:-1]])
        second = jnp.zeros_like(x).at[1].set(one)
        return jnp.stack([first, second], axis=1)

    def closed_form_pseudoinverse(self, x):
        return None

    def closed_form_projector(self, x):
        return None

    def default_box(self):
        """Where to sample initial states: every `|xk| <= 1`."""
        return (-1.0,) * self.n, (1.0,) * self.n


class KinematicCar(AbstractSystem):
    """The kinematic car (bicycle model, rear-axle reference point) with steering:
    `x = (x, y, theta, phi)`, `u = (v, omega)` (speed, steering rate), wheelbase `L`,

        x' = v cos theta,  y' = v sin theta,  theta' = v tan(phi) / L,  phi' = omega.

    Source: R. M. Murray and S. S. Sastry, "Nonholonomic motion planning: steering using
    sinusoids", IEEE TAC 38(5), 1993 (the front-wheel-steered car); also S. M. LaValle,
    Planning Algorithms (2006), sec. 13.1.2. `G` blows up at `phi = +-pi/2`, where the
    model stops being physical: keep `|phi|` well inside that (the default box does).
    """

    wheelbase: Float[Array, ""]
    disturbance: Callable | None
    state_names: ClassVar[tuple[str, ...]] = ("x", "y", "theta", "phi")
    input_names: ClassVar[tuple[str, ...]] = ("v", "omega")
    state_units: ClassVar[tuple[str, ...]] = ("m", "m", "rad", "rad")
    input_units: ClassVar[tuple[str, ...]] = ("m/s", "rad/s")

    def __init__(self, wheelbase=1.0, *, disturbance: Callable | None = None):
        check_positive("wheelbase", wheelbase)
        self.wheelbase = jnp.asarray(wheelbase, dtype=jnp.result_type(float))
        self.disturbance = disturbance

    def input_matrix(self, x):
        theta, phi = x[2], x[3]
        return _stack_rows(
            [[jnp.cos(theta), 0.0], [jnp.sin(theta), 0.0], [jnp.tan(phi) / self.wheelbase, 0.0], [0.0, 1.0]]
        )

    def closed_form_pseudoinverse(self, x):
        return None

    def closed_form_projector(self, x):
        return None

    def default_box(self):
        """Where to sample initial states: `|x|, |y| <= 2 m`, `|theta| <= pi`, `|phi| <= 0.5 rad`."""
        return (-2.0, -2.0, -jnp.pi, -0.5), (2.0, 2.0, jnp.pi, 0.5)


class UnicycleTrailer(AbstractSystem):
    """A unicycle pulling one trailer hitched on its axle: `x = (x, y, theta0, theta1)`,
    `u = (v, omega)`, hitch-to-trailer-axle length `d`,

        x' = v cos theta0,  y' = v sin theta0,  theta0' = omega,
        theta1' = (v / d) sin(theta0 - theta1),

    with `(x, y)` the tractor's axle midpoint and `theta0`, `theta1` the tractor's and the
    trailer's headings. Source: J.-P. Laumond, "Controllability of a multibody mobile
    robot", IEEE Trans. Robotics and Automation 9(6), 1993; O. J. Sordalen, "Conversion of
    the kinematics of a car with n trailers into a chained form", ICRA 1993. Full rank
    needs brackets of depth 3.
    """

    length: Float[Array, ""]
    disturbance: Callable | None
    state_names: ClassVar[tuple[str, ...]] = ("x", "y", "theta0", "theta1")
    input_names: ClassVar[tuple[str, ...]] = ("v", "omega")
    state_units: ClassVar[tuple[str, ...]] = ("m", "m", "rad", "rad")
    input_units: ClassVar[tuple[str, ...]] = ("m/s", "rad/s")

    def __init__(self, length=1.0, *, disturbance: Callable | None = None):
        check_positive("length", length)
        self.length = jnp.asarray(length, dtype=jnp.result_type(float))
        self.disturbance = disturbance

    def input_matrix(self, x):
        theta0, theta1 = x[2], x[3]
        return _stack_rows(
            [[jnp.cos(theta0), 0.0], [jnp.sin(theta0), 0.0], [0.0, 1.0], [jnp.sin(theta0 - theta1) / self.length, 0.0]]
        )

    def closed_form_pseudoinverse(self, x):
        return None

    def closed_form_projector(self, x):
        return None

    def default_box(self):
        """Where to sample initial states: `|x|, |y| <= 2 m`, `|theta0|, |theta1| <= pi/2`."""
        return (-2.0, -2.0, -jnp.pi / 2, -jnp.pi / 2), (2.0, 2.0, jnp.pi / 2, jnp.pi / 2)
