"""Several controllers on one plant from the same initial states, side by side.

`compare(system, {"fat": ..., "polar": ...}, x0s, t1)` simulates every controller from
every row of `x0s` (one `vmap`ped `simulate` per controller) and reduces each batch to a
`Summary`: the fraction that converged, quantiles of the final error, the median settling
time and peak input, and the solver's steps.

The error of a state is `|x|_inf` of `system.error(x)`, every state whose unit is `rad`
wrapped into `[-pi, pi)`: a unicycle parked at heading `2 pi` is parked, and the polar law
(`fatjax.PolarUnicycle`) reaches its heading only modulo `2 pi`. A member whose solve
failed (result code not 0) or whose state is not finite counts as not converged, is
counted in `failed`, and is kept out of every other statistic.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_finite, check_int, check_positive
from .controller import AbstractController
from .simulate import Rollout, simulate
from .systems import AbstractSystem

__all__ = ["QUANTILES", "Summary", "compare", "state_error", "summarize"]

QUANTILES = (0.5, 0.9, 1.0)  # of the final error, over the members that did not fail


class Summary(NamedTuple):
    """One controller's batch, reduced (plain floats; `nan` where no member qualifies)."""

    count: int  # members run
    failed: int  # solver failures or non-finite states
    converged: float  # fraction of all members with final error < tol
    final_error: tuple[float, ...]  # quantiles QUANTILES of the final error
    settling_time: float  # median over converged members of the time after which error < tol
    peak_input: float  # median over non-failed members of max_t |u(t)|_inf (at the saved times)
    steps: float  # mean solver steps per rollout


def state_error(system: AbstractSystem, xs) -> np.ndarray:
    """`|x|_inf` over the last axis of `xs`, of `system.error` (angles wrapped to `[-pi, pi)`)."""
    return np.max(np.abs(np.asarray(system.error(xs))), axis=-1)


def summarize(system: AbstractSystem, rollouts: Rollout, tol: float = 1e-2) -> Summary:
    """Reduce a batch of rollouts (leading axis: members) to a `Summary`.

    Settling time is the first saved time from which the error stays below `tol` to `t1`.
    """
    check_positive("tol", tol)
    ts = np.asarray(rollouts.ts)
    error = state_error(system, rollouts.xs)  # (members, T)
    us = np.asarray(rollouts.us)
    ok = (np.asarray(rollouts.result) == 0) & np.all(np.isfinite(error), axis=-1) & np.all(np.isfinite(us), axis=(-2, -1))
    below = (error < tol) & ok[:, None]
    # below from index k on: a reversed running AND along time.
    settled = np.flip(np.logical_and.accumulate(np.flip(below, axis=-1), axis=-1), axis=-1)
    converged = settled[:, -1]
    settle_index = np.argmax(settled, axis=-1)
    settling = np.take_along_axis(ts, settle_index[:, None], axis=-1)[:, 0]
    peak = np.max(np.abs(us), axis=(-2, -1))

    def median(values, mask):
        return float(np.median(values[mask])) if np.any(mask) else float("nan")

    final = error[ok, -1]
    return Summary(
        count=int(ok.shape[0]),
        failed=int(np.sum(~ok)),
        converged=float(np.mean(converged)),
        final_error=tuple(float(q) for q in np.quantile(final, QUANTILES)) if final.size else (float("nan"),) * len(QUANTILES),
        settling_time=median(settling, converged),
        peak_input=median(peak, ok),
        steps=float(np.mean(np.asarray(rollouts.num_steps))),
    )


def compare(
    system: AbstractSystem,
    controllers: Mapping[str, AbstractController],
    x0s,
    t1,
    *,
    tol: float = 1e-2,
    n_points: int = 201,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    max_steps: int = 100_000,
) -> dict[str, Summary]:
    """Simulate each of `controllers` on `system` from every row of `x0s` over `[0, t1]`.

    Returns `{name: Summary}` in the order given. Saves `n_points` times per rollout (the
    settling time and peak input are read from them); `rtol`, `atol`, `max_steps` go to
    `fatjax.simulate`. Every controller is checked against `system` before anything runs.
    """
    if not isinstance(system, AbstractSystem):
        raise TypeError(f"system must be a fatjax system (e.g. fatjax.Unicycle()), got {system!r}")
    if not isinstance(controllers, Mapping) or not controllers:
        raise TypeError(f"controllers must be a non-empty mapping {{name: controller}}, got {controllers!r}")
    for name, controller in controllers.items():
        if not isinstance(controller, AbstractController):
            raise TypeError(f"controllers[{name!r}] must be a fatjax controller, got {controller!r}")
        controller.check(system)
    x0s = jnp.asarray(x0s, dtype=jnp.result_type(float))
    if x0s.ndim != 2 or x0s.shape[0] < 1 or x0s.shape[1] != system.state_dim:
        raise ValueError(f"x0s must have shape (count, {system.state_dim}) for {type(system).__name__}, got {x0s.shape}")
    check_finite("x0s", x0s)
    check_positive("t1", t1)
    check_int("n_points", n_points, minimum=2)
    summaries = {}
    for name, controller in controllers.items():
        batch = jax.vmap(
            lambda x0: simulate(system, controller, x0, t1, n_points=n_points, rtol=rtol, atol=atol, max_steps=max_steps)
        )(x0s)
        summaries[name] = summarize(system, batch, tol)
    return summaries
