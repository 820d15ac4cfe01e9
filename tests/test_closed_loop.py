"""fatjax's closed loop against the independent numpy/scipy reference."""

import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax.cli import main

from . import reference

TIGHT = dict(options=fatjax.SolveOptions(rtol=1e-10, atol=1e-12, max_steps=400_000))


def _compare(setup, G_of_x, gain, order, *, n_points=101, tol=1e-6, **options):
    rollout = fatjax.simulate(*setup, n_points=n_points, **TIGHT)
    assert fatjax.result_name(rollout.result) == "successful"
    rhs = reference.fat_closed_loop(G_of_x, gain, order, setup.system.state_dim, **options)
    expected = reference.simulate(rhs, np.asarray(setup.x0), order, setup.t1, np.asarray(rollout.ts))
    np.testing.assert_allclose(np.asarray(rollout.xs), expected, rtol=0, atol=tol)
    return rollout


@pytest.mark.parametrize("order", [0, 1, 2, 3])
def test_unicycle_matches_reference(order):
    setup = fatjax.paper.unicycle(order=order)
    _compare(setup, reference.unicycle_G, reference.paper_gain("unicycle"), order)


@pytest.mark.parametrize("order", [0, 1, 2, 3])
def test_rolling_ball_matches_reference(order):
    setup = fatjax.paper.rolling_ball(order=order)
    G = lambda x: reference.rolling_ball_G(x, 1.0)
    rollout = _compare(setup, G, reference.paper_gain("ball"), order)
    # The paper's start has v_o = pi, so the loop sweeps through the singularity v_o = pi/2.
    assert np.min(np.asarray(rollout.xs)[:, 3]) < np.pi / 2 < np.max(np.asarray(rollout.xs)[:, 3])


def test_inputs_match_reference():
    setup = fatjax.paper.rolling_ball(order=1, t1=3.0, radius=0.7)
    rollout = fatjax.simulate(*setup, n_points=31, **TIGHT)
    gain = reference.paper_gain("ball")
    for t, x, dhat, u in zip(rollout.ts, rollout.xs, rollout.dhat, rollout.us):
        x, dhat = np.asarray(x), np.asarray(dhat)
        ustar = -gain(float(t)) * x - (float(t) ** np.arange(2)) @ dhat
        expected = reference.pseudoinverse(reference.rolling_ball_G(x, 0.7)) @ ustar
        np.testing.assert_allclose(np.asarray(u), expected, rtol=1e-9, atol=1e-9)


def test_user_plant_with_weight_delta_and_disturbance():
    """A user's car-like plant with a non-identity W, a smooth robust term's limit and a disturbance."""

    def G(x):
        return jnp.array([[jnp.cos(x[2]), 0.0], [jnp.sin(x[2]), 0.0], [0.0, 1.0], [0.3 * jnp.sin(x[0]), 0.5]])

    def xi(t, x):
        return 0.05 * jnp.sin(t) * jnp.ones(4)

    W = np.diag([1.0, 2.0, 0.5, 1.5])
    system = fatjax.ControlAffine(G, state_dim=4, input_dim=2, disturbance=xi)
    controller = fatjax.FATController(fatjax.Polynomial(1), jnp.array([1.0, 2.0, 1.5, 1.0]), gamma=0.5, weight=W)
    setup = fatjax.paper.Setup(system, controller, jnp.array([1.0, -0.5, 0.3, 0.2]), 4.0)

    def G_np(x):
        return np.array([[np.cos(x[2]), 0.0], [np.sin(x[2]), 0.0], [0.0, 1.0], [0.3 * np.sin(x[0]), 0.5]])

    _compare(
        setup,
        G_np,
        lambda t: np.array([1.0, 2.0, 1.5, 1.0]),
        1,
        gamma=0.5,
        W=W,
        xi=lambda t, x: 0.05 * np.sin(t) * np.ones(4),
    )


def test_sign_term_matches_reference_before_chattering():
    """The exact sign term (eq. 15), over a window where no state reaches zero."""
    setup = fatjax.paper.unicycle(order=1, t1=0.3, delta=0.2)
    _compare(setup, reference.unicycle_G, reference.paper_gain("unicycle"), 1, delta=0.2, tol=1e-7)


@pytest.mark.parametrize(
    ("system", "order", "radius"), [("unicycle", 1, None), ("rolling-ball", 2, 1.0), ("rolling-ball", 0, 0.5)]
)
def test_cli_json_matches_reference(capsys, system, order, radius):
    import json

    args = ["simulate", system, "--order", str(order), "--t1", "10", "--json", "--rtol", "1e-10", "--atol", "1e-12"]
    if radius is not None:
        args += ["--radius", str(radius)]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["result"] == "successful" and out["system"] == system and out["t1"] == 10.0
    if system == "unicycle":
        G, gain, x0 = reference.unicycle_G, reference.paper_gain("unicycle"), [5.0, 5.0, np.pi]
    else:
        G, gain, x0 = (
            (lambda x: reference.rolling_ball_G(x, radius)),
            reference.paper_gain("ball"),
            [1.0, 1.0, np.pi, np.pi, np.pi],
        )
    rhs = reference.fat_closed_loop(G, gain, order, len(x0))
    expected = reference.simulate(rhs, x0, order, 10.0, [10.0])[-1]
    np.testing.assert_allclose(out["final_state"], expected, rtol=0, atol=1e-6)
    assert out["num_steps"] > 0
