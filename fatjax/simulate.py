"""One closed-loop rollout: a single `diffrax.diffeqsolve` of the augmented state.

The augmented state is the pytree `(x, z)` (for FAT, `z = dhat`). Inputs along the
trajectory are recomputed from the saved states, not carried in the ODE. The solve runs
with `throw=False` by default: a failure travels as the rollout's result code, so that a
batch never aborts because one member failed.
"""

from __future__ import annotations

import functools
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from ._checks import check_finite, check_int, check_positive, concrete
from .controller import AbstractController
from .solvers import Tsit5Unrolled
from .systems import AbstractSystem

__all__ = ["Rollout", "cast_floats", "closed_loop", "default_solver", "result_name", "simulate", "simulate_batch"]

_RESULT_NAMES = {int(item._value): name for name, item in diffrax.RESULTS._name_to_item.items()}


def result_name(code) -> str:
    """The name of a result code (`"successful"`, `"max_steps_reached"`, ...)."""
    return _RESULT_NAMES.get(int(code), f"unknown({int(code)})")


class Rollout(eqx.Module):
    """A closed-loop trajectory saved at `ts`. Batched rollouts carry leading axes."""

    ts: Float[Array, "*batch T"]
    xs: Float[Array, "*batch T m"]
    dhat: Any  # controller state along the trajectory (FAT: `(*batch, T, N + 1, m)`)
    us: Float[Array, "*batch T n"]
    ustar: Float[Array, "*batch T m"]
    result: Int[Array, "*batch"]  # diffrax result code; see `result_name`
    num_steps: Int[Array, "*batch"]

    @property
    def final_state(self) -> Float[Array, "*batch m"]:
        return self.xs[..., -1, :]

    @property
    def successful(self):
        return self.result == 0


def _vector_field(t, state, args):
    system, controller = args
    x, z = state
    feedback = controller(t, x, z, system)
    return feedback.xdot + system.xi(t, x), feedback.zdot


def _lockstep_vector_field(batch_system: bool, t, state, args):
    system, controller = args
    vmapped = eqx.filter_vmap(
        lambda member, y: _vector_field(t, y, (member, controller)),
        in_axes=(eqx.if_array(0) if batch_system else None, 0),
    )
    return vmapped(system, state)


def _largest_member_rms(error) -> Array:
    """The error norm of a lockstep batch: each member's RMS norm (the one its own solve
    would use), the largest over the batch, so that every member meets the tolerance."""
    return jnp.max(jax.vmap(optx.rms_norm)(error))


def closed_loop(system: AbstractSystem, controller: AbstractController):
    """The vector field `(t, (x, z)) -> (x', z')` of the closed loop (eqs. 1, 11, 18)."""
    return lambda t, state, args: _vector_field(t, state, (system, controller))


def default_solver() -> diffrax.AbstractSolver:
    """Tsit5, as `fatjax.Tsit5Unrolled` (the same steps and solution as `diffrax.Tsit5`,
    2-3x faster on these small closed loops): on the paper's setups Tsit5 needs fewer steps
    and less time than the implicit solvers tried (see the README's solver table); the loop
    is stiff only late, when the gains are large, and the error controller handles that by
    shortening steps."""
    return Tsit5Unrolled()


def cast_floats(tree, dtype):
    """Every floating array leaf of `tree` in `dtype`: the closed loop runs in the dtype
    of `x0`, whatever dtype the parameters were built in."""
    return jax.tree.map(lambda leaf: leaf.astype(dtype) if eqx.is_inexact_array(leaf) else leaf, tree)


@eqx.filter_jit
def _simulate(
    system, controller, x0, t0, t1, ts, n_points, solver, rtol, atol, dt0, max_steps, adjoint, throw, lockstep
):
    """One solve. `lockstep` is None for one member, else `batch_system` of a batch
    solved as one ODE (`x0` of shape `(B, m)`)."""
    system, controller = cast_floats((system, controller), x0.dtype)
    if ts is None:
        ts = jnp.linspace(t0, t1, n_points).at[-1].set(t1)
    if lockstep is None:
        z0 = controller.init(system, x0)
        term, norm = _vector_field, optx.rms_norm
    else:
        z0 = jax.vmap(lambda x: controller.init(system, x))(x0)
        term, norm = functools.partial(_lockstep_vector_field, lockstep), _largest_member_rms
    solution = diffrax.diffeqsolve(
        # The plant and controller travel as `args`, not in a closure, so that every
        # adjoint can differentiate with respect to them (BacksolveAdjoint cannot
        # differentiate closed-over values).
        diffrax.ODETerm(term),
        solver,
        t0=t0,
        t1=t1,
        dt0=dt0,
        y0=(x0, z0),
        args=(system, controller),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol, norm=norm),
        max_steps=max_steps,
        adjoint=adjoint,
        throw=throw,
    )
    xs, zs = solution.ys
    inputs = jax.vmap(lambda s, t, x, z: controller(t, x, z, s), in_axes=(None, 0, 0, 0))
    result, num_steps = solution.result._value, solution.stats["num_steps"]
    if lockstep is None:
        feedback = inputs(system, solution.ts, xs, zs)
        ts = solution.ts
    else:
        # Saved as (T, B, ...); a batched rollout is (B, T, ...), like a vmapped one.
        xs, zs = jax.tree.map(lambda leaf: jnp.moveaxis(leaf, 0, 1), (xs, zs))
        batch = x0.shape[0]
        feedback = eqx.filter_vmap(inputs, in_axes=(eqx.if_array(0) if lockstep else None, None, 0, 0))(
            system, solution.ts, xs, zs
        )
        ts, result, num_steps = (jnp.broadcast_to(v, (batch,) + jnp.shape(v)) for v in (solution.ts, result, num_steps))
    return Rollout(ts=ts, xs=xs, dhat=zs, us=feedback.u, ustar=feedback.ustar, result=result, num_steps=num_steps)


def _checked(system, controller, x0, t0, t1, ts, n_points, max_steps, rtol, atol, batch_shape):
    """The eager checks `simulate` and `simulate_batch` share; returns `(x0, ts)` as arrays."""
    if not isinstance(system, AbstractSystem):
        raise TypeError(f"system must be a fatjax system (e.g. fatjax.Unicycle()), got {system!r}")
    if not isinstance(controller, AbstractController):
        raise TypeError(f"controller must be a fatjax controller (e.g. fatjax.FATController()), got {controller!r}")
    controller.check(system)
    x0 = jnp.asarray(x0)
    if not jnp.issubdtype(x0.dtype, jnp.floating):
        x0 = x0.astype(jnp.result_type(float))
    name = "x0" if not batch_shape else "x0s"
    if x0.ndim != len(batch_shape) + 1 or x0.shape[-1] != system.state_dim:
        expected = f"({system.state_dim},)" if not batch_shape else f"(batch, {system.state_dim})"
        raise ValueError(
            f"{name} must have shape {expected} for {type(system).__name__} "
            f"(states {', '.join(system.state_names)}), got shape {x0.shape}"
        )
    check_finite(name, x0)
    check_finite("t0", t0)
    check_finite("t1", t1)
    t0_value, t1_value = concrete(t0), concrete(t1)
    if t0_value is not None and t1_value is not None and not t1_value > t0_value:
        raise ValueError(f"t1 must be > t0 = {float(t0_value)}, got {float(t1_value)}")
    check_int("n_points", n_points, minimum=2)
    check_int("max_steps", max_steps, minimum=1)
    check_positive("rtol", rtol)
    check_positive("atol", atol)
    if ts is not None:
        ts = jnp.asarray(ts, dtype=x0.dtype)
        values = concrete(ts)
        if ts.ndim != 1 or ts.shape[0] < 1:
            raise ValueError(f"ts must be a non-empty 1-d array of times, got shape {ts.shape}")
        if values is not None and (
            np.any(np.diff(values) < 0)
            or (t0_value is not None and values[0] < t0_value)
            or (t1_value is not None and values[-1] > t1_value)
        ):
            raise ValueError("ts must be non-decreasing and lie within [t0, t1]")
    return x0, ts


def simulate(
    system: AbstractSystem,
    controller: AbstractController,
    x0,
    t1,
    *,
    t0=0.0,
    ts=None,
    n_points: int = 501,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    dt0=None,
    max_steps: int = 100_000,
    adjoint: diffrax.AbstractAdjoint | None = None,
    throw: bool = False,
) -> Rollout:
    """Simulate the closed loop of `system` under `controller` from `x0` over `[t0, t1]`.

    Saves at `ts` (default: `n_points` evenly spaced times including both ends). `solver`
    defaults to `default_solver()` with a PID step-size controller at `rtol`/`atol`.
    `throw=True` raises if the solve fails; otherwise check `rollout.result`.

    Compiled once per structure: new values of `x0`, `t1`, gains, `delta`, ... reuse the
    compiled program. Works under `jax.vmap` (over `x0`, gains, ...) and `jax.grad`.
    """
    x0, ts = _checked(system, controller, x0, t0, t1, ts, n_points, max_steps, rtol, atol, ())
    solver = default_solver() if solver is None else solver
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    t0, t1 = jnp.asarray(t0, x0.dtype), jnp.asarray(t1, x0.dtype)
    return _simulate(
        system, controller, x0, t0, t1, ts, n_points, solver, rtol, atol, dt0, max_steps, adjoint, throw, None
    )


def simulate_batch(
    system: AbstractSystem,
    controller: AbstractController,
    x0s,
    t1,
    *,
    batch_system: bool = False,
    t0=0.0,
    ts=None,
    n_points: int = 501,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    dt0=None,
    max_steps: int = 100_000,
    adjoint: diffrax.AbstractAdjoint | None = None,
    throw: bool = False,
) -> Rollout:
    """A batch of closed loops from `x0s` (shape `(B, m)`) solved *in lockstep*: as one
    ODE with one step size, chosen so that every member meets `rtol`/`atol` in its own
    RMS norm. Returns a batched `Rollout` (leading axis `B`), like `vmap(simulate)`.

    Why: under `vmap`, each member carries its own step-size controller and the batch
    runs until its slowest member is done anyway; in lockstep the solver's per-step
    bookkeeping is paid once per step for the whole batch, which on a CPU is most of the
    cost of these tiny systems. The price: members share one result code and step count
    (one member that fails fails the batch), and a member's trajectory depends, within
    the tolerance, on its batch-mates. `batch_system=True` means the array leaves of
    `system` carry the batch axis too (a plant parameter per member).
    """
    if not isinstance(batch_system, bool):
        raise TypeError(f"batch_system must be True or False, got {batch_system!r}")
    member = jax.tree.map(lambda leaf: leaf[0] if eqx.is_array(leaf) else leaf, system) if batch_system else system
    x0s, ts = _checked(member, controller, x0s, t0, t1, ts, n_points, max_steps, rtol, atol, ("batch",))
    solver = default_solver() if solver is None else solver
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    t0, t1 = jnp.asarray(t0, x0s.dtype), jnp.asarray(t1, x0s.dtype)
    return _simulate(
        system, controller, x0s, t0, t1, ts, n_points, solver, rtol, atol, dt0, max_steps, adjoint, throw, batch_system
    )
