"""Figures of one rollout: states and inputs over time, the trace on the plane, `dhat`."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from .._plants import RollingBall

__all__ = ["dhat", "inputs", "overview", "states", "trace"]

# What a quantity measured in a unit is, for axis labels: "position [m]" reads better than "[m]".
_QUANTITIES = {"m": "position", "rad": "angle", "m/s": "velocity", "rad/s": "angular velocity"}
_LINESTYLES = ("-", "--", ":", "-.")


def _axes(ax, count: int = 1, width: float = 6.0):
    if ax is not None:
        return list(np.atleast_1d(ax))
    _, axes = plt.subplots(
        1, count, figsize=(width * count / (1 + 0.4 * (count - 1)), 3.6), squeeze=False, constrained_layout=True
    )
    return list(axes[0])


def _label(name: str, unit: str) -> str:
    return f"{name} [{unit}]" if unit else name


def _unit_groups(units):
    """Indices grouped by unit, in first-seen order: positions apart from angles."""
    groups: dict[str, list[int]] = {}
    for index, unit in enumerate(units):
        groups.setdefault(unit, []).append(index)
    return list(groups.items())


def _series(ax, ts, values, names, units, title, *, log=False):
    """Lines over time. One unit: it goes on the y label; several: each name carries its own."""
    single = len(set(units)) == 1
    for index, (name, unit) in enumerate(zip(names, units)):
        ax.plot(ts, np.abs(values[:, index]) if log else values[:, index], label=name if single else _label(name, unit))
    if log:
        ax.set_yscale("log")
    else:
        ax.axhline(0.0, color="0.6", lw=0.8, zorder=0)
    ax.set_xlabel("t [s]")
    quantity = _QUANTITIES.get(units[0], "value") if single else "value (units in legend)"
    if log:
        quantity = f"|{quantity}|"
    ax.set_ylabel(_label(quantity, units[0]) if single else quantity)
    ax.set_title(title)
    ax.legend(loc="best", fontsize="small")


def states(rollout, system, ax=None, *, log: bool = False):
    """States over time, one panel per unit (positions left, angles right, as in Figs. 2a, 4a).

    `log=True` draws `|x_j(t)|` on a log scale: where a state stalls at a residual instead
    of decaying, it shows as a flat line.
    """
    groups = _unit_groups(system.state_units)
    axes = _axes(ax, len(groups))
    xs, ts = np.asarray(rollout.xs), np.asarray(rollout.ts)
    for axis, (unit, indices) in zip(axes, groups):
        names = [system.state_names[i] for i in indices]
        _series(axis, ts, xs[:, indices], names, [unit] * len(indices), "states: " + ", ".join(names), log=log)
    return axes


def inputs(rollout, system, ax=None):
    """Plant inputs `u = G* u*` over time (Figs. 2b, 4b)."""
    (axis,) = _axes(ax, 1)
    _series(
        axis, np.asarray(rollout.ts), np.asarray(rollout.us), system.input_names, system.input_units, "inputs u = G* u*"
    )
    return axis


def _heading(system, xs):
    """The angle to draw as a body's heading on the plane, with its name, or `(None, None)`:
    the ball's spin `psi` about the vertical, a plant's third state when it is an angle."""
    if isinstance(system, RollingBall):
        return xs[..., 4], "orientation psi"
    if system.state_dim >= 3 and system.state_units[2] == "rad":
        return xs[..., 2], f"heading {system.state_names[2]}"
    return None, None


def _along_path(xy, count: int) -> np.ndarray:
    """Indices of `count` points evenly spaced in arc length (not in time: the robot covers
    most of its path early, and evenly timed marks would pile up at the end)."""
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    if arc[-1] <= 0:
        return np.zeros(1, int)
    return np.unique(np.searchsorted(arc, np.linspace(0.0, arc[-1], count)).clip(0, len(xy) - 1))


def trace(rollout, system, ax=None, arrows: int = 12):
    """The path on the plane (Figs. 2c, 4c): the first two states, with heading arrows for a
    plant whose third state is its heading, and an orientation marker for the ball."""
    (axis,) = _axes(ax, 1, width=4.6)
    xs = np.asarray(rollout.xs)
    xs = xs[np.all(np.isfinite(xs), axis=1)]
    axis.plot(
        xs[:, 0], xs[:, 1], color="C0", lw=1.5, label="contact path" if isinstance(system, RollingBall) else "path"
    )
    axis.plot(*xs[0, :2], "o", color="C2", label="start")
    axis.plot(*xs[-1, :2], "s", color="C3", label="end")
    angle, label = _heading(system, xs)
    if angle is not None and arrows > 0:
        picks = _along_path(xs[:, :2], arrows)
        scale = max(np.ptp(xs[:, 0]), np.ptp(xs[:, 1]), 1e-9) * 0.07
        axis.quiver(
            xs[picks, 0],
            xs[picks, 1],
            scale * np.cos(angle[picks]),
            scale * np.sin(angle[picks]),
            angles="xy",
            scale_units="xy",
            scale=1,
            width=0.005,
            color="C1",
            label=label,
            zorder=3,
        )
    axis.set_xlabel(_label(system.state_names[0], system.state_units[0]))
    axis.set_ylabel(_label(system.state_names[1], system.state_units[1]))
    axis.set_aspect("equal", adjustable="datalim")
    axis.set_title("trace on the plane")
    axis.legend(loc="best", fontsize="small")
    return axis


def dhat(rollout, system, ax=None):
    """The adapted parameters `dhat_i` (eq. 11) over time: one colour per state, one line
    style per basis function `i`. A state that stalls at a residual makes its `dhat_i`
    drift like `t^(i+1)`: the adaptation keeps integrating the error it cannot remove."""
    (axis,) = _axes(ax, 1)
    values = np.asarray(rollout.dhat)
    ts = np.asarray(rollout.ts)
    for i in range(values.shape[1]):
        for j, name in enumerate(system.state_names):
            axis.plot(
                ts,
                values[:, i, j],
                lw=1.2,
                color=f"C{j}",
                ls=_LINESTYLES[i % len(_LINESTYLES)],
                label=name if i == 0 else None,
            )
    for i in range(min(values.shape[1], len(_LINESTYLES))):
        axis.plot([], [], color="0.3", ls=_LINESTYLES[i], label=f"i = {i}")
    axis.axhline(0.0, color="0.6", lw=0.8, zorder=0)
    axis.set_xlabel("t [s]")
    axis.set_ylabel(r"$\hat d_{i,j}$ (units of $\dot x_j / \psi_i$)")
    axis.set_title(r"adapted parameters $\hat d_i$")
    axis.legend(loc="best", fontsize="small", ncol=2)
    return axis


def overview(rollout, system, *, extra_panels: int = 0):
    """One figure: states (one panel per unit), inputs, and the trace on the plane, then
    `extra_panels` empty panels for the caller to draw into (`fig.axes[-extra_panels:]`)."""
    groups = len(_unit_groups(system.state_units))
    panels = groups + 2 + extra_panels
    fig, axes = plt.subplots(1, panels, figsize=(4.2 * panels, 3.6), constrained_layout=True)
    states(rollout, system, ax=axes[:groups])
    inputs(rollout, system, ax=axes[groups])
    trace(rollout, system, ax=axes[groups + 1])
    return fig
