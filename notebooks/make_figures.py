"""Redraw the README's pictures: the paper's Figs. 2 and 4 as fatjax draws them, and a
Monte-Carlo region-of-attraction map of the unicycle.

    python notebooks/make_figures.py [--out notebooks/figures]

About a minute on a 2-core CPU (the map is 41 x 41 closed loops).
"""

from __future__ import annotations

import argparse
import os

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import fatjax  # noqa: E402
import fatjax.plot  # noqa: E402

DPI = 110


def paper_figures(out: str) -> list[str]:
    paths = []
    for name, figure_name, setup in (
        ("unicycle_fig2", "Fig. 2: unicycle", fatjax.paper.unicycle()),
        ("rolling_ball_fig4", "Fig. 4: rolling ball", fatjax.paper.rolling_ball()),
    ):
        rollout = fatjax.simulate(*setup)
        figure = fatjax.plot.overview(rollout, setup.system)
        figure.suptitle(
            f"{figure_name} as fatjax draws it (N = 2, t1 = {setup.t1:g} s): states, inputs, trace on the plane"
        )
        paths.append(os.path.join(out, f"{name}.png"))
        figure.savefig(paths[-1], dpi=DPI)
        plt.close(figure)
    return paths


def region_of_attraction(out: str, shape=(41, 41)) -> str:
    setup = fatjax.paper.unicycle()
    grid = fatjax.Grid(np.array([0.0, 0.0, np.pi]), (-5.0, -5.0), (5.0, 5.0), shape=shape)
    study = fatjax.montecarlo(
        setup.system,
        setup.controller,
        grid,
        key=jax.random.key(0),
        t1=setup.t1,
        execution=fatjax.Execution(progress=False),
    )
    figure, axis = plt.subplots(figsize=(6.4, 5.2), constrained_layout=True)
    fatjax.plot.region_of_attraction(study, shape=shape, ax=axis)
    axis.set_xlabel("x0 [m]")
    axis.set_ylabel("y0 [m]")
    axis.set_title(
        f"unicycle from (x0, y0, theta0 = pi), Fig. 2's controller:\n"
        f"{100 * study.converged_fraction:.0f} % of starts within 1e-2 at t1 = {setup.t1:g} s",
        fontsize="medium",
    )
    path = os.path.join(out, "montecarlo_unicycle.png")
    figure.savefig(path, dpi=DPI)
    plt.close(figure)
    return path


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "figures"), help="folder for the PNGs")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for path in paper_figures(args.out) + [region_of_attraction(args.out)]:
        print(path)


if __name__ == "__main__":
    main()
