"""simulate's contract: compiles once per structure, vmaps, differentiates, fails loudly
on bad input and quietly (by result code) on a failed solve."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax

from .tracing import CountingBasis


def test_new_values_do_not_retrace():
    system = fatjax.Unicycle()

    def run(k, x0, delta, t1, gamma, window=3.0):
        basis = CountingBasis(fatjax.Legendre(2, window))
        controller = fatjax.FATController(basis, jnp.asarray(k), delta=delta, gamma=gamma, robust=fatjax.Tanh())
        return fatjax.simulate(system, controller, jnp.asarray(x0), t1, n_points=11)

    run([1.0, 2.0, 3.0], [1.0, 1.0, 0.5], 0.0, 2.0, 1.0)
    traced = CountingBasis.traces[0]
    assert traced > 0
    run([2.0, 1.0, 0.5], [0.3, -1.0, 2.0], 0.1, 3.5, 0.5, window=4.0)
    run(3.0, [2.0, 0.0, 0.0], [0.2, 0.1, 0.0], 1.0, 2.0)  # scalar gain and per-state delta are other shapes...
    assert CountingBasis.traces[0] > traced  # ...so they do retrace: the counter can fail
    traced = CountingBasis.traces[0]
    run(1.5, [1.0, 0.0, 0.0], [0.3, 0.2, 0.1], 1.5, 0.2, window=2.0)
    assert CountingBasis.traces[0] == traced


def test_vmap_over_x0_matches_loop():
    setup = fatjax.paper.unicycle(order=1, t1=3.0)
    x0s = jnp.array([[5.0, 5.0, jnp.pi], [1.0, -2.0, 0.3], [-3.0, 0.5, -1.0]])
    batched = jax.vmap(lambda x0: fatjax.simulate(setup.system, setup.controller, x0, setup.t1, n_points=21))(x0s)
    assert batched.xs.shape == (3, 21, 3) and batched.successful.shape == (3,)
    for i, x0 in enumerate(x0s):
        single = fatjax.simulate(setup.system, setup.controller, x0, setup.t1, n_points=21)
        np.testing.assert_allclose(batched.xs[i], single.xs, atol=1e-7)


def test_grad_wrt_gain_matches_finite_differences():
    system = fatjax.Unicycle()
    x0 = jnp.array([1.0, 0.5, 0.4])

    def loss(k):
        controller = fatjax.FATController(
            fatjax.Polynomial(1), fatjax.ConstantGain(k), delta=0.1, robust=fatjax.Tanh(0.2)
        )
        rollout = fatjax.simulate(
            system, controller, x0, 2.0, n_points=2, options=fatjax.SolveOptions(rtol=1e-11, atol=1e-12)
        )
        return jnp.sum(rollout.final_state**2)

    k = jnp.array([1.0, 1.5, 2.0])
    grad = jax.grad(loss)(k)
    h = 1e-5
    fd = np.array([(loss(k.at[i].add(h)) - loss(k.at[i].add(-h))) / (2 * h) for i in range(3)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5)
    assert np.all(np.isfinite(grad)) and np.any(np.abs(grad) > 1e-6)


def test_float32_runs_and_stays_close_to_float64():
    for setup in (fatjax.paper.unicycle(), fatjax.paper.rolling_ball()):
        r64 = fatjax.simulate(*setup, options=fatjax.SolveOptions(rtol=1e-5, atol=1e-7))
        r32 = fatjax.simulate(
            setup.system,
            setup.controller,
            setup.x0.astype(jnp.float32),
            setup.t1,
            options=fatjax.SolveOptions(rtol=1e-5, atol=1e-7),
        )
        assert r32.xs.dtype == jnp.float32 and r32.us.dtype == jnp.float32
        assert r32.successful
        np.testing.assert_allclose(np.asarray(r32.xs, float), np.asarray(r64.xs), atol=2e-3)


def test_failed_solve_is_a_result_code_or_an_error_on_request():
    setup = fatjax.paper.unicycle(order=2)
    rollout = fatjax.simulate(*setup, options=fatjax.SolveOptions(max_steps=5))
    assert fatjax.result_name(rollout.result) == "max_steps_reached"
    assert not rollout.successful
    with pytest.raises(Exception, match="max_steps|maximum number"):
        fatjax.simulate(*setup, options=fatjax.SolveOptions(max_steps=5), throw=True)


def test_rollout_fields():
    setup = fatjax.paper.rolling_ball(order=3, t1=2.0)
    rollout = fatjax.simulate(*setup, n_points=17)
    assert rollout.ts.shape == (17,) and float(rollout.ts[-1]) == 2.0 and float(rollout.ts[0]) == 0.0
    assert rollout.xs.shape == (17, 5) and rollout.us.shape == (17, 3) and rollout.ustar.shape == (17, 5)
    assert rollout.dhat.shape == (17, 4, 5)
    np.testing.assert_array_equal(rollout.dhat[0], 0.0)  # dhat(0) = 0, the paper's
    np.testing.assert_allclose(rollout.xs[0], setup.x0)
    assert int(rollout.num_steps) > 0
    custom = fatjax.simulate(*setup, ts=jnp.array([0.5, 1.0, 2.0]))
    np.testing.assert_allclose(custom.xs[-1], rollout.xs[-1], atol=1e-6)


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        (dict(x0=jnp.ones(4)), ValueError, "x0 must have shape \\(3,\\)"),
        (dict(x0=jnp.array([1.0, jnp.nan, 0.0])), ValueError, "x0 must be finite"),
        (dict(t1=0.0), ValueError, "t1 must be > t0"),
        (dict(t1=jnp.inf), ValueError, "t1 must be finite"),
        (dict(options="fast"), TypeError, "options must be a fatjax.SolveOptions"),
        (dict(n_points=1), ValueError, "n_points"),
        (dict(ts=jnp.array([2.0, 1.0])), ValueError, "ts must be non-decreasing"),
        (dict(system="unicycle"), TypeError, "system must be a fatjax system"),
        (dict(controller=None), TypeError, "controller must be a fatjax controller"),
    ],
)
def test_bad_simulate_arguments(change, error, match):
    setup = fatjax.paper.unicycle(order=1, t1=1.0)
    arguments = dict(system=setup.system, controller=setup.controller, x0=setup.x0, t1=setup.t1) | change
    positional = [arguments.pop(name) for name in ("system", "controller", "x0", "t1")]
    with pytest.raises(error, match=match):
        fatjax.simulate(*positional, **arguments)


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        (dict(rtol=-1.0), ValueError, "rtol"),
        (dict(max_steps=0), ValueError, "max_steps"),
        (dict(dt0=0.0), ValueError, "dt0"),
        (dict(solver="tsit5"), TypeError, "solver must be a diffrax solver"),
        (dict(adjoint=1), TypeError, "adjoint must be a diffrax adjoint"),
        (dict(stepsize_controller=diffrax.ConstantStepSize(), rtol=1e-3), ValueError, "not both"),
        (dict(pcoeff=-0.1), ValueError, "pcoeff"),
        (dict(icoeff=0.0), ValueError, "icoeff"),
        (dict(stepsize_controller=diffrax.PIDController(rtol=1e-3, atol=1e-5), pcoeff=0.4), ValueError, "not both"),
    ],
)
def test_bad_solve_options(change, error, match):
    with pytest.raises(error, match=match):
        fatjax.SolveOptions(**change)


def test_solve_options_replace_keeps_the_rest():
    options = fatjax.SolveOptions(diffrax.Dopri5(), max_steps=7).replace(rtol=1e-3)
    assert isinstance(options.solver, diffrax.Dopri5) and options.max_steps == 7
    assert options.tolerances == (1e-3, 1e-8)
    with pytest.raises(ValueError, match="PIDController"):
        fatjax.SolveOptions(stepsize_controller=diffrax.ConstantStepSize()).replace(atol=1.0)


def test_the_step_control_shortcut_is_diffraxs_pid_controller():
    """The default step control is diffrax's PI controller (pcoeff 0.4, icoeff 0.3), the
    same steps and final state, bit for bit, as `diffrax.PIDController(..., pcoeff,
    icoeff)`; `pcoeff=0, icoeff=1` is diffrax's I controller, other steps; a study's
    description tells the two apart."""
    setup = fatjax.paper.rolling_ball(t1=3.0)
    default = fatjax.SolveOptions()
    spelled = fatjax.SolveOptions(
        stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-8, pcoeff=0.4, icoeff=0.3)
    )
    integral = fatjax.SolveOptions(rtol=1e-6, atol=1e-8).replace(pcoeff=0.0, icoeff=1.0)
    pi, explicit, i = (fatjax.simulate(*setup, options=o) for o in (default, spelled, integral))
    assert int(pi.num_steps) == int(explicit.num_steps) != int(i.num_steps)
    np.testing.assert_array_equal(pi.final_state, explicit.final_state)
    assert integral.describe() != default.describe()
    assert (default.describe()["pcoeff"], default.describe()["icoeff"]) == (0.4, 0.3)
    assert (integral.describe()["pcoeff"], integral.describe()["icoeff"]) == (0.0, 1.0)
    # Tuning's gradient path keeps the I controller (fatjax/_defaults.py says why).
    objective = fatjax.OBJECTIVE_OPTIONS.describe()
    assert (objective["pcoeff"], objective["icoeff"]) == (0.0, 1.0)


def test_non_finite_state_is_its_own_result():
    """A solve that 'succeeds' through NaN states is `non_finite`, never successful."""
    setup = fatjax.paper.unicycle(order=1, t1=1.0)
    # A constant step size never rejects a step, so the NaN field is integrated through.
    options = fatjax.SolveOptions(stepsize_controller=diffrax.ConstantStepSize(), dt0=0.01)
    nan_plant = fatjax.ControlAffine(lambda x: jnp.full((3, 2), jnp.nan), state_dim=3, input_dim=2)
    rollout = fatjax.simulate(nan_plant, setup.controller, setup.x0, 1.0, options=options)
    assert fatjax.result_name(rollout.result) == "non_finite" and not rollout.successful
    with pytest.raises(Exception, match="NaN or inf"):
        fatjax.simulate(nan_plant, setup.controller, setup.x0, 1.0, options=options, throw=True)


@pytest.mark.parametrize(
    ("build", "error", "match"),
    [
        (lambda: fatjax.FATController(delta=-0.1), ValueError, "delta must be"),
        (lambda: fatjax.FATController(gamma=0.0), ValueError, "gamma must be"),
        (lambda: fatjax.FATController(robust="tanh"), TypeError, "robust must be a fatjax robust term"),
        (lambda: fatjax.Tanh(0.0), ValueError, "width must be"),
        (lambda: fatjax.FATController(basis="poly"), TypeError, "basis must be"),
        (lambda: fatjax.FATController(weight=-jnp.eye(3)), ValueError, "symmetric positive definite"),
        (lambda: fatjax.Polynomial(order=-1), ValueError, "order must be >= 0"),
        (lambda: fatjax.Polynomial(order=1.5), TypeError, "order must be an integer"),
        (lambda: fatjax.Legendre(2, window=0.0), ValueError, "window"),
        (lambda: fatjax.paper.unicycle(t1=-1.0), ValueError, "t1"),
    ],
)
def test_bad_controller_arguments(build, error, match):
    with pytest.raises(error, match=match):
        build()


def test_controller_shapes_checked_against_the_plant():
    system = fatjax.Unicycle()
    for controller, match in (
        (fatjax.FATController(gain=jnp.ones(5)), "gain gives diag K"),
        (fatjax.FATController(delta=jnp.ones(2)), "delta must be"),
        (fatjax.FATController(weight=jnp.eye(5)), "weight"),
        (fatjax.FATController(fatjax.Polynomial(1), dhat0=jnp.zeros((3, 3))), "dhat0 must have shape \\(2, 3\\)"),
    ):
        with pytest.raises(ValueError, match=match):
            fatjax.simulate(system, controller, jnp.ones(3), 1.0)


def test_dhat0_and_weight_are_used():
    system = fatjax.Unicycle()
    x0 = jnp.array([1.0, 1.0, 0.5])
    plain = fatjax.simulate(system, fatjax.FATController(fatjax.Polynomial(0)), x0, 1.0)
    started = fatjax.simulate(system, fatjax.FATController(fatjax.Polynomial(0), dhat0=jnp.ones((1, 3))), x0, 1.0)
    weighted = fatjax.simulate(
        system, fatjax.FATController(fatjax.Polynomial(0), weight=jnp.diag(jnp.array([1.0, 4.0, 1.0]))), x0, 1.0
    )
    assert not np.allclose(plain.xs, started.xs) and not np.allclose(plain.xs, weighted.xs)
    np.testing.assert_allclose(started.dhat[0], jnp.ones((1, 3)))


def test_jit_of_simulate_under_user_jit():
    setup = fatjax.paper.unicycle(order=1, t1=1.0)
    final = eqx.filter_jit(lambda x0: fatjax.simulate(setup.system, setup.controller, x0, setup.t1).final_state)
    np.testing.assert_allclose(final(setup.x0), fatjax.simulate(*setup).final_state, atol=1e-10)


def test_lockstep_batch_is_as_accurate_as_one_by_one():
    """`simulate_batch` shares one step size but controls every member's own error: each
    member is as close to a tight reference as its own solve is."""
    setup = fatjax.paper.rolling_ball(order=2, t1=4.0)
    x0s = jax.random.uniform(jax.random.key(3), (16, 5), minval=-1.0, maxval=1.0) * jnp.array([1.0, 1.0, 3.0, 3.0, 3.0])
    one = lambda x0, **kw: fatjax.simulate(setup.system, setup.controller, x0, setup.t1, n_points=41, **kw)
    exact = jax.vmap(lambda x0: one(x0, options=fatjax.SolveOptions(rtol=1e-11, atol=1e-12, max_steps=400_000)))(x0s)
    alone = jax.vmap(one)(x0s)
    batch = fatjax.simulate_batch(setup.system, setup.controller, x0s, setup.t1, n_points=41)
    assert batch.xs.shape == alone.xs.shape == (16, 41, 5) and batch.us.shape == (16, 41, 3)
    assert batch.successful.shape == (16,) and np.all(batch.successful)
    error_alone = np.max(np.abs(alone.xs - exact.xs), axis=(1, 2))
    error_batch = np.max(np.abs(batch.xs - exact.xs), axis=(1, 2))
    assert np.all(error_batch <= 2 * error_alone + 1e-7), (error_batch, error_alone)
    np.testing.assert_allclose(batch.us, exact.us, rtol=1e-4, atol=1e-6)


def test_lockstep_batch_of_plants():
    radii = jnp.array([0.5, 1.0, 1.5, 2.0])
    x0s = jnp.tile(jnp.array([1.0, 1.0, 0.5, 0.5, 0.5]), (4, 1))
    controller = fatjax.paper.rolling_ball().controller
    balls = jax.vmap(fatjax.RollingBall)(radii)
    batch = fatjax.simulate_batch(balls, controller, x0s, 2.0, batch_system=True, n_points=11)
    for i, radius in enumerate(radii):
        alone = fatjax.simulate(fatjax.RollingBall(radius), controller, x0s[i], 2.0, n_points=11)
        np.testing.assert_allclose(batch.xs[i], alone.xs, atol=1e-5)
    with pytest.raises(ValueError, match="x0s must have shape \\(batch, 5\\)"):
        fatjax.simulate_batch(fatjax.RollingBall(), controller, jnp.ones(5), 1.0)
