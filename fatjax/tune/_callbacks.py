"""What a tuning run is while it runs (`TuningRun`) and the callbacks that read it after
every step: `EarlyStopping`, and `Checkpoint`, which keeps every restart's best values in a
parameter file and resumes from one."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_int, check_nonnegative
from ..controller import AbstractController
from ._files import read_params, save_params
from ._params import constrain, unconstrain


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
        values = constrain(jax.tree.map(lambda leaf: leaf[r], self.best_theta), self.start, self.controller)
        return {name: np.asarray(values[name]) for name in self.names}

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

    def histories(self) -> tuple[np.ndarray, np.ndarray]:
        """`(loss, failed members)` of every step so far, shape `(steps, restarts)` each."""
        losses = np.asarray(self.history, dtype=float).reshape(self.step, self.restarts)
        return losses, np.asarray(self.failed, dtype=int).reshape(self.step, self.restarts)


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
        history, _ = run.histories()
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
    where = os.fspath(checkpoint)
    # A checkpoint cut short (a kill mid-write cannot do it: writes are atomic, but a full
    # disk or a bad copy can) is lost progress, not lost work: say how to go on.
    start_over = "delete it (or tune without resume) to start over"
    try:
        values, meta = read_params(checkpoint)
    except ValueError as error:
        raise ValueError(f"{error}; {start_over}") from None
    saved = meta.get("restarts") or [{"params": values, **meta}]
    if not isinstance(saved, list) or not all(isinstance(entry, dict) for entry in saved):
        raise ValueError(f"checkpoint {where!r} is damaged (its restarts are not entries of parameters); {start_over}")
    if len(saved) != restarts:
        raise ValueError(f"checkpoint {where!r} holds {len(saved)} restarts, not the {restarts} asked for")
    thetas, histories, failed = [], [], []
    for entry in saved:
        try:
            entry_values = {name: np.asarray(value, dtype=float) for name, value in entry["params"].items()}
        except (AttributeError, KeyError, TypeError, ValueError):
            raise ValueError(f"checkpoint {where!r} is damaged (a restart's parameters); {start_over}") from None
        if set(entry_values) != set(names):
            raise ValueError(
                f"checkpoint {where!r} holds {sorted(entry_values)}, not the parameters tuned here {sorted(names)}"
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
    histories, failures = run.histories()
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
