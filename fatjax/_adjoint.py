"""`StoredStepsAdjoint`, and `solve_at`: the one place a closed loop is integrated.

Why another adjoint. diffrax differentiates a solve by reversing its whole loop: every
iteration of its `while` (accepted or rejected steps, the step-size controller, the
saving of `ts`) is replayed backwards, with recomputation from a few checkpoints
(`RecursiveCheckpointAdjoint`). On these small closed loops that bookkeeping, not the
vector field, is most of the backward pass's cost (the benchmarks page has the
measurement, docs/benchmarks.md).

`StoredStepsAdjoint` computes the same gradient (the derivative of the discrete solution
with the step sizes held fixed, which is what diffrax's adjoints give, since its step-size
controller stops gradients through the error estimate) with less work:

- the forward solve also saves the state at the end of every accepted step (diffrax's
  `SubSaveAt(steps=True)`), the only thing the backward pass needs besides the times;
- the cotangents of the saved points `ts` are mapped, once, onto the dense-output
  coefficients of the step each point falls in (the dense output is linear in them);
- one backward loop over the accepted steps, in reverse, recomputes each step's stages
  from its start and pulls the cotangent back through them (`jax.vjp` of the solver's
  own `step`): one recomputation per step, no controller, no rejected steps, no saving;
- the solver's state at a step's start (for `fatjax.Tsit5Unrolled`, the first stage,
  which is the previous step's last: first-same-as-last) is rebuilt from that start by
  the solver's `init`, and its cotangent is carried back to the step before, so that each
  stage is differentiated once, as the forward solve evaluated it once.

It agrees with `diffrax.RecursiveCheckpointAdjoint(checkpoints=max_steps)` to rounding
(tests/test_adjoint.py). What it costs: memory for `max_steps` states per member (the
step store is allocated at its full size, as diffrax's `SaveAt(steps=True)` is), so it
suits solves with a modest step budget, like `fatjax.loss.Objective`'s (4,096 steps),
whose default adjoint it is. What it does not do: forward mode (`jax.jvp`), higher
derivatives, derivatives with respect to `t0`, `t1` or the save times, or solvers whose
state carries more than `init` rebuilds from a step's start (a single-step Runge-Kutta
method, as diffrax's and fatjax's Tsit5, carries nothing more).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

__all__ = ["Saved", "StoredStepsAdjoint", "solve_at"]


class StoredStepsAdjoint(eqx.Module):
    """Reverse-mode gradients through a solve by storing every accepted step and
    recomputing each one once on the way back (see `fatjax._adjoint`'s docstring).

    Pass it as `fatjax.SolveOptions(adjoint=fatjax.StoredStepsAdjoint())`. The same
    gradient as diffrax's adjoints, cheaper on small systems; memory grows with the
    options' `max_steps`.
    """


class Saved(NamedTuple):
    """What a solve saved at `ts`, and how it ended."""

    ts: Float[Array, " T"]
    ys: Any  # the state pytree, each leaf with a leading axis T
    result: diffrax.RESULTS
    num_steps: Int[Array, ""]


def solve_at(term, solver, stepsize_controller, t0, t1, dt0, ts, y0, args, *, adjoint, max_steps: int) -> Saved:
    """Solve `term` from `(t0, y0)` to `t1`, saving at `ts`, with `throw=False`;
    differentiable by `adjoint` (a diffrax adjoint, or `StoredStepsAdjoint`)."""
    if isinstance(adjoint, StoredStepsAdjoint):
        static = _Static(term, solver, stepsize_controller, dt0, max_steps)
        return _stored((y0, args, t0, t1, ts), static)
    solution = diffrax.diffeqsolve(
        term,
        solver,
        t0=t0,
        t1=t1,
        dt0=dt0,
        y0=y0,
        args=args,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=stepsize_controller,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=False,
    )
    return Saved(solution.ts, solution.ys, solution.result, solution.stats["num_steps"])


class _Static(NamedTuple):
    term: diffrax.AbstractTerm
    solver: diffrax.AbstractSolver
    stepsize_controller: diffrax.AbstractStepSizeController
    dt0: float | None
    max_steps: int


def _forward(inputs, static: _Static):
    """The solve, with the end of every accepted step saved: `(Saved, (step ends, states))`."""
    y0, args, t0, t1, ts = inputs
    solution = diffrax.diffeqsolve(
        static.term,
        static.solver,
        t0=t0,
        t1=t1,
        dt0=static.dt0,
        y0=y0,
        args=args,
        saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(steps=True)]),
        stepsize_controller=static.stepsize_controller,
        max_steps=static.max_steps,
        throw=False,
    )
    (saved_ts, step_ts), (ys, step_ys) = solution.ts, solution.ys
    saved = Saved(saved_ts, ys, solution.result, solution.stats["num_steps"])
    # Unused entries of the step store hold inf; the accepted count says where it ends.
    return saved, (step_ts, step_ys, solution.stats["num_accepted_steps"])


@eqx.filter_custom_vjp
def _stored(inputs, static: _Static):
    return _forward(inputs, static)[0]


@_stored.def_fwd
def _stored_fwd(perturbed, inputs, static: _Static):
    _, _, *times = perturbed
    if any(jax.tree.leaves(times)):
        raise ValueError(
            "StoredStepsAdjoint differentiates with respect to the initial state and the "
            "parameters, not t0, t1 or the save times; use diffrax.RecursiveCheckpointAdjoint() for those"
        )
    return _forward(inputs, static)


def _step(static: _Static, t_a, t_b, y_a, args, state_a):
    """One step of the solver from `(t_a, y_a)` and its state there to `t_b`:
    `(y_b, dense output info, state at t_b)`."""
    y_b, _, dense, state_b, _ = static.solver.step(static.term, t_a, t_b, y_a, args, state_a, made_jump=False)
    return y_b, dense, state_b


def _inexact(tree):
    """The floating-point arrays of `tree` (a solver state's differentiable part), others None."""
    return eqx.filter(tree, eqx.is_inexact_array)


def _zeros_of(shapes):
    """Zeros of the shapes and dtypes of a `jax.eval_shape` result."""
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


@_stored.def_bwd
def _stored_bwd(residuals, grad_obj, perturbed, inputs, static: _Static):
    step_ts, step_ys, num_accepted = residuals
    y0, args, t0, _, ts = inputs
    y0_perturbed, args_perturbed, *_ = perturbed
    saved_ct = grad_obj.ys
    saved_ct = jax.tree.map(
        lambda ct, y: jnp.zeros((ts.shape[0],) + y.shape, y.dtype) if ct is None else ct,
        saved_ct,
        y0,
        is_leaf=lambda v: v is None,
    )
    # Only the perturbed parameters are differentiated; the rest are closed over, so that
    # neither their cotangents nor their carry cost anything in the loop below.
    diff_args, fixed_args = eqx.partition(args, args_perturbed)

    def start_time(n):
        """The time at the start of accepted step `n`."""
        return jnp.where(n == 0, t0, step_ts[jnp.maximum(n - 1, 0)])

    def start(n):
        """Time and state at the start of accepted step `n`."""
        previous = jnp.maximum(n - 1, 0)
        y = jax.tree.map(lambda a, store: jnp.where(n == 0, a, store[previous]), y0, step_ys)
        return start_time(n), y

    # Each saved time belongs to the first step that ends at or after it (as diffrax
    # saves it), and is that step's dense output there: linear in the step's dense info,
    # so its cotangent maps onto that info by the transpose, once for every point.
    owner = jnp.searchsorted(step_ts, ts, side="left")
    init = lambda t_a, t_b, y_a, a: static.solver.init(static.term, t_a, t_b, y_a, a)
    zero_dense = _zeros_of(jax.eval_shape(lambda: _step(static, t0, ts[-1], y0, args, init(t0, ts[-1], y0, args))[1]))

    def point_ct(t, n, ct):
        t_a, t_b = start_time(n), step_ts[n]
        evaluate = lambda dense: static.solver.interpolation_cls(t0=t_a, t1=t_b, **dense).evaluate(t)
        (dense_ct,) = jax.linear_transpose(evaluate, zero_dense)(ct)
        return dense_ct

    per_point = jax.vmap(point_ct)(ts, owner, saved_ct)
    # Sum the points of one step (the saved times are sorted, so a step's are adjacent):
    # group g holds step `group_step[g]`; unused groups hold a step index never reached.
    new_group = jnp.concatenate([jnp.ones((1,), bool), owner[1:] != owner[:-1]])
    group = jnp.cumsum(new_group) - 1
    n_saved = ts.shape[0]
    dense_cts = jax.tree.map(
        lambda c: jax.ops.segment_sum(c, group, num_segments=n_saved, indices_are_sorted=True), per_point
    )
    group_step = jnp.full((n_saved,), jnp.iinfo(owner.dtype).max, owner.dtype).at[group].set(owner)

    # The solver's state at a step's start (the first stage, for a first-same-as-last
    # solver) is rebuilt from that start by `init`, but its cotangent is carried back to
    # the step before, whose last stage it is: each step's stages are differentiated
    # once, as the forward solve evaluated them once.
    def pull_step(n, y_ct, state_ct, dense_ct):
        t_a, y_a = start(n)
        t_b = step_ts[n]
        state_diff, state_fixed = eqx.partition(init(t_a, t_b, y_a, args), eqx.is_inexact_array)

        def step(y, s, a):
            y_b, dense, state_b = _step(static, t_a, t_b, y, eqx.combine(a, fixed_args), eqx.combine(s, state_fixed))
            return y_b, dense, _inexact(state_b)

        _, pull = jax.vjp(step, y_a, state_diff, diff_args)
        return pull((y_ct, dense_ct, state_ct))

    def body(carry):
        n, y_ct, state_ct, args_ct = carry
        # One comparison with every group, not a binary search: a loop per step costs more.
        g = jnp.minimum(jnp.searchsorted(group_step, n, method="compare_all"), n_saved - 1)
        hit = group_step[g] == n
        dense_ct = jax.tree.map(lambda c: jnp.where(hit, c[g], jnp.zeros_like(c[g])), dense_cts)
        y_ct, state_ct, step_args_ct = pull_step(n, y_ct, state_ct, dense_ct)
        return n - 1, y_ct, state_ct, jax.tree.map(jnp.add, args_ct, step_args_ct)

    zeros = lambda tree: jax.tree.map(jnp.zeros_like, tree)
    state_zeros = _zeros_of(jax.eval_shape(lambda: _inexact(init(t0, ts[-1], y0, args))))
    _, y0_ct, state_ct, args_ct = jax.lax.while_loop(
        lambda carry: carry[0] >= 0, body, (num_accepted - 1, zeros(y0), state_zeros, zeros(diff_args))
    )
    # The first step's state came from `init` at the initial state.
    first_end = jnp.where(num_accepted > 0, step_ts[0], t0)
    _, pull_init = jax.vjp(lambda y, a: _inexact(init(t0, first_end, y, eqx.combine(a, fixed_args))), y0, diff_args)
    init_y_ct, init_args_ct = pull_init(state_ct)
    y0_ct = jax.tree.map(jnp.add, y0_ct, init_y_ct)
    args_ct = jax.tree.map(jnp.add, args_ct, init_args_ct)
    y0_ct = jax.tree.map(lambda ct, p: ct if p else None, y0_ct, y0_perturbed)
    return y0_ct, args_ct, None, None, None
