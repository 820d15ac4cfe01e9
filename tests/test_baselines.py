"""The baselines: each law against a numpy implementation, and on the case its paper shows."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import fatjax

# Independent numpy versions of each law, from the equations in the docstrings.


def polar_law(x, gamma=3.0, k=6.0, h=1.0):
    e = math.hypot(x[0], x[1])
    theta_g = math.atan2(-x[1], -x[0])
    alpha = (theta_g - x[2] + math.pi) % (2 * math.pi) - math.pi
    ratio = math.sin(alpha) / alpha if alpha != 0 else 1.0
    return np.array([gamma * e * math.cos(alpha), k * alpha + gamma * math.cos(alpha) * ratio * (alpha + h * theta_g)])


def samson_law(t, x, k1=2.0, rate=2.0, excitation=3.0, frequency=1.0):
    n = len(x)
    u1 = -k1 * x[0] + excitation * np.linalg.norm(x[1:]) * math.sin(frequency * t)
    # Characteristic polynomial (lambda + rate)^(n-1) = lambda^(n-1) + ... + c_1, in y = (xn, ..., x2).
    c = np.polynomial.polynomial.polyfromroots([-rate] * (n - 1))[:-1]
    y = x[1:][::-1]
    u2 = -sum(c[j - 1] * abs(u1) * np.sign(u1) ** (n - 1 - j) * y[j - 1] for j in range(1, n))
    return np.array([u1, u2])


def test_polar_law_matches_numpy():
    controller, system = fatjax.PolarUnicycle(), fatjax.Unicycle()
    rng = np.random.default_rng(0)
    for x in [*rng.uniform(-3, 3, (6, 3)), np.array([-1.0, 0.0, 0.0]), np.array([0.5, 0.5, 5 * np.pi / 4])]:
        feedback = controller(0.0, jnp.asarray(x), controller.init(system, jnp.asarray(x)), system)
        np.testing.assert_allclose(feedback.u, polar_law(x), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(
            feedback.xdot, np.array([[np.cos(x[2]), 0], [np.sin(x[2]), 0], [0, 1]]) @ polar_law(x), atol=1e-12
        )
        assert feedback.zdot.shape == (0,)


@pytest.mark.parametrize("n", [3, 5])
def test_samson_law_matches_numpy(n):
    controller, system = fatjax.SamsonChained(), fatjax.ChainedForm(n)
    for t, x in zip([0.3, 1.7, 4.0, 5.5], np.random.default_rng(n).uniform(-1, 1, (4, n))):
        feedback = controller(t, jnp.asarray(x), controller.init(system, jnp.asarray(x)), system)
        np.testing.assert_allclose(feedback.u, samson_law(t, x), rtol=1e-12, atol=1e-14)


def test_projected_feedback_matches_numpy():
    system = fatjax.RollingBall(0.7)
    controller = fatjax.ProjectedFeedback(jnp.array([1.0, 2.0, 3.0, 4.0, 5.0]))
    x = np.array([0.3, -0.2, 0.4, 1.0, -2.0])
    feedback = controller(0.0, jnp.asarray(x), controller.init(system, jnp.asarray(x)), system)
    from .reference import pseudoinverse, rolling_ball_G

    G = rolling_ball_G(x, 0.7)
    ustar = -np.array([1.0, 2.0, 3.0, 4.0, 5.0]) * x
    np.testing.assert_allclose(feedback.u, pseudoinverse(G) @ ustar, rtol=1e-10)
    np.testing.assert_allclose(feedback.xdot, G @ pseudoinverse(G) @ ustar, atol=1e-12)


def test_polar_parks_from_a_circle_of_starts():
    # Aicardi et al.'s figures: starts all around the goal, headings every way, all park.
    system, controller = fatjax.Unicycle(), fatjax.PolarUnicycle()
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    x0s = np.stack([np.cos(angles), np.sin(angles), np.roll(angles, 3) - np.pi], axis=1)
    summary = fatjax.compare(system, {"polar": controller}, x0s, 10.0)["polar"]
    assert summary.failed == 0 and summary.converged == 1.0 and summary.final_error[-1] < 1e-3


def test_samson_lyapunov_function_decreases_and_the_state_shrinks():
    # n = 3: V = c_1 x3^2 + x2^2 has V' = -2 c_2 |u1| x2^2 <= 0 (c = (rate^2, 2 rate)); from a pure
    # sideways offset, the parking manoeuvre Samson's paper shows.
    system, controller = fatjax.ChainedForm(3), fatjax.SamsonChained()
    rollout = fatjax.simulate(
        system,
        controller,
        jnp.array([0.0, 0.0, 1.0]),
        30.0,
        n_points=301,
        options=fatjax.SolveOptions(rtol=1e-9, atol=1e-11),
    )
    xs = np.asarray(rollout.xs)
    V = 4.0 * xs[:, 2] ** 2 + xs[:, 1] ** 2
    assert np.all(np.diff(V) <= 1e-8) and V[-1] < 0.1 * V[0]
    assert np.max(np.abs(xs[-1])) < 0.2 and rollout.dhat.shape == (301, 0)


def test_samson_drives_the_unicycle_as_the_chain_it_is():
    # In z = (theta, x cos + y sin, x sin - y cos) the unicycle under Samson's law is the
    # 3-state chain under the same law: the two closed loops, solved apart, agree.
    options = fatjax.SolveOptions(rtol=1e-10, atol=1e-12)
    x0 = np.array([2.0, -1.5, 0.7])

    def chained(x):
        x, y, theta = x[..., 0], x[..., 1], x[..., 2]
        c, s = np.cos(theta), np.sin(theta)
        return np.stack([theta, x * c + y * s, x * s - y * c], axis=-1)

    unicycle = fatjax.simulate(fatjax.Unicycle(), fatjax.SamsonChained(), jnp.asarray(x0), 10.0, options=options)
    chain = fatjax.simulate(
        fatjax.ChainedForm(3), fatjax.SamsonChained(), jnp.asarray(chained(x0)), 10.0, options=options
    )
    assert bool(unicycle.successful) and bool(chain.successful)
    np.testing.assert_allclose(chained(np.asarray(unicycle.xs)), np.asarray(chain.xs), atol=1e-7)
    assert np.max(np.abs(np.asarray(chain.xs)[-1])) < 0.5 * np.max(np.abs(chained(x0)))


@pytest.mark.parametrize(
    ("controller", "system"),
    [
        (fatjax.PolarUnicycle(), fatjax.RollingBall()),
        (fatjax.SamsonChained(), fatjax.RollingBall()),
        (fatjax.ProjectedFeedback(jnp.ones(4)), fatjax.Unicycle()),
    ],
)
def test_controller_checked_against_the_plant(controller, system):
    with pytest.raises(ValueError):
        fatjax.simulate(system, controller, jnp.zeros(system.state_dim), 1.0)


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: fatjax.PolarUnicycle(k=0.0), "k"),
        (lambda: fatjax.SamsonChained(rate=-1.0), "rate"),
        (lambda: fatjax.ProjectedFeedback(-1.0), "k"),
    ],
)
def test_bad_gains(build, match):
    with pytest.raises(ValueError, match=match):
        build()
