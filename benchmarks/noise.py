"""Process noise: a noisy study checked against an independent Euler-Maruyama loop, and
the plot of how the paper's FAT controller, a tuned one and the baselines degrade as
`sigma` grows.

    python benchmarks/noise.py [--quick | --smoke] [--out DIR]

1. `fatjax montecarlo unicycle --n 4000 --noise 0.05` (in process; `--quick` 1,000) against a plain
   numpy Euler-Maruyama loop of the same equations (tests/reference.py; step 1.25e-4,
   its own random numbers and its own uniform starts from the same box): the fraction of
   members whose final error `max_j |e_j(10)|` is below each threshold, with 95 % Wilson
   intervals and a two-proportion z.
2. The published sweep (the `noise` claim of benchmarks/claims: one `fatjax montecarlo
   unicycle --noise SIGMA` study per controller and `sigma`), plotted: the converged
   fraction at `--tol 0.01` with its interval, and the largest over the states of the
   median `|e_j(10)|`, into DIR/noise.png.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # tests/reference.py, the independent loop
sys.path.insert(0, HERE)
import _common  # noqa: E402

THRESHOLDS = (0.01, 0.03, 0.1, 0.3, 1.0)


def agreement(n: int, sigma: float = 0.05, t1: float = 10.0) -> dict:
    """Section 1: fatjax's noisy study against the Euler-Maruyama reference."""
    import jax

    import fatjax
    from fatjax.noise import ProcessNoise
    from fatjax.statistics import wilson_interval
    from tests import reference

    jax.config.update("jax_enable_x64", True)
    setup = fatjax.paper.unicycle()
    quiet, noise = fatjax.Execution(progress=False), ProcessNoise(sigma)
    study, ours_s = _common.timed(
        lambda: fatjax.montecarlo(*setup[:2], None, n, key=jax.random.key(0), t1=t1, noise=noise, execution=quiet)
    )
    ours = np.max(study.final_error, axis=1)[study.successful]
    x0s = np.random.default_rng(1).uniform([-5, -5, -np.pi], [5, 5, np.pi], size=(n, 3))
    euler_maruyama = lambda: reference.unicycle_fat_euler_maruyama(
        x0s, setup.controller.basis.order, t1, sigma, 1.25e-4, np.random.default_rng(2)
    )
    final, reference_s = _common.timed(euler_maruyama)
    theirs = reference.unicycle_final_error(final)
    rows = []
    for threshold in THRESHOLDS:
        k, j = int(np.sum(ours < threshold)), int(np.sum(theirs < threshold))
        p, q = k / ours.size, j / theirs.size
        pooled = (k + j) / (ours.size + theirs.size)
        z = (p - q) / np.sqrt(pooled * (1 - pooled) * (1 / ours.size + 1 / theirs.size)) if 0 < pooled < 1 else 0.0
        rows.append(
            {"threshold": threshold, "fatjax": p, "fatjax_ci95": list(wilson_interval(k, ours.size)), "reference": q,
             "reference_ci95": list(wilson_interval(j, theirs.size)), "z": float(z)}
        )  # fmt: skip
    return {"n": n, "sigma": sigma, "t1": t1, "failed": study.n_failed, "fatjax_s": ours_s, "reference_s": reference_s,
            "rows": rows}  # fmt: skip


def plot(published: dict, path: str) -> None:
    plt = _common.pyplot()
    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for name, points in published["values"].items():
        sigma, rows = [float(s) for s in points], list(points.values())
        fraction = np.array([row["converged"] for row in rows])
        low, high = np.array([row["converged_ci95"] for row in rows]).T
        left.errorbar(sigma, 100 * fraction, yerr=100 * np.stack([fraction - low, high - fraction]), marker="o",
                      capsize=3, label=name)  # fmt: skip
        right.plot(sigma, [max(row["final_error_p50"].values()) for row in rows], marker="o", label=name)
    left.set(xlabel="sigma (state unit / sqrt(s))", ylabel="converged at t1 = 10 s, tol 1e-2 (%)",
             title="Unicycle under process noise")  # fmt: skip
    right.set(xlabel="sigma", ylabel="largest per-state median |e_j(10)|", yscale="log", title="Median final error")
    left.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def run(quick: bool = False, smoke: bool = False, out: str | None = None) -> dict:
    results = {"agreement": agreement(32 if smoke else 1000 if quick else 4000)}
    if out is not None:
        with open(os.path.join(HERE, "results", "claims.json")) as handle:
            plot(json.load(handle)["noise"], os.path.join(out, "noise.png"))
    return results


if __name__ == "__main__":
    _common.script_main(__doc__, run, "noise")
