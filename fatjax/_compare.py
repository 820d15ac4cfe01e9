"""Several controllers on one plant from the same initial states, side by side.

`compare(system, {"fat": ..., "polar": ...}, x0s, t1)` runs one `fatjax.montecarlo`
study per controller over the rows of `x0s` (so it chunks, shards over devices, can run
in lockstep and resumes from `out`) and reduces each to a `Summary`: the fraction that
converged, quantiles of the final error, the median settling time and peak input, and
the solver's steps.

The error of a state is `|x|_inf` of `system.error(x)`, every state whose unit is `rad`
wrapped into `[-pi, pi)`: a unicycle parked at heading `2 pi` is parked, and the polar
law (`fatjax.PolarUnicycle`) reaches its heading only modulo `2 pi`. A member whose solve
failed (result code not 0) or whose state is not finite counts as not converged, is
counted in `failed`, and is kept out of every other statistic.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _defaults, statistics
from ._checks import check_finite
from ._montecarlo import MonteCarloResult, montecarlo
from ._options import COMPARE_OPTIONS, SolveOptions
from ._settings import AbstractSolving, Execution
from .controller import AbstractController
from .samplers import InitialStates
from .systems import AbstractSystem

__all__ = ["QUANTILES", "Summary", "compare", "summarize"]

QUANTILES = (0.5, 0.9, 1.0)  # of the final error, over the members that did not fail


class Summary(NamedTuple):
    """One controller's batch, reduced (plain floats; `nan` where no member qualifies)."""

    count: int  # members run
    failed: int  # solver failures or non-finite states
    converged: float  # fraction of ALL members with final error < tol (a failure counts as not converged)
    converged_ci95: tuple[float, float]  # its 95 % Wilson interval
    final_error: tuple[float, ...]  # quantiles QUANTILES of the final error
    settling_time: float  # median over converged members of the time after which error < tol
    peak_input: float  # median over non-failed members of max_t |u(t)|_inf (at the saved times)
    steps: float  # mean solver steps per rollout


def summarize(result: MonteCarloResult) -> Summary:
    """Reduce a Monte-Carlo study to a `Summary`. Settling time is the first saved time
    from which the error stays below `tol` to `t1`; quantiles are sample quantiles."""
    ok, converged = result.successful, result.converged
    final = np.max(result.final_error[ok], axis=1)

    def median(values, mask):
        return float(np.median(values[mask])) if np.any(mask) else float("nan")

    return Summary(
        count=result.n,
        failed=result.n_failed,
        converged=statistics.fraction_of_all(converged),
        converged_ci95=statistics.wilson_interval(int(np.sum(converged)), result.n),
        final_error=tuple(statistics.quantiles(final, QUANTILES).values()),
        settling_time=median(result.settling_time, converged),
        peak_input=median(result.peak_input, ok),
        steps=float(np.mean(result.num_steps)),
    )


def compare(
    system: AbstractSystem,
    controllers: Mapping[str, AbstractController],
    x0s,
    t1,
    *,
    tol: float = _defaults.TOL,
    n_points: int = _defaults.COMPARE_N_POINTS,
    options: SolveOptions | None = None,
    solving: AbstractSolving | None = None,
    execution: Execution | None = None,
) -> dict[str, Summary]:
    """Simulate each of `controllers` on `system` from every row of `x0s` over `[0, t1]`.

    Returns `{name: Summary}` in the order given: one `fatjax.montecarlo` study per
    controller over the rows of `x0s` (`options`, default `COMPARE_OPTIONS`; `n_points`,
    `solving` go to it), run as `execution` says (default: no progress bar), and with
    `execution.out=DIR` controller `name`'s study is kept in (and resumed from)
    `DIR/name`. Every controller is checked against `system` before anything runs;
    raises `TypeError`/`ValueError` naming the argument.

    ```python
    setup = fatjax.paper.unicycle()
    x0s = fatjax.initial_states(fatjax.Box.default(setup.system), jax.random.key(0), 4)
    controllers = {"fat": setup.controller, "polar": fatjax.PolarUnicycle()}
    summaries = fatjax.compare(setup.system, controllers, x0s, setup.t1)
    assert list(summaries) == ["fat", "polar"]
    ```
    """
    execution = Execution(progress=False) if execution is None else execution
    if not isinstance(execution, Execution):
        raise TypeError(f"execution must be a fatjax.Execution, got {execution!r}")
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
        raise ValueError(
            f"x0s must have shape (count, {system.state_dim}) for {type(system).__name__}, got {x0s.shape}"
        )
    check_finite("x0s", x0s)
    study = functools.partial(
        montecarlo,
        system,
        sampler=InitialStates(x0s),
        # The initial states are given, so the key draws nothing; it is the study's identity.
        key=jax.random.key(0),
        t1=t1,
        tol=tol,
        n_points=n_points,
        options=COMPARE_OPTIONS if options is None else options,
        solving=solving,
    )
    out = execution.out
    return {
        name: summarize(
            study(
                controller,
                execution=dataclasses.replace(execution, out=None if out is None else os.path.join(out, str(name))),
            )
        )
        for name, controller in controllers.items()
    }
