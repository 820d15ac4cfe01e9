"""The worst-case search: on the paper's unicycle against a sweep that bounds it, and on every
plant of the zoo against random sampling and a larger study."""

from __future__ import annotations

import numpy as np

from ._core import Claim, cli, close, in_process, study_errors


def _unicycle() -> dict:
    jax, fatjax = in_process()
    import jax.numpy as jnp

    system, controller, _, t1 = fatjax.paper.unicycle()
    rows = {}
    for seed in range(3):
        info = cli("worst-case", "unicycle", "--budget", "512", "--seed", str(seed))
        rows[str(seed)] = {
            "final_error": info["final_error"],
            "found_by": info["found_by"],
            "random": info["random"]["final_error"],
            "x0": info["x0"],
        }

    def final_error(x0):
        rollout = fatjax.simulate(system, controller, x0, t1, n_points=2)
        return jnp.max(jnp.abs(system.error(rollout.final_state)))

    # The worst starts lie at the box's corners (the heading free): a fine sweep there bounds what a search can find.
    sweep = jax.jit(jax.vmap(final_error))
    corners = np.array([[sx * 5.0, sy * 5.0] for sx in (-1, 1) for sy in (-1, 1)])
    headings = np.linspace(-np.pi, np.pi, 1001)
    x0s = np.column_stack([np.repeat(corners, headings.size, axis=0), np.tile(headings, 4)])
    errors = np.asarray(sweep(jnp.asarray(x0s)))
    worst = x0s[np.argmax(errors)]
    step = headings[1] - headings[0]
    fine = np.column_stack([np.tile(worst[:2], (201, 1)), worst[2] + np.linspace(-step, step, 201)])
    rows["corner_sweep"] = max(float(errors.max()), float(np.max(np.asarray(sweep(jnp.asarray(fine))))))
    return rows


def _unicycle_check(published, measured) -> list[str]:
    problems = close(published, measured, rel=1e-4, atol=1e-6)
    sweep = measured["corner_sweep"]
    for seed in range(3):
        found = measured[str(seed)]["final_error"]
        if not sweep * (1 - 1e-3) <= found:
            problems.append(f"seed {seed}: {found:.5g} is not within 0.1 % of the corner sweep {sweep:.5g}")
    return problems


def _unicycle_render(published) -> str:
    rows = ["| seed | worst found | by | random, same budget | x0 |", "| ---: | ---: | --- | ---: | --- |"]
    for seed in range(3):
        row = published[str(seed)]
        x0 = ", ".join(f"{v:.3g}" for v in row["x0"])
        rows.append(f"| {seed} | {row['final_error']:.5g} | {row['found_by']} | {row['random']:.4g} | ({x0}) |")
    rows.append(f"| | corner sweep: **{published['corner_sweep']:.5g}** | | | |")
    return "\n".join(rows)


ZOO = ("unicycle", "rolling-ball", "brockett", "chained", "car", "trailer")
STUDY_SEED = 100  # the study's seed, apart from the searches' 0-2


def _zoo() -> dict:
    rows = {}
    for system in ZOO:
        study, errors = study_errors(system, "--n", "1024", "--seed", str(STUDY_SEED))
        row = {"study_worst": float(np.nanmax(errors)), "study_failed": study["n_failed"], "seeds": {}}
        for seed in range(3):
            info = cli("worst-case", system, "--budget", "256", "--seed", str(seed))
            row["seeds"][str(seed)] = {
                "final_error": info["final_error"],
                "found_by": info["found_by"],
                "search": info["search"]["final_error"],
                "random": info["random"]["final_error"],
                "sensitive": info["sensitive"],
            }
        rows[system] = row
    return rows


def _zoo_check(published, measured) -> list[str]:
    problems = []
    for system in ZOO:
        for seed, found in measured[system]["seeds"].items():
            where = f"{system} seed {seed}"
            if found["final_error"] < found["random"]:
                problems.append(
                    f"{where}: reports {found['final_error']:.4g}, less than random's {found['random']:.4g}"
                )
            was = published[system]["seeds"][seed]
            if not (found["sensitive"] or was["sensitive"]):  # a chaotic loop's numbers are samples
                problems += close(was["final_error"], found["final_error"], rel=1e-3, where=where)
    return problems


def _zoo_render(published) -> str:
    rows = [
        "| plant | search, seeds 0 / 1 / 2 | by | random, same budget | worst of a 1,024-member study | "
        "search / study (worst seed) | sensitive |",
        "| --- | --- | --- | --- | ---: | ---: | :---: |",
    ]
    for system in ZOO:
        row = published[system]
        seeds = [row["seeds"][str(s)] for s in range(3)]
        ratio = min(s["final_error"] for s in seeds) / row["study_worst"]
        found = " / ".join(f"{s['final_error']:.4g}" for s in seeds)
        by = " / ".join(s["found_by"] for s in seeds)
        random = " / ".join(f"{s['random']:.4g}" for s in seeds)
        sensitive = "yes" if any(s["sensitive"] for s in seeds) else "no"
        rows.append(f"| {system} | {found} | {by} | {random} | {row['study_worst']:.4g} | {ratio:.2f} | {sensitive} |")
    return "\n".join(rows)


CLAIMS = (
    Claim(
        "worst-case-unicycle",
        "fatjax worst-case unicycle --budget 512 --seed S --json (S = 0, 1, 2)",
        _unicycle,
        _unicycle_check,
        _unicycle_render,
        quick=True,
    ),
    Claim(
        "worst-case-zoo",
        "fatjax worst-case SYSTEM --budget 256 --seed S --json; fatjax montecarlo SYSTEM --n 1024 --seed 100 --table F",
        _zoo,
        _zoo_check,
        _zoo_render,
    ),
)
