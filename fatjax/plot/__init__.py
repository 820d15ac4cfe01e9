"""Figures (matplotlib). The only part of fatjax that imports matplotlib; `import fatjax`
does not import this package, so `import fatjax.plot` (or `from fatjax import plot`)
when you want figures.

Every function draws into `ax=` when given one (or makes a new figure) and returns the
axes it drew on, so figures compose."""

from .animation import animate
from .montecarlo import convergence, final_histogram, region_of_attraction, settling_times, study_overview
from .rollout import dhat, inputs, overview, states, trace
from .tuning import final_errors, loss_curve
from .worst_case import search_progress, worst_case_overview

__all__ = [
    "animate",
    "convergence",
    "dhat",
    "final_errors",
    "final_histogram",
    "inputs",
    "loss_curve",
    "overview",
    "region_of_attraction",
    "search_progress",
    "settling_times",
    "states",
    "study_overview",
    "trace",
    "worst_case_overview",
]
