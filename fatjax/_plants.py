"""The plants: the paper's unicycle and rolling ball, with closed forms of `G*` and `P` for
`W = I`, and the zoo's Brockett integrator, chained form, kinematic car and unicycle with a
trailer. Each is a final `fatjax.AbstractSystem` (`fatjax/systems.py` says what one is)."""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check_positive
from .systems import AbstractSystem

__all__ = ["BrockettIntegrator", "ChainedForm", "KinematicCar", "RollingBall", "Unicycle", "UnicycleTrailer"]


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
        field and its `jax.vjp` then take fewer kernels, and its tuning gradient is the
        cheaper for it."""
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
