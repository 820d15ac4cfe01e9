"""Every plot function renders, under Agg, to a real image with something drawn on it."""

import subprocess
import sys

import matplotlib

matplotlib.use("Agg")

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import pytest
from PIL import Image

import fatjax
from fatjax import plot

DPI = 60


@pytest.fixture(scope="module")
def rollouts():
    """Short paper rollouts: enough motion to draw, quick to solve."""
    setups = {"unicycle": fatjax.paper.unicycle(t1=4.0), "rolling_ball": fatjax.paper.rolling_ball(t1=4.0)}
    return {name: (fatjax.simulate(*setup, n_points=201), setup.system) for name, setup in setups.items()}


def check_image(path, size=None):
    """A PNG/GIF frame of `size` pixels (width, height) in which lines, not only axes, were drawn."""
    with Image.open(path) as image:
        if size is not None:
            assert image.size == size
        pixels = np.asarray(image.convert("RGB"), dtype=float)
    background = np.all(pixels > 245, axis=-1)
    colourful = np.ptp(pixels, axis=-1) > 60  # coloured lines, markers, patches; axes and text are grey
    assert background.mean() < 0.97, "image is almost blank"
    assert colourful.mean() > 0.0005, "nothing coloured was drawn"
    assert pixels.std() > 10


def render(figure, path):
    figure.savefig(path, dpi=DPI)
    width, height = figure.get_size_inches() * DPI
    plt.close(figure)
    check_image(path, (round(width), round(height)))


@pytest.mark.parametrize("name", ["unicycle", "rolling_ball"])
@pytest.mark.parametrize(
    "draw",
    [plot.states, lambda r, s: plot.states(r, s, log=True), plot.inputs, plot.trace, plot.dhat],
    ids=["states", "states-log", "inputs", "trace", "dhat"],
)
def test_rollout_plots_render(rollouts, name, draw, tmp_path):
    rollout, system = rollouts[name]
    axes = np.atleast_1d(draw(rollout, system))
    for axis in axes:
        assert axis.get_xlabel() and axis.get_ylabel()
    render(axes[0].figure, tmp_path / "figure.png")


@pytest.mark.parametrize("name", ["unicycle", "rolling_ball"])
def test_overview_renders(rollouts, name, tmp_path):
    rollout, system = rollouts[name]
    render(plot.overview(rollout, system), tmp_path / "overview.png")


def test_plots_draw_into_given_axes(rollouts):
    rollout, system = rollouts["unicycle"]
    figure, axes = plt.subplots(1, 5)
    assert plot.states(rollout, system, ax=axes[:2]) == list(axes[:2])
    assert plot.inputs(rollout, system, ax=axes[2]) is axes[2]
    assert plot.trace(rollout, system, ax=axes[3]) is axes[3]
    assert plot.dhat(rollout, system, ax=axes[4]) is axes[4]
    assert axes[0].get_ylabel() == "position [m]" and axes[1].get_ylabel() == "angle [rad]"
    plt.close(figure)


def test_trace_of_a_plant_without_heading(tmp_path):
    brockett = fatjax.ControlAffine(
        lambda x: jnp.array([[1.0, 0.0], [0.0, 1.0], [-x[1], x[0]]]), state_dim=3, input_dim=2
    )
    controller = fatjax.FATController(fatjax.Polynomial(1), fatjax.ConstantGain(2.0))
    rollout = fatjax.simulate(brockett, controller, np.array([1.0, -0.5, 0.5]), 2.0, n_points=51)
    render(plot.trace(rollout, brockett).figure, tmp_path / "trace.png")
    plot.animate(rollout, brockett, tmp_path / "dot.gif", frames=4)
    plt.close("all")
    check_image(tmp_path / "dot.gif")


@pytest.mark.parametrize("name", ["unicycle", "rolling_ball"])
def test_animation_is_a_gif_with_frames(rollouts, name, tmp_path):
    rollout, system = rollouts[name]
    path = tmp_path / "rollout.gif"
    animation = plot.animate(rollout, system, path, frames=8, dpi=DPI)
    plt.close(animation._fig)
    with Image.open(path) as gif:
        assert gif.format == "GIF"
        assert gif.n_frames == 8
        frames = []
        for index in (0, 7):
            gif.seek(index)
            frames.append(np.asarray(gif.convert("RGB"), dtype=float))
    assert np.abs(frames[0] - frames[1]).mean() > 0.1, "the body did not move between first and last frame"
    check_image(path)


def test_import_fatjax_does_not_import_matplotlib():
    code = (
        "import sys, fatjax; "
        "assert 'matplotlib' not in sys.modules, sorted(m for m in sys.modules if 'matplotlib' in m)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.fixture(scope="module")
def study():
    """A small region-of-attraction grid, long enough for some members to settle (t ~ 6 s)."""
    setup = fatjax.paper.unicycle(t1=8.0)
    grid = fatjax.Grid(np.array([0.0, 0.0, np.pi]), (-2.0, -2.0), (2.0, 2.0), shape=(4, 4))
    return fatjax.montecarlo(
        setup.system,
        setup.controller,
        grid,
        key=jax.random.key(0),
        t1=setup.t1,
        execution=fatjax.Execution(chunk_size=16, progress=False),
    )


@pytest.mark.parametrize(
    "draw",
    [
        lambda s: plot.region_of_attraction(s, shape=(4, 4)),
        plot.region_of_attraction,
        plot.final_histogram,
        plot.convergence,
        plot.settling_times,
    ],
    ids=["roa-map", "roa-scatter", "final-histogram", "convergence", "settling-times"],
)
def test_montecarlo_plots_render(study, draw, tmp_path):
    render(draw(study).figure, tmp_path / "study.png")


def test_convergence_draws_its_wilson_band(study):
    axis = plot.convergence(study)
    (band,) = axis.collections  # fill_between: the 95 % interval around the curve
    np.testing.assert_allclose(band.get_paths()[0].vertices[:, 0].min(), 0.0)
    assert "95 % CI" in axis.get_title() and "95 % interval" in [t.get_text() for t in axis.get_legend().get_texts()]
    assert "95 % CI" in plot.region_of_attraction(study, shape=(4, 4)).get_title()
    plt.close("all")


def test_study_overview_renders(study, tmp_path):
    render(plot.study_overview(study, shape=(4, 4)), tmp_path / "overview.png")


def test_tuning_plots_render(tmp_path):
    render(plot.loss_curve([100.0, 40.0, 45.0, 12.0, 9.0]).figure, tmp_path / "loss.png")
    errors = {"paper": np.geomspace(0.05, 3.0, 32), "tuned": np.append(np.geomspace(1e-3, 0.5, 31), np.inf)}
    render(plot.final_errors(errors, tol=0.05).figure, tmp_path / "errors.png")
