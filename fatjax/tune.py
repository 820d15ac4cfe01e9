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
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, PartitionSpec

from . import _defaults, statistics
from ._checks import as_key, check_int, check_nonnegative, check_positive
from ._engine import write_atomically
from .baselines import PolarUnicycle, ProjectedFeedback, SamsonChained
from .constraints import Tunable
from .controller import (
    AbstractController,
    FATController,
    check_tunable_names,
    smooth,
    tunable_table,
    with_values,
)
from .export import jsonable
from .loss import Objective
from .systems import AbstractSystem

__all__ = [
    "TUNABLE",
    "AbstractCallback",
    "Checkpoint",
    "EarlyStopping",
    "TuningRun",
    "Restart",
    "TuneResult",
    "constrain",
    "evaluate",
    "load_params",
    "read_params",
    "save_params",
    "tunable_values",
    "tunable",
    "tune",
    "unconstrain",
]

_FORMAT = "fatjax-params"


# fatjax's controllers and what each can tune (the CLI's help lists them). Any controller
# whose class declares a `tunables` table can be tuned; nothing else needs registering.
TUNABLE = {
    cls.__name__: tuple(cls.tunables) for cls in (FATController, ProjectedFeedback, PolarUnicycle, SamsonChained)
}


def tunable(controller: AbstractController) -> tuple[str, ...]:
    """The names of `controller`'s parameters that `tune` can move (of its gain's and its
    basis's, those of the class it has: `k` for a `ConstantGain`, `a, b, rate` for an
    `ExponentialGain`, `period` for a `Fourier` basis)."""
    return tuple(
        name
        for name, field in tunable_table(controller).items()
        if field.part is None or isinstance(getattr(controller, field.part[0]), field.part[1])
    )


def _shape(field: Tunable, controller, system: AbstractSystem) -> tuple[int, ...]:
    """The shape a parameter is tuned (and saved) in."""
    m = system.state_dim
    if field.shape == "table":
        return (controller.basis.size, m)
    if field.shape == "own":
        return tuple(jnp.shape(field.get(controller)))
    return {"state": (m,), "scalar": (), "matrix": (m, m)}[field.shape]


def tunable_values(controller: AbstractController, system: AbstractSystem, names) -> dict[str, jax.Array]:
    """The current values of the named parameters: per-state ones broadcast to `(m,)`,
    scalar ones `()`, `W` `(m, m)`, `dhat0` `(N + 1, m)`, with `None` fields filled in
    (`W = I`, `dhat0 = 0`)."""
    names = check_tunable_names(controller, names)
    fields, dtype = tunable_table(controller), jnp.result_type(float)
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
    fields = tunable_table(controller)
    return {name: fields[name].constraint.unconstrain(value) for name, value in values.items()}


def constrain(
    theta: Mapping[str, jax.Array], start: Mapping[str, jax.Array], controller: AbstractController
) -> dict[str, jax.Array]:
    """Parameter values of `controller` from unconstrained `theta`; `start` (the values
    tuning began from) says where the structural zeros of `a`, `b`, `delta` are."""
    fields = tunable_table(controller)
    return {name: fields[name].constraint.constrain(value, start.get(name)) for name, value in theta.items()}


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
    (which skips a step whose gradient is not finite: `_optimizer`)."""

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


def _check_tune_arguments(objective, steps, learning_rate, clip, optimizer, restarts, spread, callbacks) -> None:
    if not isinstance(objective, Objective):
        raise TypeError(f"objective must be a fatjax.loss.Objective, got {objective!r}")
    check_int("steps", steps, minimum=1)
    check_positive("learning_rate", learning_rate)
    if clip is not None:
        check_positive("clip", clip)
    if optimizer is not None and not isinstance(optimizer, optax.GradientTransformation):
        raise TypeError(f"optimizer must be an optax.GradientTransformation, got {optimizer!r}")
    check_int("restarts", restarts, minimum=1)
    check_positive("spread", spread)
    for callback in callbacks:
        if not isinstance(callback, AbstractCallback):
            raise TypeError(f"callbacks must be fatjax.tune callbacks (Checkpoint, EarlyStopping), got {callback!r}")


@dataclasses.dataclass
class TuningRun:
    """Where a tuning run is: what its callbacks read after every step (and a resuming
    checkpoint sets before the first). Arrays have the restarts as a leading axis."""

    theta: Any  # the unconstrained parameters the next step starts from
    best_theta: Any  # each restart's best so far
    best_loss: np.ndarray  # (R,) each restart's best batch loss (inf before its first)
    best_step: np.ndarray  # (R,)
    history: list[list[float]]  # each step's batch loss, per restart
    failed: list[list[int]]  # each step's failed members, per restart
    start: dict  # the values tuning began from (their structural zeros stay)
    controller: AbstractController  # the controller tuned (its structure, smooth shape)
    names: tuple[str, ...]

    @property
    def step(self) -> int:
        """Steps taken so far (those of a resumed run counted)."""
        return len(self.history)

    @property
    def restarts(self) -> int:
        return int(self.best_loss.size)

    def values(self, r: int) -> dict[str, np.ndarray]:
        """Restart `r`'s best parameter values, by name in the order tuned."""
        values = constrain(_row(self.best_theta, r), self.start, self.controller)
        return _host({name: values[name] for name in self.names})

    def record(self, theta, loss: np.ndarray, failed: np.ndarray) -> np.ndarray:
        """One step's losses (of `theta`, the parameters it started from); returns which
        restarts it took to a new best."""
        self.history.append(loss.tolist())
        self.failed.append(failed.tolist())
        better = loss < self.best_loss
        if better.any():
            self.best_theta = jax.tree.map(
                lambda b, t: jnp.where(jnp.reshape(better, (-1,) + (1,) * (t.ndim - 1)), t, b), self.best_theta, theta
            )
            self.best_loss = np.where(better, loss, self.best_loss)
            self.best_step = np.where(better, self.step - 1, self.best_step)
        return better


class AbstractCallback:
    """Called by `tune` around its steps: `start(run)` before the first (it may set the
    run's state: a resume), `after_step(run, better)` after each, with the restarts the
    step took to a new best; `True` from `after_step` ends the run."""

    def start(self, run: TuningRun) -> None:
        pass

    def after_step(self, run: TuningRun, better: np.ndarray) -> bool:
        return False


class EarlyStopping(AbstractCallback):
    """Stop after `patience` steps in which no restart improved its best loss (over every
    step before, a resumed run's included) by a relative `min_delta`."""

    def __init__(self, patience: int, min_delta: float = 1e-4):
        check_int("patience", patience, minimum=1)
        check_nonnegative("min_delta", min_delta)
        self.patience, self.min_delta = patience, min_delta

    def start(self, run):
        self._since = 0

    def after_step(self, run, better):
        history = np.asarray(run.history, dtype=float).reshape(run.step, run.restarts)
        loss, before = history[-1], history[:-1].min(axis=0) if run.step > 1 else np.full(run.restarts, np.inf)
        with np.errstate(invalid="ignore"):  # inf - inf before a first finite loss: not an improvement
            improved = loss < before - self.min_delta * np.abs(before)
        self._since = 0 if improved.any() else self._since + 1
        return self._since >= self.patience


class Checkpoint(AbstractCallback):
    """Keep every restart's best values and history in the JSON file `path`, rewritten
    (atomically) whenever a best improves, so that an interrupted run keeps its best
    values; its `params` are the best restart's, loadable with `load_params`. With
    `resume=True` a run starts every restart from its values and history there (the
    optimiser's own state, e.g. Adam's moments, starts afresh)."""

    def __init__(self, path: str | os.PathLike, *, resume: bool = False):
        if not isinstance(resume, bool):
            raise TypeError(f"resume must be True or False, got {resume!r}")
        self.path, self.resume = path, resume

    def start(self, run):
        if not (self.resume and os.path.exists(self.path)):
            return
        theta, history, failed = _resumed(self.path, run.names, run.restarts, run.start, run.controller)
        past = np.asarray(history, dtype=float).reshape(len(history), run.restarts)
        run.theta = run.best_theta = theta
        run.history, run.failed = history, failed
        run.best_loss = past.min(axis=0) if history else np.full(run.restarts, np.inf)
        run.best_step = past.argmin(axis=0) if history else np.zeros(run.restarts, dtype=int)

    def after_step(self, run, better):
        if better.any():
            _save_checkpoint(self.path, run)
        return False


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


def _save_checkpoint(path, run: TuningRun) -> None:
    """Every restart's best values and history; `params` (what `load_params` reads) are
    those of the restart with the lowest best loss."""
    histories = np.asarray(run.history, dtype=float).reshape(run.step, run.restarts)
    failures = np.asarray(run.failed, dtype=int).reshape(run.step, run.restarts)
    entries = [
        {
            "params": {name: value.tolist() for name, value in run.values(r).items()},
            "step": int(run.best_step[r]),
            "loss": float(run.best_loss[r]),
            "loss_history": histories[:, r].tolist(),
            "failed_history": failures[:, r].tolist(),
        }
        for r in range(run.restarts)
    ]
    lead = int(np.argmin(run.best_loss))
    save_params(
        path,
        entries[lead]["params"],
        controller=type(run.controller).__name__,
        step=entries[lead]["step"],
        loss=entries[lead]["loss"],
        loss_history=entries[lead]["loss_history"],
        failed_history=entries[lead]["failed_history"],
        restarts=entries,
    )


def tune(
    objective: Objective,
    controller: AbstractController,
    names,
    batch,
    *,
    steps: int = _defaults.TUNING_STEPS,
    optimizer: optax.GradientTransformation | None = None,
    learning_rate: float = _defaults.LEARNING_RATE,
    clip: float | None = _defaults.CLIP,
    key=None,
    restarts: int = 1,
    spread: float = _defaults.SPREAD,
    validation=None,
    callbacks=(),
    progress: bool = True,
) -> TuneResult:
    """Tune the parameters `names` (of `tunable(controller)`) of `controller` to lower `objective`.

    - `batch`: the initial states, shape `(B, m)`, or a pair `(x0s, biases)` (constant
      disturbances, shape `(B, m)`, added to the plant's own), used at every step; or a
      function `key -> batch` (e.g. `fatjax.box_batches`) called with `fold_in(batch_key,
      step)` for a fresh batch each step (keep its shape fixed: a new shape recompiles).
    - `key`: a `jax.random.key` (default `key(0)`), split into the fresh batches' key and
      the restarts' perturbations.
    - `restarts`: optimisations run side by side, vmapped in one compiled program over one
      pass of each batch (split over the local devices, as many as divide `restarts`):
      from the given values and from `restarts - 1` perturbations of them (each
      unconstrained parameter plus `spread` times standard normal noise). The winner is the
      restart with the lowest loss on `validation` (a batch as `batch` is, of other
      starts), or without one, on the first training batch.
    - `optimizer`: any `optax.GradientTransformation` (default `optax.adam(learning_rate)`),
      after gradient clipping to global norm `clip` (None: no clipping), skipping a step
      whose gradient is not finite.
    - `callbacks`: `EarlyStopping(patience, min_delta)`, `Checkpoint(path, resume=...)`, or
      your own `AbstractCallback`s, called after every step (any may end the run).
    - `progress`: a progress bar on stderr, with each restart's best loss.

    The sign robust term is tuned as `tanh` (see `fatjax.smooth`). With a fixed batch
    `final_loss` is the winner's best loss in `loss_history`; with fresh batches both
    `initial_loss` and `final_loss` are measured on the first batch.

    Returns a `TuneResult` (the tuned `controller`, its `values`, `loss_history`, every
    restart's result in `restarts`, ...). Raises `TypeError`/`ValueError` naming the argument, before
    anything compiles.

    ```python
    from fatjax.tune import tune
    setup = fatjax.paper.unicycle()
    objective = fatjax.Objective(setup.system, fatjax.Cost(), t1=1.0, n_points=5)
    x0s = fatjax.initial_states(fatjax.Box.default(setup.system), jax.random.key(1), 4)
    result = tune(objective, setup.controller, ("a", "b"), x0s, steps=2, progress=False)
    assert len(result.loss_history) == 2
    ```
    """
    callbacks = tuple(callbacks)
    _check_tune_arguments(objective, steps, learning_rate, clip, optimizer, restarts, spread, callbacks)
    names = check_tunable_names(controller, names)
    optimizer = _optimizer(optimizer, float(learning_rate), None if clip is None else float(clip))
    key = jax.random.key(0) if key is None else as_key(key)
    controller = smooth(controller)
    controller.check(objective.system)
    validation = None if validation is None else _split_batch(validation)
    batch_key, restart_key = jax.random.split(key)
    fresh = callable(batch)

    def batch_at(step):
        return _split_batch(batch(jax.random.fold_in(batch_key, step)) if fresh else batch)

    start = tunable_values(controller, objective.system, names)
    theta = _starts(unconstrain(start, controller), restart_key, restarts, spread)
    run = TuningRun(
        theta=theta,
        best_theta=theta,
        best_loss=np.full(restarts, np.inf),
        best_step=np.zeros(restarts, dtype=int),
        history=[],
        failed=[],
        start=start,
        controller=controller,
        names=names,
    )
    for callback in callbacks:
        callback.start(run)
    resumed = run.step
    stopped, skipped = _train(run, steps, optimizer, objective, batch_at, callbacks, progress)
    first_batch = batch_at(0) if fresh else None
    scores = _scores(run, objective, validation, first_batch)
    winner = int(np.argmin(np.where(np.isnan(scores), np.inf, scores)))
    if progress and restarts > 1:
        label = "validation" if validation is not None else "training"
        listed = ", ".join(f"{value:.4g}" for value in scores)
        print(f"tune: {label} loss per restart [{listed}]: restart {winner} wins", file=sys.stderr)
    return _result(run, winner, scores, skipped, stopped, validation is not None, objective, first_batch, resumed)


def _train(run: TuningRun, steps: int, optimizer, objective, batch_at, callbacks, progress: bool):
    """The optimiser's steps from `run.step` to `steps` (or until a callback stops them):
    `(stopped early, skipped steps per restart)`."""
    opt_state = jax.vmap(optimizer.init)(run.theta)
    mesh = _mesh(run.restarts)
    skipped, stopped = np.zeros(run.restarts, dtype=int), False
    bar = _progress(range(run.step, steps), progress)
    for step in bar:
        x0s, biases = batch_at(step)
        theta, opt_state, loss, failed, finite = _steps(
            run.theta, opt_state, run.start, run.controller, objective, optimizer, x0s, biases, mesh
        )
        loss, failed = np.asarray(loss, dtype=float), np.asarray(failed)
        if step == 0 and np.all(failed == x0s.shape[0]):
            # A failed rollout costs a constant penalty and has no gradient: from here the
            # loss is flat and no optimiser step can move.
            raise ValueError(
                f"every rollout of the first batch failed ({x0s.shape[0]} members, every restart): the solver ran "
                f"out of steps or diverged, so the loss is flat and tuning cannot move; raise the step budget "
                f"(options=SolveOptions(max_steps=...), --max-steps; now {objective.options.max_steps}) or "
                "shorten the horizon"
            )
        skipped += ~np.asarray(finite)
        better = run.record(run.theta, loss, failed)
        # Every callback sees every step (none is skipped because another asked to stop).
        stops = [callback.after_step(run, better) for callback in callbacks]
        run.theta = theta
        if hasattr(bar, "set_postfix"):
            best = ", ".join(f"{value:.4g}" for value in run.best_loss)
            bar.set_postfix(loss=f"{loss.min():.4g}", best=f"[{best}]", failed=int(failed.sum()))
        if any(stops):
            stopped = True
            break
    if hasattr(bar, "close"):
        bar.close()
    return stopped, skipped


def _scores(run: TuningRun, objective, validation, first_batch) -> np.ndarray:
    """What each restart's best values are judged by: the loss on the validation batch, or
    without one on the first (fresh) training batch, or its best loss on the fixed batch."""
    if validation is None and first_batch is None:
        return run.best_loss
    stack = eqx.filter_vmap(lambda t: with_values(run.controller, constrain(t, run.start, run.controller)))(
        run.best_theta
    )
    return np.asarray(_restart_costs(objective, stack, *(first_batch if validation is None else validation)), float)


def _result(run, winner, scores, skipped, stopped, validated, objective, first_batch, resumed) -> TuneResult:
    """The run packed as a `TuneResult`."""
    histories = np.asarray(run.history, dtype=float).reshape(run.step, run.restarts)
    failures = np.asarray(run.failed, dtype=int).reshape(run.step, run.restarts)
    runs = tuple(
        Restart(
            values=run.values(r),
            best_loss=float(run.best_loss[r]),
            best_step=int(run.best_step[r]),
            loss_history=histories[:, r].tolist(),
            failed_history=failures[:, r].tolist(),
            skipped_steps=int(skipped[r]),
            score=float(scores[r]),
        )
        for r in range(run.restarts)
    )
    best = with_values(run.controller, runs[winner].values)
    if first_batch is not None:
        x0s, biases = first_batch
        initial_loss = (
            float(_batch_cost(objective, with_values(run.controller, run.start), x0s, biases)[0])
            if resumed
            else runs[0].loss_history[0]
        )
        final_loss = float(_batch_cost(objective, best, x0s, biases)[0])
    else:
        initial_loss, final_loss = runs[0].loss_history[0], runs[winner].best_loss
    return TuneResult(
        controller=best,
        values=runs[winner].values,
        initial_loss=initial_loss,
        final_loss=final_loss,
        loss_history=runs[winner].loss_history,
        failed_history=runs[winner].failed_history,
        best_step=runs[winner].best_step,
        steps=run.step,
        stopped_early=stopped,
        skipped_steps=runs[winner].skipped_steps,
        restarts=runs,
        winner=winner,
        validated=validated,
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
        "final_error_quantiles": dict(zip(map(str, qs), statistics.quantiles(errors, qs).values(), strict=True)),
        "peak_input": {"median": float(np.median(peak)), "max": float(np.max(peak))} if peak.size else None,
        "final_errors": errors.tolist(),
    }


def save_params(path: str | os.PathLike, values: Mapping[str, Any], **meta) -> None:
    """Write parameter values (and JSON-able `meta`) to `path` as JSON, atomically: a
    temporary file in the same folder, then a rename, so a reader never sees half a file.
    A non-finite number in `meta` (a failed member's inf final error) is written as null;
    a non-finite parameter value raises `ValueError`."""
    document = {"format": _FORMAT, "version": 1, "params": {name: np.asarray(v).tolist() for name, v in values.items()}}
    document.update(jsonable(meta))
    text = json.dumps(document, indent=2, allow_nan=False)
    write_atomically(os.fspath(path), lambda file: file.write(text.encode()))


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
        check_tunable_names(controller, tuple(values))
    except ValueError as error:
        raise ValueError(f"{where!r}: {error}") from None
    fields = tunable_table(controller)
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
