"""What a Monte-Carlo study keeps (`MonteCarloResult`): per-member records on host, and the
statistics read off them (`fatjax.statistics`), failed members always kept apart.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np

from . import statistics
from ._results import is_successful

__all__ = ["MonteCarloResult"]


class MonteCarloResult(eqx.Module):
    """What a Monte-Carlo study keeps: per-member records (numpy arrays, member `i` at row
    `i`) and the per-time counts its convergence curve comes from.

    A member is *failed* when its `result` is not `RESULTS.successful` (the solver
    failed, or a state went non-finite); failed members are excluded from every
    statistic (and listed in `failed_indices`). A member has *converged* when
    `max_j |e_j(t1)| < tol`, with `e` its error to the goal (`final_error`: angles
    wrapped). Fractions are over successful members, with 95 % Wilson intervals.
    """

    x0: np.ndarray  # (n, m)
    final_state: np.ndarray  # (n, m)
    result: np.ndarray  # (n,) `RESULTS` codes, 0 = success; `fatjax.result_name` names them
    num_steps: np.ndarray  # (n,)
    settling_time: np.ndarray  # (n,) first save time after which max_j |e_j| < tol to t1; inf if never
    peak_input: np.ndarray  # (n,) max over the save grid of max_j |u_j|
    peak_dhat: np.ndarray  # (n,) max over the save grid of the largest |dhat| entry
    retried: np.ndarray  # (n,) re-run with the retry options
    ts: np.ndarray  # (T,) the save grid
    within_tol_count: np.ndarray  # (T,) successful members with max_j |e_j(t)| < tol
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    tol: float
    t1: float
    devices: int
    chunk_size: int
    seconds: float  # wall time of the call that produced this result
    compile_seconds: float
    computed: int  # members simulated by that call (the rest were loaded from `out`)
    config: dict
    config_hash: str
    until_ci: float | None = None  # the stopping half-width of a sequential study
    # `{column: (n,)}`: each member's drawn perturbation parameters (`bias_x`,
    # `scale_radius`, ...; see `AbstractPerturbation.parameters`); empty without perturbations.
    perturbation: dict[str, np.ndarray] = eqx.field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.result.shape[0])

    @property
    def successful(self) -> np.ndarray:
        return is_successful(self.result)

    @property
    def failed_indices(self) -> np.ndarray:
        return np.flatnonzero(~self.successful)

    @property
    def n_failed(self) -> int:
        return int(np.sum(~self.successful))

    @property
    def final_error(self) -> np.ndarray:
        """`|e_j(t1)|` per member and state, angles wrapped (`fatjax.statistics.final_error`)."""
        return statistics.final_error(self.final_state, self.state_units)

    @property
    def converged(self) -> np.ndarray:
        """Successful members with `max_j |e_j(t1)| < tol`."""
        with np.errstate(invalid="ignore"):
            return self.successful & (np.max(self.final_error, axis=1) < self.tol)

    @property
    def converged_fraction(self) -> float:
        """Converged members over successful members."""
        return statistics.fraction_of_successful(self.converged, self.successful)

    @property
    def converged_fraction_ci95(self) -> tuple[float, float]:
        """The 95 % Wilson interval of `converged_fraction` (over successful members)."""
        return statistics.wilson_interval(int(np.sum(self.converged)), int(np.sum(self.successful)))

    @property
    def failed_fraction(self) -> float:
        return statistics.fraction_of_all(~self.successful)

    @property
    def failed_fraction_ci95(self) -> tuple[float, float]:
        """The 95 % Wilson interval of the failed fraction (over all members)."""
        return statistics.wilson_interval(self.n_failed, self.n)

    @property
    def convergence_fraction(self) -> np.ndarray:
        """Fraction of successful members within `tol` at each time of `ts`."""
        ok = int(np.sum(self.successful))
        return self.within_tol_count / ok if ok else np.full(self.ts.shape, np.nan)

    @property
    def convergence_fraction_ci95(self) -> np.ndarray:
        """`(T, 2)`: the 95 % Wilson interval of `convergence_fraction` at each time."""
        ok = int(np.sum(self.successful))
        return np.array([statistics.wilson_interval(int(count), ok) for count in self.within_tol_count])

    def final_abs_quantiles(self, qs=(0.5, 0.9, 0.99)) -> dict[str, dict[str, float]]:
        """`{state: {"p50": ..., ...}}`: quantiles of `|e_j(t1)|` over successful members."""
        final = self.final_error[self.successful]
        return {name: statistics.quantiles(final[:, j], qs) for j, name in enumerate(self.state_names)}

    def settling_time_quantiles(self, qs=(0.5, 0.9, 0.99)) -> dict[str, float]:
        """Quantiles of the settling time over successful members (`inf`: never settled)."""
        return statistics.quantiles(self.settling_time[self.successful], qs)

    @property
    def throughput(self) -> float:
        """Members simulated per second of this call's wall time (compile included)."""
        return self.computed / self.seconds if self.seconds > 0 else float("nan")
