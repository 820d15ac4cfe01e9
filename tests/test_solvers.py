"""`Unrolled` against diffrax's own methods: the same steps, solution, dense output and
gradients; a closed form; float32; the lockstep batch solve; every method it takes."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax


def test_it_is_the_default_and_every_method_it_takes_is_fsal():
    solver = fatjax.SolveOptions().solver
    assert isinstance(solver, fatjax.Unrolled) and isinstance(solver.method, diffrax.Tsit5)
    for method in fatjax.solvers.METHODS:
        tableau = method.tableau
        # What the unrolled step relies on: the last stage is taken at the solution.
        np.testing.assert_array_equal(tableau.a_lower[-1], tableau.b_sol[:-1])
        assert tableau.b_sol[-1] == 0
    with pytest.raises(TypeError, match="method must be one of"):
        fatjax.Unrolled(diffrax.Heun())


@pytest.mark.parametrize("method", [diffrax.Dopri5, diffrax.Dopri8, diffrax.Bosh3], ids=lambda m: m.__name__)
def test_every_method_unrolled_takes_its_steps_and_dense_output(method):
    """The other methods, held to diffrax's own on the paper's unicycle (in lockstep too):
    under diffrax's integral controller the same accepted steps and the saved points (dense
    output) to rounding; under the default PI controller the same solution to the
    tolerance."""
    setup = fatjax.paper.unicycle(t1=3.0)
    x0s = jax.random.uniform(jax.random.key(1), (4, 3), minval=-3.0, maxval=3.0)

    def run(solver, batch, **control):
        options = fatjax.SolveOptions(solver, **control)
        if batch:
            return fatjax.simulate_batch(setup.system, setup.controller, x0s, 3.0, n_points=31, options=options)
        return jax.vmap(
            lambda x0: fatjax.simulate(setup.system, setup.controller, x0, 3.0, n_points=31, options=options)
        )(x0s)

    # The integral controller's next step does not depend on the last one's, so a
    # last-digit difference in an error estimate (the unrolled stages sum in another order)
    # is forgotten in a step; the PI controller carries it along the step sequence.
    integral = dict(pcoeff=0.0, icoeff=1.0)
    for batch in (False, True):
        unrolled, reference = run(fatjax.Unrolled(method()), batch, **integral), run(method(), batch, **integral)
        np.testing.assert_array_equal(unrolled.num_steps, reference.num_steps)
        np.testing.assert_allclose(unrolled.xs, reference.xs, rtol=1e-9, atol=1e-10)
        unrolled, reference = run(fatjax.Unrolled(method()), batch), run(method(), batch)
        np.testing.assert_allclose(unrolled.xs, reference.xs, rtol=0, atol=1e-4)


def test_closed_form_and_dense_output():
    ts = jnp.linspace(0.0, 2.0, 9)
    solution = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: -y + jnp.sin(t)),
        fatjax.Tsit5Unrolled(),
        0.0,
        2.0,
        None,
        jnp.array(1.0),
        stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12),
        saveat=diffrax.SaveAt(ts=ts),
    )
    # y' = -y + sin t, y(0) = 1: y = 1.5 e^-t + (sin t - cos t) / 2.
    exact = 1.5 * jnp.exp(-ts) + (jnp.sin(ts) - jnp.cos(ts)) / 2
    np.testing.assert_allclose(solution.ys, exact, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("make", [fatjax.paper.unicycle, fatjax.paper.rolling_ball], ids=["unicycle", "ball"])
def test_same_steps_and_solution_as_diffrax_tsit5(make):
    setup = make(t1=4.0)
    low, high = setup.system.default_box()
    x0s = jax.random.uniform(
        jax.random.key(0), (6, setup.system.state_dim), minval=np.asarray(low), maxval=np.asarray(high)
    )

    def batch(solver):
        return jax.vmap(
            lambda x0: fatjax.simulate(
                setup.system, setup.controller, x0, setup.t1, options=fatjax.SolveOptions(solver), n_points=41
            )
        )(x0s)

    unrolled, reference = batch(fatjax.Tsit5Unrolled()), batch(diffrax.Tsit5())
    np.testing.assert_array_equal(unrolled.num_steps, reference.num_steps)
    np.testing.assert_allclose(unrolled.xs, reference.xs, rtol=1e-9, atol=1e-10)  # saved points: the dense output
    np.testing.assert_allclose(unrolled.dhat, reference.dhat, rtol=1e-9, atol=1e-10)
    # The lockstep batch solve (one step size for all) takes it as well.
    lockstep = fatjax.simulate_batch(setup.system, setup.controller, x0s, setup.t1, n_points=41)
    lockstep_reference = fatjax.simulate_batch(
        setup.system, setup.controller, x0s, setup.t1, n_points=41, options=fatjax.SolveOptions(diffrax.Tsit5())
    )
    np.testing.assert_array_equal(lockstep.num_steps, lockstep_reference.num_steps)
    np.testing.assert_allclose(lockstep.xs, lockstep_reference.xs, rtol=1e-9, atol=1e-10)


def test_same_gradient_as_diffrax_tsit5():
    setup = fatjax.paper.unicycle(t1=3.0)

    def final_cost(gamma, solver):
        controller = fatjax.FATController(setup.controller.basis, setup.controller.gain, gamma=gamma)
        return jnp.sum(
            fatjax.simulate(
                setup.system, controller, setup.x0, setup.t1, options=fatjax.SolveOptions(solver)
            ).final_state
            ** 2
        )

    gamma = jnp.array([1.0, 0.8, 1.2])
    unrolled = jax.grad(final_cost)(gamma, fatjax.Tsit5Unrolled())
    reference = jax.grad(final_cost)(gamma, diffrax.Tsit5())
    assert np.all(np.isfinite(unrolled)) and np.all(unrolled != 0)
    np.testing.assert_allclose(unrolled, reference, rtol=1e-8)


def test_float32_stays_float32():
    setup = fatjax.paper.unicycle(t1=3.0)
    x0 = jnp.asarray(setup.x0, jnp.float32)
    rollout = fatjax.simulate(setup.system, setup.controller, x0, setup.t1)
    reference = fatjax.simulate(setup.system, setup.controller, setup.x0, setup.t1)
    assert rollout.xs.dtype == jnp.float32 and rollout.successful
    np.testing.assert_allclose(rollout.final_state, reference.final_state, atol=2e-3)
