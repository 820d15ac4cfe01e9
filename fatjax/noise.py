"""Process noise: the plant as an Ito SDE, `dx = (G(x) u + xi(t, x)) dt + sigma dW`.

`W` is a standard Brownian motion in R^m, one per rollout, and the noise is additive (it
does not depend on `x`), so Ito and Stratonovich readings agree. Only the plant's state
is driven; the controller's state (`dhat`) follows its own update law, fed the noisy `x`.

How it is integrated, and why:

- **Fixed steps** `dt` with diffrax's `ShARK` by default, the method diffrax recommends
  for additive noise (strong order 1.5, two drift evaluations a step). An adaptive
  controller would need the error estimate of an SDE method and a Brownian path that can
  be queried at any time; with fixed steps neither is needed.
- **One Brownian path per rollout from its own key** (`diffrax.UnsafeBrownianPath`):
  the increment over a step is drawn from the key and the step's start time alone, so a
  member of a study sees the same path whatever chunk or device it is solved in. The path
  is only consistent on one fixed grid, which is exactly how it is used here. A
  `diffrax.VirtualBrownianTree` (consistent at any time) gives the same statistics at
  many times the cost, so it is not used.
  The same path forbids reverse-mode differentiation: noisy rollouts are for studies.
- **Stability**: an explicit fixed step needs `dt * k < ~2` for the largest gain `k` the
  loop reaches. The paper's unicycle has `K_theta(10) = e^10.5 / 50 ~ 730`, so `dt = 1e-3`
  is stable to `t1 = 10` and `4e-3` is not; a rollout that blows up is a failed member.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _defaults
from ._checks import check_nonnegative, check_positive, check_vector

__all__ = ["ProcessNoise"]


class ProcessNoise(eqx.Module):
    """Additive noise `sigma dW` on the plant's state: `sigma` a scalar (every state alike)
    or one value per state, in the state's unit per sqrt(second); `dt` the fixed step;
    `solver` an SDE method for additive noise (default `diffrax.ShARK()`)."""

    sigma: Float[Array, "*m"]
    dt: float = eqx.field(static=True)
    solver: diffrax.AbstractSolver

    def __init__(self, sigma, *, dt: float = _defaults.NOISE_DT, solver: diffrax.AbstractSolver | None = None):
        check_nonnegative("sigma", sigma)
        check_positive("dt", dt)
        if solver is not None and not isinstance(solver, diffrax.AbstractSolver):
            raise TypeError(f"solver must be a diffrax SDE solver (e.g. diffrax.ShARK()), got {solver!r}")
        self.sigma = jnp.asarray(sigma, dtype=jnp.result_type(float))
        self.dt = float(dt)
        self.solver = diffrax.ShARK() if solver is None else solver

    def check(self, system) -> None:
        """`ValueError` unless `sigma` fits `system`'s state."""
        check_vector("sigma", self.sigma, system.state_dim)

    def terms(self, drift, key, size: int, m: int, dtype):
        """The SDE's terms on a flat state of `size` entries whose first `m` are `x`:
        `drift` plus `sigma dW` on those `m`, `W` drawn from `key`."""
        sigma = jnp.broadcast_to(self.sigma.astype(dtype), (m,))
        diffusion = jnp.zeros((size, m), dtype).at[jnp.arange(m), jnp.arange(m)].set(sigma)
        levy = diffrax.SpaceTimeLevyArea if isinstance(self.solver, diffrax.AbstractSRK) else diffrax.BrownianIncrement
        path = diffrax.UnsafeBrownianPath(shape=jax.ShapeDtypeStruct((m,), dtype), key=key, levy_area=levy)
        return diffrax.MultiTerm(diffrax.ODETerm(drift), diffrax.ControlTerm(lambda t, y, args: diffusion, path))

    def describe(self) -> dict:
        """Plain data for a study's configuration (what resume compares)."""
        return {"sigma": self.sigma.tolist(), "dt": self.dt, "solver": type(self.solver).__name__}


def checked(noise, system) -> None:
    """`TypeError`/`ValueError` unless `noise` is None or a `ProcessNoise` fitting `system`:
    the one check `simulate` and `montecarlo` share."""
    if noise is None:
        return
    if not isinstance(noise, ProcessNoise):
        raise TypeError(f"noise must be a fatjax.ProcessNoise, got {noise!r}")
    noise.check(system)
