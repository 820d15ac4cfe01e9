"""The plants beyond the paper's two: G against numpy, ranks, closed loops against scipy, CLI."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax.cli import main

from . import reference

# Independent numpy versions of each plant's G(x), written from the equations in the docstrings.


def brockett_G(x):
    return np.array([[1.0, 0.0], [0.0, 1.0], [-x[1], x[0]]])


def chained_G(x):
    n = len(x)
    G = np.zeros((n, 2))
    G[0, 0], G[1, 1] = 1.0, 1.0
    for k in range(2, n):
        G[k, 0] = x[k - 1]
    return G


def car_G(x, L):
    return np.array([[np.cos(x[2]), 0.0], [np.sin(x[2]), 0.0], [np.tan(x[3]) / L, 0.0], [0.0, 1.0]])


def trailer_G(x, d):
    return np.array([[np.cos(x[2]), 0.0], [np.sin(x[2]), 0.0], [0.0, 1.0], [np.sin(x[2] - x[3]) / d, 0.0]])


PLANTS = [
    (fatjax.BrockettIntegrator(), brockett_G),
    (fatjax.ChainedForm(3), chained_G),
    (fatjax.ChainedForm(6), chained_G),
    (fatjax.KinematicCar(wheelbase=0.8), lambda x: car_G(x, 0.8)),
    (fatjax.UnicycleTrailer(length=1.3), lambda x: trailer_G(x, 1.3)),
]


@pytest.mark.parametrize(
    ("system", "G"), PLANTS, ids=lambda p: type(p).__name__ if isinstance(p, fatjax.AbstractSystem) else ""
)
def test_input_matrix_matches_numpy(system, G):
    low, high = system.default_box()
    assert len(low) == len(high) == system.state_dim and np.all(np.less(low, high))
    assert len(system.state_units) == system.state_dim and len(system.input_units) == system.input_dim == 2
    for x in np.random.default_rng(0).uniform(low, high, (4, system.state_dim)):
        np.testing.assert_allclose(system.input_matrix(jnp.asarray(x)), G(x), rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(system.projector(jnp.asarray(x)), G(x) @ np.linalg.pinv(G(x)), atol=1e-12)


@pytest.mark.parametrize(
    ("system", "full_depth"),
    [
        (fatjax.BrockettIntegrator(), 2),
        (fatjax.ChainedForm(5), 4),
        (fatjax.KinematicCar(), 3),
        (fatjax.UnicycleTrailer(), 3),
    ],
    ids=["brockett", "chained5", "car", "trailer"],
)
def test_accessible_only_with_brackets_of_the_expected_depth(system, full_depth):
    x = jnp.zeros(system.state_dim)
    assert int(fatjax.accessibility_rank(system, x, full_depth)) == system.state_dim
    assert int(fatjax.accessibility_rank(system, x, full_depth - 1)) < system.state_dim


@pytest.mark.parametrize(
    ("build", "G"),
    [
        (fatjax.zoo.brockett, brockett_G),
        (lambda **o: fatjax.zoo.chained(n=4, **o), chained_G),
        (lambda **o: fatjax.zoo.car(wheelbase=0.8, **o), lambda x: car_G(x, 0.8)),
        (lambda **o: fatjax.zoo.trailer(length=1.3, **o), lambda x: trailer_G(x, 1.3)),
    ],
    ids=["brockett", "chained", "car", "trailer"],
)
def test_fat_closed_loop_matches_reference(build, G):
    setup = build(order=1, t1=1.0)
    rollout = fatjax.simulate(*setup, n_points=11, options=fatjax.SolveOptions(rtol=1e-10, atol=1e-12))
    assert fatjax.result_name(rollout.result) == "successful"
    m = setup.system.state_dim
    rhs = reference.fat_closed_loop(G, lambda t: np.ones(m), 1, m)
    expected = reference.simulate(rhs, np.asarray(setup.x0), 1, 1.0, np.asarray(rollout.ts))
    np.testing.assert_allclose(np.asarray(rollout.xs), expected, atol=1e-7)


def test_disturbance_enters_the_plant():
    system = fatjax.KinematicCar(disturbance=lambda t, x: jnp.array([0.1, 0.0, 0.0, -0.2]))
    np.testing.assert_allclose(system.xi(0.0, jnp.zeros(4)), [0.1, 0.0, 0.0, -0.2])
    assert np.all(np.asarray(fatjax.ChainedForm(4).xi(0.0, jnp.ones(4))) == 0)


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: fatjax.ChainedForm(2), "n "),
        (lambda: fatjax.ChainedForm(3.0), "n "),
        (lambda: fatjax.KinematicCar(wheelbase=0.0), "wheelbase"),
        (lambda: fatjax.UnicycleTrailer(length=-1.0), "length"),
        (lambda: fatjax.zoo.car(t1=0.0), "t1"),
    ],
)
def test_bad_plant_parameters(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_cli_simulates_a_new_plant_under_a_baseline(capsys):
    assert main(["simulate", "trailer", "--t1", "0.5", "--order", "0", "--controller", "plain", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["result"] == "successful" and info["system"] == "trailer"
    assert len(info["final_state"]) == len(info["state_names"]) == 4


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["simulate", "rolling-ball", "--controller", "samson"], "SamsonChained"),
        (["simulate", "car", "--controller", "pid"], "--controller"),
    ],
)
def test_cli_controller_that_does_not_apply(capsys, args, names):
    assert main(args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and names in lines[0] and captured.out == ""


def test_band_limited_noise_is_bounded_band_limited_and_matches_numpy():
    bound = np.array([0.1, 0.2, 0.3, 0.4])
    noise = fatjax.BandLimitedNoise(bound, 2.0, key=jax.random.key(0), state_dim=4, components=8)
    ts = np.linspace(0.0, 50.0, 5001)
    xi = np.asarray(jax.vmap(lambda t: noise(t, jnp.zeros(4)))(jnp.asarray(ts)))
    f, phi = np.asarray(noise.frequencies), np.asarray(noise.phases)
    expected = bound / 8 * np.cos(2 * np.pi * f[None] * ts[:, None, None] + phi[None]).sum(axis=1)
    np.testing.assert_allclose(xi, expected, atol=1e-13)
    assert np.all(np.abs(xi) <= bound) and np.all(f >= 0) and np.all(f <= 2.0)
    assert len(np.unique(np.floor(f[:, 0] / 0.25))) == 8  # one frequency in each of the 8 bands
    # As a plant's disturbance, through simulate: the open loop x' = xi integrates the noise.
    system = fatjax.KinematicCar(disturbance=noise)
    rollout = fatjax.simulate(system, fatjax.ProjectedFeedback(1e-9), jnp.zeros(4), 1.0, n_points=3)
    assert fatjax.result_name(rollout.result) == "successful" and np.all(np.abs(rollout.xs[-1]) <= bound)
    with pytest.raises(ValueError, match="bound"):
        fatjax.BandLimitedNoise(jnp.ones(3), key=jax.random.key(0), state_dim=4)
