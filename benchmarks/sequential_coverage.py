"""Coverage of the 95 % Wilson interval when a study stops on its width (`until_ci`).

    python benchmarks/sequential_coverage.py [--quick] [--smoke] [--out DIR]

A sequential study (`fatjax.montecarlo(..., stop=fatjax.UntilInterval(H))`) adds members in looks of
`chunk_size` until the converged fraction's Wilson interval has half-width <= H. Looking
repeatedly can lower the final interval's coverage below its nominal 95 %. This script
measures by how much, by simulating the same stopping rule on Bernoulli(p) members (the
rule and the interval are fatjax's own, `fatjax.statistics.wilson_interval`): for each true
p, H and look size, the fraction of replications whose final interval contains p, with the
fixed-size coverage at the median stopping size beside it.
"""

from __future__ import annotations

import numpy as np
from _common import script_main

from fatjax.statistics import wilson_interval


def _stops(p: float, half_width: float, look: int, cap: int, replications: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Per replication: the stopping size and whether its interval covers p."""
    looks = cap // look
    # Successes per look, then cumulative: every replication's path at every look.
    counts = np.cumsum(rng.binomial(look, p, size=(replications, looks)), axis=1)
    sizes = look * np.arange(1, looks + 1)
    stopped, covered = np.empty(replications, int), np.empty(replications, bool)
    for r in range(replications):
        for k, n in enumerate(sizes):
            low, high = wilson_interval(int(counts[r, k]), int(n))
            if (high - low) / 2 <= half_width or k == looks - 1:
                stopped[r], covered[r] = n, low <= p <= high
                break
    return stopped, covered


def _fixed_coverage(p: float, n: int, replications: int, rng) -> float:
    counts = rng.binomial(n, p, size=replications)
    return float(np.mean([low <= p <= high for low, high in (wilson_interval(int(k), n) for k in counts)]))


def run(quick: bool, smoke: bool) -> dict:
    rng = np.random.default_rng(0)
    replications = 200 if smoke else 1000 if quick else 4000
    cases = [(p, h, look) for p in (0.02, 0.13, 0.5) for h in (0.02, 0.01) for look in (64, 512)]
    if smoke:
        cases = cases[:2]
    rows = []
    for p, h, look in cases:
        stopped, covered = _stops(p, h, look, cap=200_000, replications=replications, rng=rng)
        median = int(np.median(stopped))
        rows.append(
            {
                "p": p,
                "half_width": h,
                "look": look,
                "replications": replications,
                "median_n": median,
                "coverage_sequential": float(np.mean(covered)),
                "coverage_fixed_at_median_n": _fixed_coverage(p, median, replications, rng),
                # The Monte-Carlo error of a coverage estimate near 0.95.
                "coverage_standard_error": float(np.sqrt(0.95 * 0.05 / replications)),
            }
        )
    return {"rows": rows}


def print_table(results: dict) -> None:
    print(f"{'p':>5} {'H':>5} {'look':>5} {'median n':>9} {'sequential':>11} {'fixed n':>8}  (coverage of 95 %)")
    for row in results["rows"]:
        print(
            f"{row['p']:>5g} {row['half_width']:>5g} {row['look']:>5d} {row['median_n']:>9d} "
            f"{row['coverage_sequential']:>11.3f} {row['coverage_fixed_at_median_n']:>8.3f}"
            f"  +- {row['coverage_standard_error']:.3f}"
        )


if __name__ == "__main__":
    script_main(__doc__, run, print_table, "sequential_coverage")
