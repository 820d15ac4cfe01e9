"""Figures of a Monte-Carlo study (`fatjax.montecarlo`): where the controller brings every
state within `tol`, how close it gets, and when."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import LogNorm

from .rollout import _axes

__all__ = ["convergence", "final_histogram", "region_of_attraction", "settling_times", "study_overview"]


def _converged_label(result) -> str:
    """ "12.8 % (95 % CI 11.4-14.3 %)": the converged fraction (over successful members)
    with its Wilson interval."""
    low, high = result.converged_fraction_ci95
    return f"{100 * result.converged_fraction:.1f} % (95 % CI {100 * low:.1f}-{100 * high:.1f} %)"


def _final_error(result) -> np.ndarray:
    """`max_j |x_j(t1)|` per member, angles wrapped (nan for failed members)."""
    error = np.max(result.final_error, axis=1)
    return np.where(result.successful, error, np.nan)


def region_of_attraction(result, states=(0, 1), *, color: str = "final", shape=None, ax=None):
    """Initial states over two of their coordinates, coloured by `max_j |x_j(t1)|`
    (`color="final"`, log scale, the `tol` level outlined) or by settling time
    (`color="settling"`, never-settled members grey); failed members are marked with x.

    With `shape=(rows, columns)` (a `Grid` study; member `i` at row `i // columns`) the
    members are drawn as a map of cells, otherwise as a scatter.
    """
    if color not in ("final", "settling"):
        raise ValueError(f"color must be 'final' or 'settling', got {color!r}")
    (axis,) = _axes(ax, 1)
    i, j = states
    ok = result.successful
    if color == "final":
        values = _final_error(result)
        positive = values[np.isfinite(values) & (values > 0)]
        norm = LogNorm(vmin=positive.min(), vmax=positive.max()) if positive.size else None
        label = "max_j |x_j(t1)|"
    else:
        values = np.where(ok & np.isfinite(result.settling_time), result.settling_time, np.nan)
        norm, label = None, "settling time [s]"
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.75")
    if shape is not None:
        rows, columns = shape
        if rows * columns != result.n:
            raise ValueError(f"shape {tuple(shape)} has {rows * columns} cells, the study has {result.n} members")
        x = result.x0[:, i].reshape(rows, columns)[:, 0]
        y = result.x0[:, j].reshape(rows, columns)[0, :]
        image = axis.pcolormesh(
            x, y, np.ma.masked_invalid(values.reshape(rows, columns).T), cmap=cmap, norm=norm, shading="nearest"
        )
        if color == "final" and norm is not None and norm.vmin < result.tol < norm.vmax:
            axis.contour(x, y, values.reshape(rows, columns).T, levels=[result.tol], colors="white", linewidths=1.0)
    else:
        image = axis.scatter(
            result.x0[:, i],
            result.x0[:, j],
            c=np.ma.masked_invalid(values),
            cmap=cmap,
            norm=norm,
            s=8,
            plotnonfinite=True,
        )
    if np.any(~ok):
        axis.scatter(
            result.x0[~ok, i], result.x0[~ok, j], marker="x", color="red", s=24, label=f"failed ({int(np.sum(~ok))})"
        )
        axis.legend(loc="upper right", fontsize="small")
    axis.figure.colorbar(image, ax=axis, label=label)
    axis.set_xlabel(f"{result.state_names[i]}(0)")
    axis.set_ylabel(f"{result.state_names[j]}(0)")
    axis.set_title(f"region of attraction\n{_converged_label(result)} within {result.tol:g} at t1", fontsize="medium")
    return axis


def final_histogram(result, ax=None):
    """Histograms of `|x_j(t1)|` per state over successful members (log scale), `tol` marked."""
    (axis,) = _axes(ax, 1)
    final = result.final_error[result.successful]
    tiny = np.finfo(float).tiny
    floor = max(np.min(final[final > 0], initial=result.tol) / 2, tiny)
    edges = np.logspace(np.log10(floor), np.log10(max(final.max(initial=result.tol), result.tol) * 2), 41)
    for index, name in enumerate(result.state_names):
        axis.hist(np.maximum(final[:, index], floor), bins=edges, histtype="step", label=name)
    axis.axvline(result.tol, color="black", ls="--", lw=1, label=f"tol = {result.tol:g}")
    axis.set_xscale("log")
    axis.set_xlabel("|x_j(t1)|")
    axis.set_ylabel("members")
    axis.set_title("final error per state")
    axis.legend(loc="best", fontsize="small")
    return axis


def convergence(result, ax=None):
    """Fraction of successful members within `tol` at each time, with its 95 % Wilson band
    (`result.convergence_fraction_ci95`), and the fraction that has settled (stays within
    `tol` to `t1`) by each time. The title gives the converged fraction at `t1` with its
    interval."""
    (axis,) = _axes(ax, 1)
    settling = result.settling_time[result.successful]
    settled = (
        np.mean(settling[None, :] <= result.ts[:, None], axis=1) if settling.size else np.full(result.ts.shape, np.nan)
    )
    band = result.convergence_fraction_ci95
    (line,) = axis.plot(result.ts, result.convergence_fraction, label="within tol at t")
    axis.fill_between(
        result.ts, band[:, 0], band[:, 1], color=line.get_color(), alpha=0.25, lw=0, label="95 % interval"
    )
    axis.plot(result.ts, settled, ls="--", label="settled by t")
    axis.set_ylim(-0.02, 1.02)
    axis.set_xlabel("t [s]")
    axis.set_ylabel("fraction of members")
    axis.set_title(f"max_j |x_j| < {result.tol:g}: {_converged_label(result)} at t1", fontsize="medium")
    axis.legend(loc="best", fontsize="small")
    return axis


def settling_times(result, ax=None):
    """Distribution of settling times over successful members; those never settled by
    `t1` are counted in the title."""
    (axis,) = _axes(ax, 1)
    settling = result.settling_time[result.successful]
    finite = settling[np.isfinite(settling)]
    # Settling times sit on the save grid: bins of whole grid cells avoid aliasing.
    step = result.ts[1] - result.ts[0]
    edges = np.append(result.ts, result.ts[-1] + step)[:: max(1, result.ts.size // 50)] - step / 2
    axis.hist(finite, bins=edges)
    axis.set_xlim(0.0, result.t1)
    axis.set_xlabel("settling time [s]")
    axis.set_ylabel("members")
    axis.set_title(f"settling time ({settling.size - finite.size} of {settling.size} never settle)")
    return axis


def study_overview(result, *, states=(0, 1), shape=None):
    """The four figures above on one 2x2 figure; returns the figure."""
    figure, axes = plt.subplots(2, 2, figsize=(11, 8), constrained_layout=True)
    region_of_attraction(result, states, shape=shape, ax=axes[0, 0])
    final_histogram(result, ax=axes[0, 1])
    convergence(result, ax=axes[1, 0])
    settling_times(result, ax=axes[1, 1])
    return figure
