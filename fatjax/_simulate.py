"""One closed-loop rollout: a single `diffrax.diffeqsolve` of the augmented state.

The augmented state is the pytree `(x, z)` (for FAT, `z = dhat`). Inputs along the
trajectory are recomputed from the saved states, not carried in the ODE. The solve runs
with `throw=False` by default: a failure travels as the rollout's `result` (a `RESULTS`
item), so that a batch never aborts because one member failed.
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
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float, Int

from ._adjoint import solve_at
from ._checks import as_key, check_finite, check_int, concrete
from ._fusion import for_fusion
from ._options import SolveOptions
from ._results import RESULTS
from .controller import AbstractController
from .noise import ProcessNoise
from .noise import checked as noise_checked
from .systems import AbstractSystem

__all__ = ["Rollout", "cast_floats", "closed_loop", "simulate", "simulate_batch"]


class Rollout(eqx.Module):
    """A closed-loop trajectory saved at `ts`. Batched rollouts carry leading axes."""

    ts: Float[Array, "*batch T"]
    xs: Float[Array, "*batch T m"]
    dhat: Any  # controller state along the trajectory (FAT: `(*batch, T, N + 1, m)`)
    us: Float[Array, "*batch T n"]
    ustar: Float[Array, "*batch T m"]
    result: RESULTS  # how the solve ended; `fatjax.result_name(rollout.result)` names it
    num_steps: Int[Array, "*batch"]

    @property
    def final_state(self) -> Float[Array, "*batch m"]:
        return self.xs[..., -1, :]

    @property
    def successful(self):
        """The one definition of success: the solve succeeded and every saved state,
        input and controller state is finite (else `result` says `non_finite`)."""
        return self.result == RESULTS.successful


def _vector_field(t, state, args):
    system, controller = args
    x, z = state
    feedback = controller(t, x, z, system)
    return feedback.xdot + system.xi(t, x), feedback.zdot


def _flat(unravel):
    """The closed loop on one flat state vector (`unravel` gives its pytree). Why: the
    solver's own work per step (stage sums, error estimate, dense output) and its
    transpose are then one array operation, not one per leaf of `(x, z)` (and of the
    tuning cost's extra state), which under `vmap` makes the rolling ball's tuning loss
    and its gradient cheaper (the benchmarks page has the measurement, docs/benchmarks.md)."""
    return lambda t, y, args: ravel_pytree(_vector_field(t, unravel(y), args))[0]


MEMBERS = "members"  # a batch's vmap over its members: they decide `for_fusion`'s branch together


def _lockstep_vector_field(batch_system: bool, unravel, t, y, args):
    """The closed loop of a lockstep batch, on its members' flat states as the rows of one
    `(B, D)` array, with the field rewritten for XLA's fusion (`for_fusion`): its small
    products written out, which XLA fuses with the rest of the field (far fewer kernels
    a step than with the batch as `(B, ...)` leaves and the products as `dot`s), and each
    transcendental computed once, not once for every fused entry that reads it."""
    system, controller = args
    field = for_fusion(_flat(unravel), axis_name=MEMBERS)
    return eqx.filter_vmap(
        lambda member, y: field(t, y, (member, controller)),
        in_axes=(eqx.if_array(0) if batch_system else None, 0),
        axis_name=MEMBERS,
    )(system, y)


def _largest_member_rms(error) -> Array:
    """The error norm of a lockstep batch: each member's RMS norm (the one its own solve
    would use), the largest over the batch, so that every member meets the tolerance."""
    return jnp.max(jax.vmap(optx.rms_norm)(error))


def _lockstep_controller(controller: diffrax.AbstractStepSizeController):
    """The step-size controller of a lockstep batch: the same, measuring each member's
    error in its own norm (a controller without a norm, e.g. constant steps, as it is)."""
    if not hasattr(controller, "norm"):
        return controller
    return eqx.tree_at(lambda c: c.norm, controller, _largest_member_rms)


def closed_loop(system: AbstractSystem, controller: AbstractController):
    """The vector field `(t, (x, z)) -> (x', z')` of the closed loop (eqs. 1, 11, 18)."""
    return lambda t, state, args: _vector_field(t, state, (system, controller))


def cast_floats(tree, dtype):
    """Every floating array leaf of `tree` in `dtype`: the closed loop runs in the dtype
    of `x0`, whatever dtype the parameters were built in."""
    return jax.tree.map(lambda leaf: leaf.astype(dtype) if eqx.is_inexact_array(leaf) else leaf, tree)


def _finite(tree, batch_dims: int):
    """Whether every entry of `tree` is finite, per member of its `batch_dims` leading axes."""
    flags = [
        jnp.all(jnp.isfinite(leaf), axis=tuple(range(batch_dims, leaf.ndim)))
        for leaf in jax.tree_util.tree_leaves(tree)
    ]
    return functools.reduce(jnp.logical_and, flags, jnp.bool_(True))


@eqx.filter_jit
def _simulate(
    system, controller, x0, t0, t1, ts, n_points, options, throw, lockstep, noise=None, key=None, members=None
):
    """One solve. `lockstep` is None for one member, else `batch_system` of a batch
    solved as one ODE (`x0` of shape `(B, m)`). With `noise` (a `ProcessNoise`, one
    member only) the solve is its SDE, its Brownian path from `key`. `members`: for one
    member, the name of a `vmap` it runs under whose members are each solved alone (a
    study's independent members): its field is then rewritten for fusion as a lockstep
    batch's is, which under `vmap` pays as it does there (`simulate_member`)."""
    system, controller = cast_floats((system, controller), x0.dtype)
    if ts is None:
        ts = jnp.linspace(t0, t1, n_points).at[-1].set(t1)
    solver, dt0, adjoint = options.solver, options.dt0, options.adjoint
    if lockstep is None:
        y0, unravel = ravel_pytree((x0, controller.init(system, x0)))
        field = _flat(unravel) if members is None else for_fusion(_flat(unravel), axis_name=members)
        term, stepsize_controller = diffrax.ODETerm(field), options.stepsize_controller
    else:
        z0 = jax.vmap(lambda x: controller.init(system, x))(x0)
        unravel = ravel_pytree(jax.tree.map(lambda leaf: leaf[0], (x0, z0)))[1]
        y0 = jax.vmap(lambda x, z: ravel_pytree((x, z))[0])(x0, z0)
        term = diffrax.ODETerm(functools.partial(_lockstep_vector_field, lockstep, unravel))
        stepsize_controller = _lockstep_controller(options.stepsize_controller)
    if noise is not None:
        term = noise.terms(term.vector_field, key, y0.shape[0], x0.shape[0], x0.dtype)
        # The Brownian path is consistent on one fixed grid only, and admits forward
        # differentiation only (fatjax.noise).
        solver, dt0, adjoint = noise.solver, noise.dt, diffrax.ForwardMode()
        stepsize_controller = diffrax.ConstantStepSize()
    saved = solve_at(
        term,
        solver,
        stepsize_controller,
        t0,
        t1,
        dt0,
        ts,
        y0,
        # The plant and controller travel as `args`, not in a closure, so that every
        # adjoint can differentiate with respect to them (BacksolveAdjoint cannot
        # differentiate closed-over values). Failures are raised below, through
        # `RESULTS`, so that a non-finite state raises too.
        (system, controller),
        adjoint=adjoint,
        max_steps=options.max_steps,
    )
    xs, zs = jax.vmap(unravel if lockstep is None else jax.vmap(unravel))(saved.ys)
    inputs = jax.vmap(lambda s, t, x, z: controller(t, x, z, s), in_axes=(None, 0, 0, 0))
    result, num_steps = RESULTS.promote(saved.result), saved.num_steps
    if lockstep is None:
        feedback = inputs(system, saved.ts, xs, zs)
        ts, batch_dims = saved.ts, 0
    else:
        # Saved as (T, B, ...); a batched rollout is (B, T, ...), like a vmapped one.
        xs, zs = jax.tree.map(lambda leaf: jnp.moveaxis(leaf, 0, 1), (xs, zs))
        batch = x0.shape[0]
        feedback = eqx.filter_vmap(inputs, in_axes=(eqx.if_array(0) if lockstep else None, None, 0, 0))(
            system, saved.ts, xs, zs
        )
        ts, num_steps = (jnp.broadcast_to(v, (batch,) + jnp.shape(v)) for v in (saved.ts, num_steps))
        batch_dims = 1
    # Past a failed solve the saved points are inf by design; only a solve that
    # succeeded can be non-finite. (In lockstep this gives each member its own result.)
    mark = lambda finite: RESULTS.where((result == RESULTS.successful) & ~finite, RESULTS.non_finite, result)
    finite = _finite((xs, zs, feedback.u), batch_dims)
    result = mark(finite) if lockstep is None else jax.vmap(mark)(finite)
    rollout = Rollout(ts=ts, xs=xs, dhat=zs, us=feedback.u, ustar=feedback.ustar, result=result, num_steps=num_steps)
    if throw:
        rollout = result.error_if(rollout, result != RESULTS.successful)
    return rollout


def _checked(system, controller, x0, t0, t1, ts, n_points, options, batch_shape):
    """The eager checks `simulate` and `simulate_batch` share; returns `(x0, ts, options)`."""
    if not isinstance(system, AbstractSystem):
        raise TypeError(f"system must be a fatjax system (e.g. fatjax.Unicycle()), got {system!r}")
    if not isinstance(controller, AbstractController):
        raise TypeError(f"controller must be a fatjax controller (e.g. fatjax.FATController()), got {controller!r}")
    options = SolveOptions() if options is None else options
    if not isinstance(options, SolveOptions):
        raise TypeError(f"options must be a fatjax.SolveOptions, got {options!r}")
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
    return x0, ts, options


def simulate(
    system: AbstractSystem,
    controller: AbstractController,
    x0,
    t1,
    *,
    t0=0.0,
    ts=None,
    n_points: int = 501,
    options: SolveOptions | None = None,
    throw: bool = False,
    noise: ProcessNoise | None = None,
    key=None,
) -> Rollout:
    """Simulate the closed loop of `system` under `controller` from `x0` over `[t0, t1]`.

    Saves at `ts` (default: `n_points` evenly spaced times including both ends).
    `options` (a `fatjax.SolveOptions`; default Tsit5 with a PID controller at rtol 1e-6,
    atol 1e-8, 100,000 steps) says how to integrate. `throw=True` raises if the solve
    fails or a state goes non-finite; otherwise check `rollout.successful` and
    `rollout.result`.

    Compiled once per structure: new values of `x0`, `t1`, gains, `delta`, ... reuse the
    compiled program. Works under `jax.vmap` (over `x0`, gains, ...) and `jax.grad`.

    Returns a `fatjax.Rollout` (`ts`, `xs`, `us`, `dhat`, `final_state`, `successful`,
    `result`, `num_steps`). Raises `TypeError`/`ValueError` naming the argument, before
    anything compiles.

    ```python
    system, controller, x0, t1 = fatjax.paper.unicycle()  # Fig. 2's setup
    rollout = fatjax.simulate(system, controller, x0, t1, n_points=11)
    assert rollout.successful and rollout.xs.shape == (11, 3)
    ```
    """
    return simulate_member(
        system,
        controller,
        x0,
        t1,
        t0=t0,
        ts=ts,
        n_points=n_points,
        options=options,
        throw=throw,
        noise=noise,
        key=key,
        members=None,
    )


def simulate_member(
    system,
    controller,
    x0,
    t1,
    *,
    t0,
    ts,
    n_points,
    options,
    throw,
    noise,
    key,
    members: str | None,
) -> Rollout:
    """`simulate`, as one member of the `vmap` named `members` when that is given, each
    of whose members is solved on its own (`fatjax.Independent()` studies). Its field is
    then rewritten for XLA's fusion as a lockstep batch's is (`for_fusion`), which makes
    an independent study faster (the benchmarks page has the measurement,
    docs/benchmarks.md). Why not always: tuning and
    worst-case search differentiate the one-member path, where the model's `dot`s are the
    cheaper. The members decide `for_fusion`'s branch together; it changes their time,
    never their values, so each member's numbers depend on it alone."""
    x0, ts, options = _checked(system, controller, x0, t0, t1, ts, n_points, options, ())
    noise_checked(noise, system)
    if noise is not None:
        if key is None:
            raise ValueError("key is needed with noise: the Brownian path is drawn from it (e.g. jax.random.key(0))")
        key = as_key(key)
    t0, t1 = jnp.asarray(t0, x0.dtype), jnp.asarray(t1, x0.dtype)
    return _simulate(system, controller, x0, t0, t1, ts, n_points, options, throw, None, noise, key, members)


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
    options: SolveOptions | None = None,
    throw: bool = False,
) -> Rollout:
    """A batch of closed loops from `x0s` (shape `(B, m)`) solved *in lockstep*: as one
    ODE with one step size, chosen so that every member meets the tolerance in its own
    RMS norm. Returns a batched `Rollout` (leading axis `B`), like `vmap(simulate)`.

    Why: under `vmap`, each member carries its own step-size controller and the batch
    runs until its slowest member is done anyway; in lockstep the solver's per-step
    bookkeeping is paid once per step for the whole batch, which on a CPU is most of the
    cost of these tiny systems. The price: members share one step count and one solver
    outcome (one member that fails fails the batch; a non-finite member is marked on its
    own), and a member's trajectory depends, within the tolerance, on its batch-mates.
    `batch_system=True` means the array leaves of `system` carry the batch axis too (a
    plant parameter per member).
    """
    if not isinstance(batch_system, bool):
        raise TypeError(f"batch_system must be True or False, got {batch_system!r}")
    member = jax.tree.map(lambda leaf: leaf[0] if eqx.is_array(leaf) else leaf, system) if batch_system else system
    x0s, ts, options = _checked(member, controller, x0s, t0, t1, ts, n_points, options, ("batch",))
    t0, t1 = jnp.asarray(t0, x0s.dtype), jnp.asarray(t1, x0s.dtype)
    return _simulate(system, controller, x0s, t0, t1, ts, n_points, options, throw, batch_system)
