"""Figures of a tuning run: the loss curve, and final errors before and after."""

from __future__ import annotations

import numpy as np

from .rollout import _axes

__all__ = ["final_errors", "loss_curve"]


def loss_curve(history, ax=None, *, label: str | None = None):
    """The batch loss at each optimiser step (`TuneResult.loss_history`), log scale, with
    the best so far as a dashed line."""
    (axis,) = _axes(ax, 1)
    losses = np.asarray(history, dtype=float)
    steps = np.arange(losses.size)
    line = axis.plot(steps, losses, label=label or "batch loss")[0]
    axis.plot(steps, np.minimum.accumulate(losses), ls="--", color=line.get_color(), alpha=0.7, label="best so far")
    axis.set_yscale("log")
    axis.set_xlabel("step")
    axis.set_ylabel("loss")
    axis.set_title("tuning")
    axis.legend(loc="best", fontsize="small")
    return axis


def final_errors(errors: dict, ax=None, *, tol: float | None = None):
    """Empirical distribution of the final error `max_j |x_j(t1)|`, one curve per entry
    of `errors` (name -> per-member errors, e.g. `evaluate(...)["final_errors"]`; failed
    members are `inf` and keep the curve below 1). `tol` marks the convergence threshold."""
    (axis,) = _axes(ax, 1)
    for name, values in errors.items():
        values = np.sort(np.asarray(values, dtype=float))
        fraction = np.arange(1, values.size + 1) / values.size
        finite = np.isfinite(values)
        axis.step(values[finite], fraction[finite], where="post", label=name)
    if tol is not None:
        axis.axvline(tol, color="0.5", lw=0.8, ls=":", label=f"tol = {tol:g}")
    axis.set_xscale("log")
    axis.set_xlabel("max_j |x_j(t1)|")
    axis.set_ylabel("fraction of initial states")
    axis.set_ylim(0, 1)
    axis.set_title("final error, held out")
    axis.legend(loc="best", fontsize="small")
    return axis
