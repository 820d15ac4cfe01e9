"""Gradient-based gain tuning: optax steps on `jax.value_and_grad` of a closed-loop cost.

The paper picks `K(t)`, `Gamma`, `delta` by hand. Here a named subset of a controller's
parameters (`tunable(controller)`: the FAT controller's, and the baselines' own, so that a
comparison can put tuned against tuned) is moved by an optax optimiser to lower the batch
cost of `fatjax.loss.Objective`; everything else stays as given.

- Each controller class declares what may be tuned (its `tunables` table, of
  `fatjax.constraints.Tunable`); the constraint objects map each parameter to and
  from an unconstrained space. Parameters live in that space: positive ones (`k`, `gamma`, `width`, the
  baselines' gains, and the entries of `a`, `b`, `delta` that start positive) through
  `log`, `W` through a Cholesky factor with a log-diagonal (so it stays symmetric
  positive definite), the gains' `rate` and `dhat0` as they are. Entries of `a`, `b`,
  `delta` that start at exactly 0 are kept at 0 (a structural zero, as in the paper's
  `K`); start them small and positive to tune them.
- The optimised pytree is only the dict of named parameters; the rest of the
  controller is closed over, and `eqx.tree_at` puts the values back in.
- One `jit`-compiled step computes `value_and_grad` over the batch and applies the
  update; a fresh batch per step does not recompile.
- The sign robust term (eq. 15) has a zero derivative almost everywhere, so tuning
  replaces it by its smooth `tanh` version; `evaluate` reports both.

Tuned values are saved as JSON (`save_params`) and put into any controller of the same
class and structure with `load_params`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys
import tempfile
from collections.abc import Callable, Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, PartitionSpec

from . import statistics
from ._checks import as_key, check_int, check_nonnegative, check_positive
from .baselines import PolarUnicycle, ProjectedFeedback, SamsonChained
from .constraints import Tunable
from .controller import AbstractController, FATController
from .loss import Objective
from .robust import AbstractRobust, make_robust
from .systems import AbstractSystem

__all__ = [
    "TUNABLE",
    "Restart",
    "TuneResult",
    "box_sampler",
    "constrain",
    "evaluate",
    "load_params",
    "read_params",
    "save_params",
    "smooth",
    "tunable_values",
    "tunable",
    "tune",
    "unconstrain",
    "with_robust",
    "with_values",
]

_FORMAT = "fatjax-params"


# The controllers `tune` knows: each declares its parameters (and how they are
# constrained) as its class's `tunables` table; a new one is a class and an entry here.
_CONTROLLERS: tuple[type[AbstractController], ...] = (FATController, ProjectedFeedback, PolarUnicycle, SamsonChained)
TUNABLE = {cls.__name__: tuple(cls.tunables) for cls in _CONTROLLERS}


def _fields(controller) -> Mapping[str, Tunable]:
    if not isinstance(controller, _CONTROLLERS):
        raise TypeError(f"controller must be one of fatjax's {', '.join(TUNABLE)}, got {controller!r}")
    return type(controller).tunables


def tunable(controller: AbstractController) -> tuple[str, ...]:
    """The names of `controller`'s parameters that `tune` can move (of its gain's, those
    of the gain class it has: `k` for a `ConstantGain`, `a, b, rate` for an `ExponentialGain`)."""
    return tuple(
        name
        for name, field in _fields(controller).items()
        if field.gain is None or isinstance(controller.gain, field.gain)
    )


def _check_names(controller, names) -> tuple[str, ...]:
    fields = _fields(controller)
    if isinstance(names, str):
        names = tuple(n.strip() for n in names.split(",") if n.strip())
    names = tuple(names)
    known = ", ".join(fields)
    if not names:
        raise ValueError(f"names must name at least one of {known}")
    for name in names:
        if name not in fields:
            raise ValueError(f"cannot tune {name!r}: the parameters of {type(controller).__name__} are {known}")
        gain = fields[name].gain
        if gain is not None and not isinstance(controller.gain, gain):
            raise ValueError(
                f"{name!r} is a parameter of {gain.__name__}, but the "
                f"controller's gain is {type(controller.gain).__name__}"
            )
    if len(set(names)) != len(names):
        raise ValueError(f"names must not repeat, got {list(names)}")
    return names


def _shape(field: Tunable, controller, system: AbstractSystem) -> tuple[int, ...]:
    """The shape a parameter is tuned (and saved) in."""
    m = system.state_dim
    if field.shape == "table":
        return (controller.basis.size, m)
    return {"state": (m,), "scalar": (), "matrix": (m, m)}[field.shape]


def tunable_values(controller: AbstractController, system: AbstractSystem, names) -> dict[str, jax.Array]:
    """The current values of the named parameters: per-state ones broadcast to `(m,)`,
    scalar ones `()`, `W` `(m, m)`, `dhat0` `(N + 1, m)`, with `None` fields filled in
    (`W = I`, `dhat0 = 0`)."""
    names = _check_names(controller, names)
    fields, dtype = _fields(controller), jnp.result_type(float)
    values = {}
    for name in names:
        field = fields[name]
        shape = _shape(field, controller, system)
        value = field.get(controller)
        if value is None:  # only W and dhat0 default to None
            value = field.constraint.default(shape, dtype)
        value = jnp.broadcast_to(jnp.asarray(value, dtype), shape)
        field.constraint.check_start(name, value)
        values[name] = value
    return values


def unconstrain(values: Mapping[str, jax.Array], controller: AbstractController) -> dict[str, jax.Array]:
    """The unconstrained parameters that `constrain` maps back to `values` (parameters of
    `controller`, whose class says how each is constrained)."""
    fields = _fields(controller)
    return {name: fields[name].constraint.unconstrain(value) for name, value in values.items()}


def constrain(
    theta: Mapping[str, jax.Array], start: Mapping[str, jax.Array], controller: AbstractController
) -> dict[str, jax.Array]:
    """Parameter values of `controller` from unconstrained `theta`; `start` (the values
    tuning began from) says where the structural zeros of `a`, `b`, `delta` are."""
    fields = _fields(controller)
    return {name: fields[name].constraint.constrain(value, start.get(name)) for name, value in theta.items()}


def with_values(controller: AbstractController, values: Mapping[str, Any]) -> AbstractController:
    """`controller` with the named parameters replaced (by `eqx.tree_at`; no recompile)."""
    names = _check_names(controller, tuple(values))
    fields = [_fields(controller)[name].get for name in names]
    replace = [jnp.asarray(values[name]) for name in names]
    return eqx.tree_at(lambda c: [get(c) for get in fields], controller, replace, is_leaf=lambda v: v is None)


def with_robust(controller: FATController, robust: AbstractRobust | str) -> FATController:
    """`controller` with the robust term replaced: by a `fatjax.AbstractRobust`, or by the
    shape named (`"sign"`, `"saturation"`, `"tanh"`) with the current term's `width`."""
    if not isinstance(controller, FATController):
        raise TypeError(f"only a FATController has a robust term to reshape, got {type(controller).__name__}")
    if isinstance(robust, str):
        robust = make_robust(robust, controller.robust.width)
    return dataclasses.replace(controller, robust=robust)


def smooth(controller: AbstractController) -> AbstractController:
    """`controller` with the FAT sign robust term (eq. 15) replaced by `tanh` of the same
    width: a boundary-layer version whose gradient is informative. Other controllers,
    and FAT with `saturation` or `tanh`, are returned as they are."""
    if isinstance(controller, FATController) and controller.robust.smooth() is not controller.robust:
        return with_robust(controller, controller.robust.smooth())
    return controller


def box_sampler(low, high, size: int, bias: float = 0.0) -> Callable:
    """A batch source for `tune`: `key -> x0s`, `size` initial states drawn uniformly from
    the box `[low, high]`; with `bias > 0`, `key -> (x0s, biases)`, where each member also
    gets a constant disturbance drawn uniformly from `[-bias, bias]^m`."""
    low, high = (np.asarray(v, dtype=float) for v in (low, high))
    if low.ndim != 1 or low.shape != high.shape or not np.all(low <= high):
        raise ValueError(
            f"low and high must be 1-d, of one shape, with low <= high; got {low.tolist()} and {high.tolist()}"
        )
    check_int("size", size, minimum=1)
    check_nonnegative("bias", bias)

    def sample(key):
        dtype = jnp.result_type(float)
        state_key, bias_key = jax.random.split(key)
        x0s = jax.random.uniform(state_key, (size,) + low.shape, dtype, low, high)
        if bias == 0:
            return x0s
        return x0s, jax.random.uniform(bias_key, x0s.shape, dtype, -bias, bias)

    return sample


def _split_batch(batch):
    """`(x0s, biases)` from an array of initial states or a `(x0s, biases)` pair."""
    if isinstance(batch, tuple):
        x0s, biases = batch
        return jnp.asarray(x0s), jnp.asarray(biases)
    return jnp.asarray(batch), None


@eqx.filter_jit
def _batch_cost(objective, controller, x0s, biases):
    return objective(controller, x0s, biases)


@functools.lru_cache(maxsize=64)
def _optimizer(optimizer, learning_rate: float, clip: float | None) -> optax.GradientTransformation:
    """The optimiser a run steps with. Cached: it is a static argument of the compiled
    step, so an equal request must give the same object or every `tune` call recompiles."""
    optimizer = optax.adam(learning_rate) if optimizer is None else optimizer
    return optimizer if clip is None else optax.chain(optax.clip_by_global_norm(clip), optimizer)


def _step(theta, opt_state, start, controller, objective, optimizer, x0s, biases):
    """One optimiser step: `value_and_grad` of the batch loss, then the optax update.
    A step whose loss or gradient is still not finite (a failed member's gradient is
    already masked) leaves parameters and optimiser state unchanged."""

    def parameterise(theta):
        return with_values(controller, constrain(theta, start, controller))

    (value, members), grads = objective.value_and_grad(parameterise, theta, x0s, biases)
    finite = jnp.isfinite(value) & jnp.all(jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)]))
    # optax mixes int32 step counts with float scalars (Adam's bias correction), which
    # strict dtype promotion rejects; the user's promotion setting governs everything
    # else, only the optimiser's own arithmetic runs under standard promotion.
    with jax.numpy_dtype_promotion("standard"):
        updates, new_state = optimizer.update(grads, opt_state, theta)
        new_theta = optax.apply_updates(theta, updates)

    def keep(new, old):
        return jnp.where(finite, new, old)

    return (
        jax.tree.map(keep, new_theta, theta),
        jax.tree.map(keep, new_state, opt_state),
        value,
        jnp.sum(members.failed),
        finite,
    )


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


def _mesh(restarts: int):
    """The local devices the restarts are split over: as many as divide them evenly (None:
    one device, no split)."""
    devices = jax.local_devices()
    count = max(d for d in range(1, len(devices) + 1) if restarts % d == 0)
    return None if count == 1 else Mesh(np.asarray(devices[:count]), (_RESTARTS,))


@eqx.filter_jit
def _restart_costs(objective, controllers, x0s, biases):
    """The batch loss of each of a stack of controllers (restarts as a leading axis)."""
    return eqx.filter_vmap(lambda c: objective(c, x0s, biases)[0])(controllers)


@dataclasses.dataclass(frozen=True)
class Restart:
    """One optimisation of a multi-start run."""

    values: dict[str, np.ndarray]  # its best parameter values (by its training loss)
    best_loss: float  # its best training-batch loss
    best_step: int
    loss_history: list[float]  # its batch loss before each step
    failed_history: list[int]  # failed members in each step's batch
    skipped_steps: int  # steps whose loss or gradient was not finite (no update made)
    score: float  # what the winner was chosen by: the validation loss (or, without one, the training loss)


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What `tune` found: the winning restart's values in `controller` (in the smooth
    shape tuned) and its history, and every restart's own result."""

    controller: AbstractController
    values: dict[str, np.ndarray]  # the winner's best parameter values, by name
    initial_loss: float  # loss of the given starting values on the first batch
    final_loss: float  # loss of the returned values on that same batch
    loss_history: list[float]  # the winner's batch loss before each step
    failed_history: list[int]  # failed members in each of the winner's batches
    best_step: int
    steps: int  # steps taken, counting those of a resumed run
    stopped_early: bool
    skipped_steps: int  # the winner's steps whose loss or gradient was not finite
    restarts: tuple[Restart, ...]  # every restart; the first starts from the given values
    winner: int  # the index of the restart returned
    validated: bool  # whether the winner was chosen on a validation batch


def _starts(theta, key, restarts: int, spread: float):
    """The given unconstrained parameters and `restarts - 1` perturbations of them: each
    leaf plus `spread` times standard normal noise, restart `r` from `fold_in(key, r)`."""
    leaves, treedef = jax.tree.flatten(theta)

    def perturbed(r):
        keys = jax.random.split(jax.random.fold_in(key, r), len(leaves))
        return [leaf + spread * jax.random.normal(k, leaf.shape, leaf.dtype) for k, leaf in zip(keys, leaves)]

    stacked = [jnp.stack(column) for column in zip(leaves, *(perturbed(r) for r in range(1, restarts)))]
    return jax.tree.unflatten(treedef, stacked)


def _row(tree, r):
    return jax.tree.map(lambda leaf: leaf[r], tree)


def _check_tune_arguments(objective, steps, learning_rate, clip, min_delta, patience, optimizer, restarts, spread):
    if not isinstance(objective, Objective):
        raise TypeError(f"objective must be a fatjax.loss.Objective, got {objective!r}")
    check_int("steps", steps, minimum=1)
    check_positive("learning_rate", learning_rate)
    if clip is not None:
        check_positive("clip", clip)
    check_nonnegative("min_delta", min_delta)
    if patience is not None:
        check_int("patience", patience, minimum=1)
    if optimizer is not None and not isinstance(optimizer, optax.GradientTransformation):
        raise TypeError(f"optimizer must be an optax.GradientTransformation, got {optimizer!r}")
    check_int("restarts", restarts, minimum=1)
    check_positive("spread", spread)


def _resumed(checkpoint, names, restarts: int, start, controller):
    """`(theta per restart, loss histories, failed histories)` from a checkpoint that
    `tune` wrote (a single-start checkpoint of before restarts counts as one restart)."""
    try:
        values, meta = read_params(checkpoint)
    except ValueError as error:
        # A checkpoint cut short (a kill mid-write cannot do it: writes are atomic, but a
        # full disk or a bad copy can) is lost progress, not lost work: say how to go on.
        raise ValueError(f"{error}; delete it (or tune without resume) to start over") from None
    saved = meta.get("restarts") or [{"params": values, **meta}]
    if len(saved) != restarts:
        raise ValueError(
            f"checkpoint {os.fspath(checkpoint)!r} holds {len(saved)} restarts, not the {restarts} asked for"
        )
    thetas, histories, failed = [], [], []
    for entry in saved:
        entry_values = {name: np.asarray(value, dtype=float) for name, value in entry["params"].items()}
        if set(entry_values) != set(names):
            raise ValueError(
                f"checkpoint {os.fspath(checkpoint)!r} holds {sorted(entry_values)}, "
                f"not the parameters tuned here {sorted(names)}"
            )
        dtypes = {name: start[name].dtype for name in names}
        thetas.append(unconstrain({n: jnp.asarray(entry_values[n], dtypes[n]) for n in names}, controller))
        histories.append(list(entry.get("loss_history", [])))
        failed.append(list(entry.get("failed_history", [])))
    theta = jax.tree.map(lambda *leaves: jnp.stack(leaves), *thetas)
    return theta, np.asarray(histories, dtype=float).T.tolist(), np.asarray(failed, dtype=int).T.tolist()


def tune(
    objective: Objective,
    controller: AbstractController,
    names,
    batch,
    *,
    steps: int = 100,
    optimizer: optax.GradientTransformation | None = None,
    learning_rate: float = 0.05,
    clip: float | None = 1.0,
    key=None,
    restarts: int = 1,
    spread: float = 0.5,
    validation=None,
    patience: int | None = None,
    min_delta: float = 1e-4,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
) -> TuneResult:
    """Tune the parameters `names` (of `tunable(controller)`) of `controller` to lower `objective`.

    - `batch`: the initial states, shape `(B, m)`, or a pair `(x0s, biases)` (constant
      disturbances, shape `(B, m)`), used at every step; or a function `key -> batch`
      (e.g. `box_sampler`) called with `fold_in(batch_key, step)` for a fresh batch each
      step (keep its shape fixed: a new shape recompiles).
    - `key`: a `jax.random.key` (default `key(0)`), split into the fresh batches' key and
      the restarts' perturbations.
    - `restarts`: optimisations run side by side, vmapped in one compiled program over one
      pass of each batch (split over the local devices, as many as divide `restarts`):
      from the given values and from `restarts - 1` perturbations of them (each
      unconstrained parameter plus `spread` times standard normal noise). The winner is the
      restart with the lowest loss on `validation` (a batch as `batch` is, of other
      starts), or without one, on the first training batch.
    - `optimizer`: any `optax.GradientTransformation` (default `optax.adam(learning_rate)`),
      after gradient clipping to global norm `clip` (None: no clipping).
    - `patience`: stop after this many steps in which no restart improved its best loss
      by a relative `min_delta` (None: run all `steps`).
    - `checkpoint`: a JSON file rewritten (atomically) whenever a best loss improves, so
      that an interrupted run keeps its best values (its `params` are the best restart's,
      loadable with `load_params`); `resume=True` starts every restart from its values
      and loss history there (the optimiser's own state, e.g. Adam's moments, restarts).
    - `progress`: a progress bar on stderr, with each restart's best loss.

    The sign robust term is tuned as `tanh` (see `smooth`). With a fixed batch
    `final_loss` is the winner's best loss in `loss_history`; with fresh batches both
    `initial_loss` and `final_loss` are measured on the first batch.
    """
    _check_tune_arguments(objective, steps, learning_rate, clip, min_delta, patience, optimizer, restarts, spread)
    names = _check_names(controller, names)
    optimizer = _optimizer(optimizer, float(learning_rate), None if clip is None else float(clip))
    if resume and checkpoint is None:
        raise ValueError("resume=True needs a checkpoint file")
    key = jax.random.key(0) if key is None else as_key(key)
    controller = smooth(controller)
    controller.check(objective.system)
    validation = None if validation is None else _split_batch(validation)
    batch_key, restart_key = jax.random.split(key)
    fresh = callable(batch)

    def batch_at(step):
        return _split_batch(batch(jax.random.fold_in(batch_key, step)) if fresh else batch)

    def controllers(theta):
        """A stack of controllers (restarts as a leading axis) from stacked parameters."""
        return eqx.filter_vmap(lambda t: with_values(controller, constrain(t, start, controller)))(theta)

    start = tunable_values(controller, objective.system, names)
    theta, history, failed = _starts(unconstrain(start, controller), restart_key, restarts, spread), [], []
    if resume and os.path.exists(checkpoint):
        theta, history, failed = _resumed(checkpoint, names, restarts, start, controller)
    first = len(history)
    opt_state = jax.vmap(optimizer.init)(theta)
    mesh = _mesh(restarts)
    past = np.asarray(history, dtype=float).reshape(first, restarts)
    best_loss = past.min(axis=0) if first else np.full(restarts, np.inf)
    best_step = past.argmin(axis=0) if first else np.zeros(restarts, dtype=int)
    best_theta, skipped = theta, np.zeros(restarts, dtype=int)
    since_best, stopped = 0, False
    bar = _progress(range(first, steps), progress)
    for step in bar:
        x0s, biases = batch_at(step)
        new_theta, opt_state, loss, n_failed, finite = _steps(
            theta, opt_state, start, controller, objective, optimizer, x0s, biases, mesh
        )
        loss, n_failed, finite = np.asarray(loss, dtype=float), np.asarray(n_failed), np.asarray(finite)
        history.append(loss.tolist())
        failed.append(n_failed.tolist())
        skipped += ~finite
        better = loss < best_loss
        with np.errstate(invalid="ignore"):  # inf - inf before a first finite loss: not an improvement
            improved = better & (loss < best_loss - min_delta * np.abs(best_loss))
        if better.any():
            best_theta = jax.tree.map(
                lambda b, t: jnp.where(jnp.reshape(better, (-1,) + (1,) * (t.ndim - 1)), t, b), best_theta, theta
            )
            best_loss, best_step = np.where(better, loss, best_loss), np.where(better, step, best_step)
            if checkpoint is not None:
                _save_checkpoint(checkpoint, best_theta, best_loss, best_step, history, failed, start, controller)
        since_best = 0 if improved.any() else since_best + 1
        theta = new_theta
        if hasattr(bar, "set_postfix"):
            best = ", ".join(f"{value:.4g}" for value in best_loss)
            bar.set_postfix(loss=f"{loss.min():.4g}", best=f"[{best}]", failed=int(n_failed.sum()))
        if patience is not None and since_best >= patience:
            stopped = True
            break
    if hasattr(bar, "close"):
        bar.close()

    stack = controllers(best_theta)
    if validation is not None:
        scores = np.asarray(_restart_costs(objective, stack, *validation), dtype=float)
    elif fresh:
        scores = np.asarray(_restart_costs(objective, stack, *batch_at(0)), dtype=float)
    else:
        scores = best_loss
    winner = int(np.argmin(np.where(np.isnan(scores), np.inf, scores)))
    if progress and restarts > 1:
        label = "validation" if validation is not None else "training"
        listed = ", ".join(f"{value:.4g}" for value in scores)
        print(f"tune: {label} loss per restart [{listed}]: restart {winner} wins", file=sys.stderr)

    all_values = [_host(_ordered(constrain(_row(best_theta, r), start, controller), names)) for r in range(restarts)]
    histories = np.asarray(history, dtype=float).reshape(-1, restarts)
    failures = np.asarray(failed, dtype=int).reshape(-1, restarts)
    runs = tuple(
        Restart(
            values=all_values[r],
            best_loss=float(best_loss[r]),
            best_step=int(best_step[r]),
            loss_history=histories[:, r].tolist(),
            failed_history=failures[:, r].tolist(),
            skipped_steps=int(skipped[r]),
            score=float(scores[r]),
        )
        for r in range(restarts)
    )
    best = with_values(controller, all_values[winner])
    if fresh:
        x0s, biases = batch_at(0)
        initial_loss = (
            float(_batch_cost(objective, with_values(controller, start), x0s, biases)[0])
            if first
            else runs[0].loss_history[0]
        )
        final_loss = float(_batch_cost(objective, best, x0s, biases)[0])
    else:
        initial_loss, final_loss = runs[0].loss_history[0], runs[winner].best_loss
    return TuneResult(
        controller=best,
        values=all_values[winner],
        initial_loss=initial_loss,
        final_loss=final_loss,
        loss_history=runs[winner].loss_history,
        failed_history=runs[winner].failed_history,
        best_step=runs[winner].best_step,
        steps=len(history),
        stopped_early=stopped,
        skipped_steps=runs[winner].skipped_steps,
        restarts=runs,
        winner=winner,
        validated=validation is not None,
    )


def _ordered(values: Mapping[str, Any], names) -> dict[str, Any]:
    """`values` in the caller's order of `names`, not sorted."""
    return {name: values[name] for name in names}


def _save_checkpoint(path, best_theta, best_loss, best_step, history, failed, start, controller) -> None:
    """Every restart's best values and history; `params` (what `load_params` reads) are
    those of the restart with the lowest best loss."""
    histories = np.asarray(history, dtype=float).reshape(len(history), -1)
    failures = np.asarray(failed, dtype=int).reshape(len(failed), -1)
    entries = []
    for r in range(best_loss.size):
        values = _host(constrain(_row(best_theta, r), start, controller))
        entries.append(
            {
                "params": {name: value.tolist() for name, value in values.items()},
                "step": int(best_step[r]),
                "loss": float(best_loss[r]),
                "loss_history": histories[:, r].tolist(),
                "failed_history": failures[:, r].tolist(),
            }
        )
    lead = int(np.argmin(best_loss))
    save_params(
        path,
        entries[lead]["params"],
        controller=type(controller).__name__,
        step=entries[lead]["step"],
        loss=entries[lead]["loss"],
        loss_history=entries[lead]["loss_history"],
        failed_history=entries[lead]["failed_history"],
        restarts=entries,
    )


def _progress(steps, enabled: bool):
    if not enabled:
        return steps
    from tqdm.auto import tqdm

    return tqdm(steps, desc="tune", file=sys.stderr, leave=False)


def _host(values: Mapping[str, Any]) -> dict[str, np.ndarray]:
    return {name: np.asarray(value) for name, value in values.items()}


def evaluate(objective: Objective, controller: AbstractController, batch, *, tol: float = 0.05) -> dict:
    """Held-out facts of `controller`: loss (of `objective`, whichever kind), converged
    fraction (members with final error `max_j |x_j(t1)| < tol`, angles wrapped by
    `system.error`; failed members count as not converged) with its 95 % Wilson interval
    `converged_fraction_ci95`, failures, quantiles of the final error, and the peak input
    `max_t |u(t)|_inf`."""
    check_positive("tol", tol)
    x0s, biases = _split_batch(batch)
    loss, members = _batch_cost(objective, controller, x0s, biases)
    failed = np.asarray(members.failed)
    errors = np.max(np.abs(np.asarray(objective.system.error(members.final_state))), axis=-1)
    errors = np.where(failed, np.inf, errors)
    peak = np.asarray(members.peak_input)[~failed]
    qs = (0.5, 0.9, 0.99)
    converged = errors < tol
    return {
        "loss": float(loss),
        "converged_fraction": statistics.fraction_of_all(converged),
        "converged_fraction_ci95": list(statistics.wilson_interval(int(converged.sum()), errors.size)),
        "tol": float(tol),
        "members": int(failed.size),
        "failed": int(failed.sum()),
        # Sample quantiles, not interpolated ones: failed members are inf.
        # (Keyed "0.5", ..., as this JSON always was.)
        "final_error_quantiles": dict(zip(map(str, qs), statistics.quantiles(errors, qs).values(), strict=True)),
        "peak_input": {"median": float(np.median(peak)), "max": float(np.max(peak))} if peak.size else None,
        "final_errors": errors.tolist(),
    }


def save_params(path: str | os.PathLike, values: Mapping[str, Any], **meta) -> None:
    """Write parameter values (and JSON-able `meta`) to `path` as JSON, atomically: a
    temporary file in the same folder, then a rename, so a reader never sees half a file."""
    document = {"format": _FORMAT, "version": 1, "params": {name: np.asarray(v).tolist() for name, v in values.items()}}
    document.update(meta)
    folder = os.path.dirname(os.path.abspath(path))
    descriptor, temporary = tempfile.mkstemp(dir=folder, prefix=".params-", suffix=".json")
    try:
        with os.fdopen(descriptor, "w") as file:
            json.dump(document, file, indent=2, allow_nan=False)
        os.replace(temporary, path)
    except BaseException:
        os.unlink(temporary)
        raise


def read_params(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """`(values by name, the rest of the document)` from a file `save_params` wrote."""
    try:
        with open(path) as file:
            document = json.load(file)
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"cannot read parameters from {os.fspath(path)!r}: {error}") from None
    if (
        not isinstance(document, dict)
        or document.get("format") != _FORMAT
        or not isinstance(document.get("params"), dict)
    ):
        raise ValueError(f"{os.fspath(path)!r} is not a fatjax parameter file (written by fatjax tune --out)")
    values = {}
    for name, value in document.pop("params").items():
        try:
            values[name] = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{os.fspath(path)!r}: parameter {name!r} must be numbers, got {value!r}") from None
    return values, document


def load_params(path: str | os.PathLike, controller: AbstractController, system: AbstractSystem) -> AbstractController:
    """`controller` with the parameter values saved in `path` (by `fatjax tune --out`).
    A file that says which controller class it was tuned for loads only into that class."""
    values, meta = read_params(path)
    where = os.fspath(path)
    saved_for = meta.get("controller", type(controller).__name__)
    if saved_for != type(controller).__name__:
        raise ValueError(f"{where!r} holds parameters of a {saved_for}, not of a {type(controller).__name__}")
    try:
        _check_names(controller, tuple(values))
    except ValueError as error:
        raise ValueError(f"{where!r}: {error}") from None
    fields = _fields(controller)
    for name, value in values.items():
        field = fields[name]
        expected = _shape(field, controller, system)
        allowed = (expected, ()) if field.shape == "state" else (expected,)
        if value.shape not in allowed:
            raise ValueError(
                f"{where!r}: parameter {name!r} must have shape {expected} "
                f"for {type(system).__name__}, got {value.shape}"
            )
        problem = field.constraint.problem(value)
        if problem is not None:
            raise ValueError(f"{where!r}: parameter {name!r} {problem}")
    dtype = jnp.result_type(float)
    return with_values(controller, {name: jnp.asarray(value, dtype) for name, value in values.items()})
