"""The compiled step of a multi-start run: every restart's `value_and_grad` of the batch
loss and its optax update in one `jit`-compiled program (the restarts a leading axis of
the parameters and of the optimiser state, split over the local devices), the optimiser it
steps with, the restarts' starting points, and their losses on another batch."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, PartitionSpec

from ..controller import with_values
from ._params import constrain


@functools.lru_cache(maxsize=64)
def optimizer_for(optimizer, learning_rate: float, clip: float | None) -> optax.GradientTransformation:
    """The optimiser a run steps with: `optimizer` (default Adam) after clipping to global
    norm `clip`, the whole skipping any step whose gradient is not finite (parameters and
    state unchanged; a failed member's gradient is masked already, so this is the rare
    step where even that was not enough). Cached: it is a static argument of the compiled
    step, so an equal request must give the same object or every `tune` call recompiles."""
    optimizer = optax.adam(learning_rate) if optimizer is None else optimizer
    if clip is not None:
        optimizer = optax.chain(optax.clip_by_global_norm(clip), optimizer)
    return optax.apply_if_finite(optimizer, max_consecutive_errors=_NEVER)


# `apply_if_finite` applies an update after this many non-finite ones in a row: never.
_NEVER = 2**31 - 1


def _step(theta, opt_state, start, controller, objective, optimizer, x0s, biases):
    """One optimiser step: `value_and_grad` of the batch loss, then the optax update
    (which skips a step whose gradient is not finite: `optimizer_for`)."""

    def parameterise(theta):
        return with_values(controller, constrain(theta, start, controller))

    (value, members), grads = objective.value_and_grad(parameterise, theta, x0s, biases)
    # optax mixes int32 step counts with float scalars (Adam's bias correction), which
    # strict dtype promotion rejects; the user's promotion setting governs everything
    # else, only the optimiser's own arithmetic runs under standard promotion.
    with jax.numpy_dtype_promotion("standard"):
        updates, opt_state = optimizer.update(grads, opt_state, theta)
        theta = optax.apply_updates(theta, updates)
    return theta, opt_state, value, jnp.sum(members.failed), opt_state.last_finite


@eqx.filter_jit
def _steps(theta, opt_state, start, controller, objective, optimizer, x0s, biases, mesh):
    """Every restart's step in one program: the restarts are a leading axis of the
    parameters and of the optimiser state, the batch is shared. With a `mesh` of several
    devices the restarts are split over them (`shard_map`), each device stepping its share
    over the whole batch; restarts are independent, so nothing crosses between devices."""
    shared, static = eqx.partition((start, controller, objective, optimizer, x0s, biases), eqx.is_array)

    def local(theta, opt_state, shared):
        args = eqx.combine(shared, static)
        return jax.vmap(lambda t, o: _step(t, o, *args))(theta, opt_state)

    if mesh is None:
        return local(theta, opt_state, shared)
    restarts, replicated = PartitionSpec(_RESTARTS), PartitionSpec()
    # diffrax's while loops mix per-lane and shared values; the replication checker cannot see
    # that the program is correct as written (as for the studies' engine).
    sharded = jax.shard_map(
        local, mesh=mesh, in_specs=(restarts, restarts, replicated), out_specs=restarts, check_vma=False
    )
    return sharded(theta, opt_state, shared)


_RESTARTS = "restarts"


def restart_mesh(restarts: int):
    """The local devices the restarts are split over: as many as divide them evenly (None:
    one device, no split)."""
    devices = jax.local_devices()
    count = max(d for d in range(1, len(devices) + 1) if restarts % d == 0)
    return None if count == 1 else Mesh(np.asarray(devices[:count]), (_RESTARTS,))


@eqx.filter_jit
def _restart_costs(objective, controllers, x0s, biases):
    """The batch loss of each of a stack of controllers (restarts as a leading axis)."""
    return eqx.filter_vmap(lambda c: objective(c, x0s, biases)[0])(controllers)


def starts(theta, key, restarts: int, spread: float):
    """The given unconstrained parameters and `restarts - 1` perturbations of them: each
    leaf plus `spread` times standard normal noise, restart `r` from `fold_in(key, r)`."""
    leaves, treedef = jax.tree.flatten(theta)

    def perturbed(r):
        keys = jax.random.split(jax.random.fold_in(key, r), len(leaves))
        return [leaf + spread * jax.random.normal(k, leaf.shape, leaf.dtype) for k, leaf in zip(keys, leaves)]

    stacked = [jnp.stack(column) for column in zip(leaves, *(perturbed(r) for r in range(1, restarts)))]
    return jax.tree.unflatten(treedef, stacked)
