"""Figures of one rollout: states and inputs over time, the trace on the plane, `dhat`."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from ..systems import RollingBall

__all__ = ["dhat", "inputs", "overview", "states", "trace"]


def _axes(ax, count: int = 1, width: float = 6.0):
    if ax is not None:
        return list(np.atleast_1d(ax))
    _, axes = plt.subplots(1, count, figsize=(width * count / (1 + 0.4 * (count - 1)), 3.6), squeeze=False, constrained_layout=True)
    return list(axes[0])


def _label(name: str, unit: str) -> str:
    return f"{name} [{unit}]" if unit else name


def _unit_groups(units):
    """Indices grouped by unit, in first-seen order: positions apart from angles."""
    groups: dict[str, list[int]] = {}
    for index, unit in enumerate(units):
        groups.setdefault(unit, []).append(index)
    return list(groups.items())


def _series(ax, ts, values, names, units, title):
    for index, name in enumerate(names):
        ax.plot(ts, values[:, index], label=name)
    ax.axhline(0.0, color="0.6", lw=0.8, zorder=0)
    ax.set_xlabel("t [s]")
    common = set(units)
    ax.set_ylabel(f"[{units[0]}]" if len(common) == 1 and units[0] else "value")
    ax.set_title(title)
    ax.legend(loc="best", fontsize="small")


def states(rollout, system, ax=None):
    """States over time, one panel per unit (positions left, angles right, as in Figs. 2a, 4a)."""
    groups = _unit_groups(system.state_units)
    axes = _axes(ax, len(groups))
    xs, ts = np.asarray(rollout.xs), np.asarray(rollout.ts)
    for axis, (unit, indices) in zip(axes, groups):
        names = [system.state_names[i] for i in indices]
        _series(axis, ts, xs[:, indices], names, [unit] * len(indices), "states: " + ", ".join(names))
    return axes


def inputs(rollout, system, ax=None):
    """Plant inputs `u = G* u*` over time (Figs. 2b, 4b)."""
    (axis,) = _axes(ax, 1)
    _series(axis, np.asarray(rollout.ts), np.asarray(rollout.us), system.input_names, system.input_units, "inputs")
    return axis


def trace(rollout, system, ax=None, arrows: int = 12):
    """The path on the plane (Figs. 2c, 4c): the first two states, with heading arrows for a
    plant whose third state is its heading, and an orientation marker for the ball."""
    (axis,) = _axes(ax, 1, width=4.6)
    xs = np.asarray(rollout.xs)
    finite = np.all(np.isfinite(xs), axis=1)
    xs = xs[finite]
    axis.plot(xs[:, 0], xs[:, 1], color="C0", lw=1.5)
    axis.plot(*xs[0, :2], "o", color="C2", label="start")
    axis.plot(*xs[-1, :2], "s", color="C3", label="end")
    picks = np.linspace(0, len(xs) - 1, min(arrows, len(xs))).astype(int)
    scale = max(np.ptp(xs[:, 0]), np.ptp(xs[:, 1]), 1e-9) * 0.06
    if isinstance(system, RollingBall):
        angle = xs[picks, 4]  # psi: the ball's spin about the vertical
        label = "orientation (psi)"
    elif system.state_dim >= 3 and system.state_units[2] == "rad":
        angle = xs[picks, 2]
        label = "heading"
    else:
        angle = None
    if angle is not None:
        axis.quiver(xs[picks, 0], xs[picks, 1], scale * np.cos(angle), scale * np.sin(angle), angles="xy",
                    scale_units="xy", scale=1, width=0.004, color="C1", label=label)
    axis.set_xlabel(_label(system.state_names[0], system.state_units[0]))
    axis.set_ylabel(_label(system.state_names[1], system.state_units[1]))
    axis.set_aspect("equal", adjustable="datalim")
    axis.set_title("trace on the plane")
    axis.legend(loc="best", fontsize="small")
    return axis


def dhat(rollout, system, ax=None):
    """The adapted parameters `dhat_i` over time, one line per (i, state)."""
    (axis,) = _axes(ax, 1)
    values = np.asarray(rollout.dhat)
    ts = np.asarray(rollout.ts)
    for i in range(values.shape[1]):
        for j, name in enumerate(system.state_names):
            axis.plot(ts, values[:, i, j], lw=1, color=f"C{j}", alpha=1.0 - 0.6 * i / max(values.shape[1] - 1, 1),
                      label=name if i == 0 else None)
    axis.set_xlabel("t [s]")
    axis.set_ylabel(r"$\hat d_i$")
    axis.set_title(r"adapted parameters $\hat d_i$ (fainter: higher i)")
    axis.legend(loc="best", fontsize="small")
    return axis


def overview(rollout, system):
    """One figure: states (one panel per unit), inputs, and the trace on the plane."""
    groups = len(_unit_groups(system.state_units))
    fig, axes = plt.subplots(1, groups + 2, figsize=(4.2 * (groups + 2), 3.6), constrained_layout=True)
    states(rollout, system, ax=axes[:groups])
    inputs(rollout, system, ax=axes[groups])
    trace(rollout, system, ax=axes[groups + 1])
    return fig
