"""An animated rollout on the plane: the body moving along its trace, saved as a GIF.

A plant with a heading (the unicycle) is drawn as a triangle pointing where it heads; the
rolling ball as a circle with a marker for its spin `psi`; any other plant as a dot.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.patches import Circle, Polygon

from .._plants import RollingBall
from .rollout import _heading, _label

__all__ = ["animate"]

_TRIANGLE = np.array([[1.0, 0.0], [-0.6, 0.55], [-0.6, -0.55]])  # a body pointing along +x


def _rotated(points, angle):
    c, s = np.cos(angle), np.sin(angle)
    return points @ np.array([[c, s], [-s, c]])


def animate(rollout, system, path=None, *, frames: int = 60, fps: int = 15, dpi: int = 80, ax=None) -> FuncAnimation:
    """Animate `rollout` on the plane of its first two states; save a GIF to `path` if given
    (with Pillow). Frames are evenly spaced in time, so the speed on screen is the robot's.

    Returns the `FuncAnimation` (its figure is `animation._fig`); in a notebook, show the
    saved GIF, or `IPython.display.HTML(animation.to_jshtml())`.
    """
    if ax is None:
        fig, ax = plt.subplots(figsize=(4.6, 4.2), constrained_layout=True)
    fig = ax.figure
    xs, ts = np.asarray(rollout.xs), np.asarray(rollout.ts)
    finite = np.all(np.isfinite(xs), axis=1)
    xs, ts = xs[finite], ts[finite]
    xy = xs[:, :2]
    angle, heading_label = _heading(system, xs)
    extent = max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1]), 1e-9)
    size = 0.06 * extent

    ax.plot(xy[:, 0], xy[:, 1], color="0.85", lw=1.0, zorder=1)
    (trail,) = ax.plot([], [], color="C0", lw=1.5, zorder=2)
    ax.plot(*xy[0], "o", color="C2", ms=5, label="start", zorder=2)
    marker = None
    if isinstance(system, RollingBall):
        radius = float(system.radius)
        to_scale = radius <= 2 * size
        body = Circle(
            tuple(xy[0]),
            radius if to_scale else size,
            fc="C1",
            ec="k",
            alpha=0.8,
            zorder=3,
            label="ball" + ("" if to_scale else " (not to scale)"),
        )
        (marker,) = ax.plot([], [], color="k", lw=2, zorder=4, label=heading_label)
    elif angle is not None:
        body = Polygon(xy[0] + size * _TRIANGLE, closed=True, fc="C1", ec="k", zorder=3, label=heading_label)
    else:
        body = Circle(tuple(xy[0]), size / 2, fc="C1", ec="k", zorder=3, label="state")
    ax.add_patch(body)
    clock = ax.text(0.03, 0.95, "", transform=ax.transAxes, va="top")
    margin = 0.12 * extent
    ax.set_xlim(xy[:, 0].min() - margin, xy[:, 0].max() + margin)
    ax.set_ylim(xy[:, 1].min() - margin, xy[:, 1].max() + margin)
    ax.set_aspect("equal")
    ax.set_xlabel(_label(system.state_names[0], system.state_units[0]))
    ax.set_ylabel(_label(system.state_names[1], system.state_units[1]))
    ax.set_title(f"{type(system).__name__}: rollout")
    ax.legend(loc="lower right", fontsize="small")
    picks = np.linspace(0, len(xs) - 1, max(int(frames), 2)).round().astype(int)

    def draw(k):
        i = picks[k]
        trail.set_data(xy[: i + 1, 0], xy[: i + 1, 1])
        clock.set_text(f"t = {ts[i]:.2f} s")
        if isinstance(body, Circle):
            body.center = tuple(xy[i])
        else:
            body.set_xy(xy[i] + size * _rotated(_TRIANGLE, angle[i]))
        if marker is not None:
            tip = xy[i] + body.radius * np.array([np.cos(angle[i]), np.sin(angle[i])])
            marker.set_data([xy[i, 0], tip[0]], [xy[i, 1], tip[1]])
        return trail, clock, body

    animation = FuncAnimation(fig, draw, frames=len(picks), interval=1000 / fps, blit=False)
    if path is not None:
        animation.save(path, writer=PillowWriter(fps=fps), dpi=dpi)
    return animation
