"""Figures of a worst-case search: how the worst final error grew with the rollouts spent,
against random sampling, and the worst trajectory found."""

from __future__ import annotations

import numpy as np

from .rollout import _axes, overview

__all__ = ["search_progress", "worst_case_overview"]


def search_progress(result, ax=None):
    """The worst final error found against the rollouts used (`fatjax.WorstCaseResult`):
    the search (exploration, then one point a compass step) and, when compared, random
    sampling of the same stream. A curve still rising at its end says that more budget
    would help (`result.late_gain`)."""
    (axis,) = _axes(ax, 1)
    search = result.search
    axis.plot(search.best_so_far_evaluations, search.best_so_far, "o-", ms=3, label=f"search ({search.starts} starts)")
    if result.random is not None:
        axis.step(result.random.best_so_far_evaluations, result.random.best_so_far, where="post", label="uniform draws")
    axis.axvline(search.exploration, color="0.6", lw=0.8, ls=":", label="end of exploration")
    values = np.concatenate([search.best_so_far, [] if result.random is None else result.random.best_so_far])
    if np.all(values[np.isfinite(values)] > 0):
        axis.set_yscale("log")
    axis.set_xlabel("rollouts")
    axis.set_ylabel(r"worst $\max_j |e_j(t_1)|$ so far")
    title = f"worst case: {result.final_error:.4g} (by {result.found_by})"
    if result.sensitive:
        title += f"\nsensitive: {result.tight_final_error:.4g} at 100x tighter tolerances"
    axis.set_title(title)
    axis.legend(loc="best", fontsize="small")
    return axis


def worst_case_overview(result, rollout=None):
    """One figure: the worst trajectory's states (one panel per unit), inputs and trace,
    and the search's progress. `rollout` defaults to `result.rollout()`."""
    fig = overview(result.rollout() if rollout is None else rollout, result.system, extra_panels=1)
    search_progress(result, ax=fig.axes[-1])
    return fig
