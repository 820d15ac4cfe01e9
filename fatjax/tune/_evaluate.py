"""A controller's cost on a batch of starts, and the held-out facts of it that tuning
reports (`evaluate`): the loss, the converged fraction with its interval, failures, the
final errors' quantiles and the peak input."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import _defaults, statistics
from .._checks import check_positive
from ..controller import AbstractController
from ..loss import Objective


def split_batch(batch):
    """`(x0s, biases)` from an array of initial states or a `(x0s, biases)` pair."""
    if isinstance(batch, tuple):
        x0s, biases = batch
        return jnp.asarray(x0s), jnp.asarray(biases)
    return jnp.asarray(batch), None


@eqx.filter_jit
def _batch_cost(objective, controller, x0s, biases):
    return objective(controller, x0s, biases)


def evaluate(objective: Objective, controller: AbstractController, batch, *, tol: float = _defaults.TUNING_TOL) -> dict:
    """Held-out facts of `controller`: loss (of `objective`, whichever kind), converged
    fraction (members with final error `max_j |x_j(t1)| < tol`, angles wrapped by
    `system.error`; failed members count as not converged) with its 95 % Wilson interval
    `converged_fraction_ci95`, failures, quantiles of the final error, and the peak input
    `max_t |u(t)|_inf`. `tol` defaults to `fatjax tune`'s, looser than the studies' as
    tuning's horizon is shorter than theirs."""
    check_positive("tol", tol)
    x0s, biases = split_batch(batch)
    loss, members = _batch_cost(objective, controller, x0s, biases)
    failed = np.asarray(members.failed)
    errors = np.max(np.abs(np.asarray(objective.system.error(members.final_state))), axis=-1)
    errors = np.where(failed, np.inf, errors)
    peak = np.asarray(members.peak_input)[~failed]
    qs = (0.5, 0.9, 0.99)
    converged = errors < tol
    return {
        "loss": float(loss),
        "converged_fraction": statistics.fraction_of_all(converged),
        "converged_fraction_ci95": list(statistics.wilson_interval(int(converged.sum()), errors.size)),
        "tol": float(tol),
        "members": int(failed.size),
        "failed": int(failed.sum()),
        # Sample quantiles, not interpolated ones: failed members are inf.
        "final_error_quantiles": dict(zip(map(str, qs), statistics.quantiles(errors, qs).values(), strict=True)),
        "peak_input": {"median": float(np.median(peak)), "max": float(np.max(peak))} if peak.size else None,
        "final_errors": errors.tolist(),
    }
