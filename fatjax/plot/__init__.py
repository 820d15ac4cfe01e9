"""Figures (matplotlib). The only part of fatjax that imports matplotlib; `import fatjax`
does not import this package, so `import fatjax.plot` (or `from fatjax import plot`)
when you want figures.

Every function draws into `ax=` when given one (or makes a new figure) and returns the
axes it drew on, so figures compose."""

from .rollout import dhat, inputs, overview, states, trace

__all__ = ["dhat", "inputs", "overview", "states", "trace"]
