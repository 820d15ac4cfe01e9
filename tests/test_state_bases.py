"""Bases that use the state (`StateProduct`, `StateFourier`, `Radial`, `Custom`): on every
plant of the zoo, under `vmap` and in lockstep, their tunable parameters' gradients against
central finite differences, and from the command line."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax import zoo
from fatjax.cli import main
from fatjax.loss import Cost, Objective

from .gradients import check_against_central_differences

STATE_BASES = ("state-polynomial", "state-fourier", "radial")


@pytest.mark.parametrize("name", STATE_BASES)
@pytest.mark.parametrize("plant", sorted(zoo.SETUPS))
def test_every_plant_takes_every_state_basis(plant, name):
    """The plant contract for a state basis: it fits the plant, the closed loop runs, and a
    lockstep batch gives each member's own rollout to the solver's tolerance."""
    setup = zoo.SETUPS[plant](t1=0.5)
    basis = fatjax.make_basis(name, 1, 10.0, setup.system)
    controller = fatjax.FATController(basis, setup.controller.gain)
    controller.check(setup.system)
    low, high = setup.system.default_box()
    x0s = jax.random.uniform(
        jax.random.key(0), (3, setup.system.state_dim), minval=np.asarray(low) / 2, maxval=np.asarray(high) / 2
    )
    alone = jax.vmap(lambda x0: fatjax.simulate(setup.system, controller, x0, 0.5, n_points=3))(x0s)
    batch = fatjax.simulate_batch(setup.system, controller, x0s, 0.5, n_points=3)
    assert bool(jnp.all(alone.successful)) and bool(jnp.all(batch.successful))
    assert alone.dhat.shape == (3, 3, basis.size, setup.system.state_dim)
    np.testing.assert_allclose(batch.final_state, alone.final_state, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(
    "basis, names",
    [
        (fatjax.StateFourier((0, 1), period=4.0), "period,gamma"),
        (fatjax.Radial(jnp.array([[0.5, 0.5, 0.0], [-0.5, 0.2, 0.3]]), 0.8), "centers,radius,gamma"),
        (fatjax.StateProduct(fatjax.Legendre(1, 2.0), (0, 1)), "a,gamma"),
    ],
    ids=["state-fourier", "radial", "state-product"],
)
def test_gradients_of_state_bases_match_central_differences(basis, names):
    system = fatjax.Unicycle()
    controller = fatjax.FATController(basis, fatjax.ExponentialGain(a=jnp.array([1.0, 1.0, 0.5]), b=0.1, rate=0.5))
    objective = Objective(
        system,
        Cost(1.0, 0.1, 2.0),
        1.0,
        n_points=3,
        options=fatjax.SolveOptions(rtol=1e-11, atol=1e-11, max_steps=4000),
    )
    x0s = jnp.array([[1.0, 0.5, 0.4], [-0.5, 1.0, -0.8]])
    check_against_central_differences(objective, controller, names, x0s, h=1e-5, rtol=1e-5, floor=1e-8)


def test_a_state_basis_from_the_command_line(tmp_path, capsys):
    argv = ["montecarlo", "unicycle", "--basis", "state-fourier", "--n", "8", "--chunk", "8", "--t1", "1", "--json"]
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["n"] == 8
    out = tmp_path / "tuned.json"
    argv = [
        "tune",
        "unicycle",
        "--basis",
        "radial",
        "--tune",
        "centers,radius,gamma",
        "--steps",
        "2",
        "--batch",
        "2",
        "--heldout",
        "2",
        "--validation",
        "2",
        "--restarts",
        "1",
        "--t1",
        "0.5",
        "--json",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    info = json.loads(capsys.readouterr().out)
    assert np.asarray(info["params"]["centers"]).shape == (27, 3)
    simulated = ["simulate", "unicycle", "--basis", "radial", "--params", str(out), "--t1", "0.5", "--json"]
    assert main(simulated) == 0
    assert json.loads(capsys.readouterr().out)["result"] == "successful"
