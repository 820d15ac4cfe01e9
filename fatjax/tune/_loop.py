"""The tuning loop: `tune` checks its arguments, starts every restart, steps them (asking
the callbacks after each step), judges each restart's best values on the validation batch
and returns the winner's as a `TuneResult`, with every restart's own `Restart`."""

from __future__ import annotations

import dataclasses
import sys

import equinox as eqx
import jax
import numpy as np
import optax

from .. import _defaults
from .._checks import as_key, check_int, check_positive
from ..controller import AbstractController, check_tunable_names, smooth, with_values
from ..loss import Objective
from ._callbacks import AbstractCallback, TuningRun
from ._evaluate import _batch_cost, split_batch
from ._params import constrain, tunable_values, unconstrain
from ._step import _restart_costs, _steps, optimizer_for, restart_mesh, starts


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
    optimizer = optimizer_for(optimizer, float(learning_rate), None if clip is None else float(clip))
    key = jax.random.key(_defaults.SEED) if key is None else as_key(key)
    controller = smooth(controller)
    controller.check(objective.system)
    validation = None if validation is None else split_batch(validation)
    batch_key, restart_key = jax.random.split(key)
    fresh = callable(batch)

    def batch_at(step):
        return split_batch(batch(jax.random.fold_in(batch_key, step)) if fresh else batch)

    start = tunable_values(controller, objective.system, names)
    theta = starts(unconstrain(start, controller), restart_key, restarts, spread)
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
    mesh = restart_mesh(run.restarts)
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
    histories, failures = run.histories()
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
