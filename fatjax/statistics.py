"""Batch statistics, each defined once: the final error, quantiles, fractions and their
confidence intervals. Plain numpy on host arrays (what studies keep per member).

- The *final error* of a member is `|e_j(t1)|` per state, `e = system.error(x)`: angles
  (states in `rad`) wrapped into `[-pi, pi)`. A member *converged* when
  `max_j |e_j(t1)| < tol`.
- Fractions name their denominator: `fraction_of_successful` (the members whose solve
  succeeded: what a stability study reports, failures being a solver question) or
  `fraction_of_all` (every member: what a comparison of controllers reports, a failure
  counting as not converged).
- Quantiles are sample quantiles without interpolation (`inverted_cdf`), so that `inf`
  (never settled, failed) is a value like any other; keys are `"p50"`, `"p90"`, ...
"""

from __future__ import annotations

import math

import numpy as np

from .systems import _wrapped

__all__ = [
    "Z95",
    "final_error",
    "fraction_of_all",
    "fraction_of_successful",
    "quantile_key",
    "quantiles",
    "wilson_interval",
]

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile: two-sided 95 %


def final_error(final_state, state_units) -> np.ndarray:
    """`|e_j(t1)|` per member and state (angles wrapped), shape `(n, m)`."""
    # In numpy, the same bits as `fatjax.wrap_angles`: on host arrays each eager JAX
    # operation would compile a program of its own.
    x = np.asarray(final_state)
    angular = np.array([unit == "rad" for unit in state_units], dtype=bool)
    with np.errstate(invalid="ignore"):  # a failed member's inf or nan stays a nan, as in JAX
        return np.abs(np.where(angular, _wrapped(x, np), x))


def quantile_key(q: float) -> str:
    """The one spelling of a quantile's name: 0.5 -> "p50", 0.999 -> "p99.9"."""
    return f"p{100 * q:g}"


def quantiles(values, qs=(0.5, 0.9, 0.99)) -> dict[str, float]:
    """`{"p50": ..., ...}`: sample quantiles (`inverted_cdf`); `nan` where there are no values."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return {quantile_key(q): float("nan") for q in qs}
    return {quantile_key(q): float(np.quantile(values, q, method="inverted_cdf")) for q in qs}


def fraction_of_successful(mask, successful) -> float:
    """The fraction of successful members for which `mask` holds (`nan` if none succeeded)."""
    successful = np.asarray(successful, dtype=bool)
    count = int(successful.sum())
    return float(np.sum(np.asarray(mask, dtype=bool) & successful) / count) if count else float("nan")


def fraction_of_all(mask) -> float:
    """The fraction of all members for which `mask` holds (`nan` for no members)."""
    mask = np.asarray(mask, dtype=bool)
    return float(mask.mean()) if mask.size else float("nan")


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % by default).

    `(p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)`: unlike the normal
    approximation it stays inside [0, 1] and keeps its coverage near 0 and 1, where
    stability studies live (a fraction converged of 0 % or 100 %). `(nan, nan)` for no
    trials.
    """
    if trials <= 0:
        return float("nan"), float("nan")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must lie in [0, trials = {trials}], got {successes}")
    p = successes / trials
    z2 = z * z
    centre = (p + z2 / (2 * trials)) / (1 + z2 / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials)) / (1 + z2 / trials)
    # At 0 or n successes one end is exactly 0 or 1; rounding must not move it.
    return (0.0 if successes == 0 else max(0.0, centre - half)), (
        1.0 if successes == trials else min(1.0, centre + half)
    )


def summary(result) -> dict:
    """A `fatjax.MonteCarloResult`'s facts as plain numbers (what `fatjax montecarlo --json`
    prints): counts, failures by kind, the converged fraction with its 95 % Wilson interval,
    quantiles of the final error per state, of the settling time, steps and peak input, and
    how the study ran."""
    from ._results import result_name

    codes, counts = np.unique(result.result[~result.successful], return_counts=True)
    ok = result.successful
    return {
        "n": result.n,
        "n_failed": result.n_failed,
        "failed_fraction_ci95": list(result.failed_fraction_ci95),
        "failed_indices": result.failed_indices.tolist(),
        "failures": {result_name(code): int(count) for code, count in zip(codes, counts, strict=True)},
        "n_retried": int(np.sum(result.retried)),
        "n_converged": int(np.sum(result.converged)),
        "converged_fraction": result.converged_fraction,
        "converged_fraction_ci95": list(result.converged_fraction_ci95),
        "until_ci": result.until_ci,
        "tol": result.tol,
        "t1": result.t1,
        "state_names": list(result.state_names),
        "final_abs_quantiles": result.final_abs_quantiles(),
        "settling_time_quantiles": result.settling_time_quantiles(),
        "settled_fraction": fraction_of_successful(np.isfinite(result.settling_time), ok),
        "num_steps_quantiles": quantiles(result.num_steps[ok], (0.5, 0.99, 1.0)),
        "peak_input_quantiles": quantiles(result.peak_input[ok], (0.5, 0.99, 1.0)),
        "devices": result.devices,
        "chunk_size": result.chunk_size,
        "computed": result.computed,
        "seconds": result.seconds,
        "compile_seconds": result.compile_seconds,
        "throughput_traj_per_s": result.throughput,
        "config_hash": result.config_hash,
    }
