"""Process noise (`fatjax.ProcessNoise`): checks, reproducibility, the noiseless limit, and
the statistics of a noisy study against an independent Euler-Maruyama loop."""

import json

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax.cli import main
from fatjax.noise import ProcessNoise

from . import reference

QUIET = fatjax.Execution(progress=False)


@pytest.fixture(scope="module")
def setup():
    return fatjax.paper.unicycle()


def test_bad_noise_is_refused_before_compiling(setup):
    with pytest.raises(ValueError, match="sigma must be finite and >= 0"):
        ProcessNoise(-0.1)
    with pytest.raises(ValueError, match="dt must be finite and > 0"):
        ProcessNoise(0.1, dt=0.0)
    with pytest.raises(TypeError, match="solver must be a diffrax SDE solver"):
        ProcessNoise(0.1, solver="ShARK")
    with pytest.raises(ValueError, match=r"sigma must be a scalar or shape \(3,\)"):
        fatjax.simulate(
            setup.system, setup.controller, setup.x0, 1.0, noise=ProcessNoise([0.1, 0.1]), key=jax.random.key(0)
        )
    with pytest.raises(ValueError, match="key is needed with noise"):
        fatjax.simulate(setup.system, setup.controller, setup.x0, 1.0, noise=ProcessNoise(0.1))
    with pytest.raises(TypeError, match="noise must be a fatjax.ProcessNoise"):
        fatjax.montecarlo(setup.system, setup.controller, None, 4, key=jax.random.key(0), t1=1.0, noise=0.1)
    with pytest.raises(ValueError, match="noise needs solving=fatjax.Independent"):
        fatjax.montecarlo(
            setup.system,
            setup.controller,
            None,
            4,
            key=jax.random.key(0),
            t1=1.0,
            noise=ProcessNoise(0.1),
            solving=fatjax.Lockstep(),
        )


def test_zero_noise_is_the_deterministic_loop(setup):
    """sigma = 0 leaves the ODE, solved by the noise's fixed-step method: it must agree with
    the adaptive solve to the fixed step's accuracy, and tighten as the step shrinks."""
    exact = fatjax.simulate(setup.system, setup.controller, setup.x0, 5.0, n_points=11)
    errors = []
    for dt in (2e-3, 1e-3):
        noisy = fatjax.simulate(
            setup.system,
            setup.controller,
            setup.x0,
            5.0,
            n_points=11,
            noise=ProcessNoise(0.0, dt=dt),
            key=jax.random.key(0),
        )
        assert noisy.successful
        errors.append(float(jnp.max(jnp.abs(noisy.xs - exact.xs))))
    assert errors[1] < 1e-3 and errors[1] < errors[0] / 2, errors


def test_a_path_is_its_key_and_vmaps(setup):
    def final(key):
        rollout = fatjax.simulate(
            setup.system, setup.controller, setup.x0, 1.0, n_points=3, noise=ProcessNoise(0.1), key=key
        )
        return rollout.final_state

    keys = jax.random.split(jax.random.key(3), 3)
    batched = jax.jit(jax.vmap(final))(keys)
    one_by_one = jnp.stack([final(key) for key in keys])
    np.testing.assert_allclose(batched, one_by_one, rtol=1e-12, atol=1e-12)
    assert float(jnp.min(jnp.abs(batched[0] - batched[1]))) > 0  # different keys, different paths


def test_noisy_members_do_not_depend_on_the_chunking(setup):
    study = lambda chunk: fatjax.montecarlo(
        setup.system,
        setup.controller,
        None,
        24,
        key=jax.random.key(5),
        t1=2.0,
        noise=ProcessNoise(0.05),
        execution=fatjax.Execution(chunk_size=chunk, progress=False),
    )
    a, b = study(8), study(24)
    np.testing.assert_array_equal(a.final_state, b.final_state)
    plain = fatjax.montecarlo(setup.system, setup.controller, None, 24, key=jax.random.key(5), t1=2.0, execution=QUIET)
    np.testing.assert_array_equal(a.x0, plain.x0)  # the noise's key leaves the starts as they were
    assert a.config["noise"] == {"sigma": 0.05, "dt": 1e-3, "solver": "ShARK"} and "noise" not in plain.config


def test_heun_is_accepted_for_additive_noise(setup):
    rollout = fatjax.simulate(
        setup.system,
        setup.controller,
        setup.x0,
        1.0,
        noise=ProcessNoise(0.05, solver=diffrax.Heun()),
        key=jax.random.key(1),
    )
    assert rollout.successful


def test_study_statistics_match_an_independent_euler_maruyama_loop(setup):
    """The final-error distribution of a noisy study against a plain numpy Euler-Maruyama
    loop of the same equations (other random numbers, its own starts from the same box):
    at each threshold the fractions below it must agree by a two-proportion z-test."""
    n, sigma, t1 = 384, 0.05, 10.0
    study = fatjax.montecarlo(
        setup.system,
        setup.controller,
        None,
        n,
        key=jax.random.key(0),
        t1=t1,
        noise=ProcessNoise(sigma),
        execution=QUIET,
    )
    assert study.n_failed == 0
    ours = np.max(study.final_error, axis=1)
    x0s = np.random.default_rng(1).uniform([-5, -5, -np.pi], [5, 5, np.pi], size=(n, 3))
    final = reference.unicycle_fat_euler_maruyama(
        x0s, setup.controller.basis.order, t1, sigma, 1.25e-4, np.random.default_rng(2)
    )
    theirs = reference.unicycle_final_error(final)
    for threshold in (0.03, 0.1, 0.3, 1.0):
        p, q = np.mean(ours < threshold), np.mean(theirs < threshold)
        pooled = (p + q) / 2
        z = (p - q) / np.sqrt(pooled * (1 - pooled) * 2 / n)
        assert abs(z) < 3.5, (threshold, p, q, z)


def test_the_cli_runs_a_noisy_study(capsys):
    assert main(["montecarlo", "unicycle", "--n", "8", "--t1", "1", "--noise", "0.02", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["noise"] == 0.02 and out["lockstep"] is False and out["n_failed"] == 0
