"""The contract a custom solver keeps: it is a drop-in for `diffrax.Tsit5`.

Each solver in `SOLVERS` is held to `diffrax.Tsit5` on the same problem: the same accepted
and rejected steps, and the same values to rounding (1e-10 in float64 at fixed save times,
1e-5 in float32), over every term structure diffrax's Tsit5 takes, both directions of
time, events, dense output, `vmap`, each adjoint and float32. Where rounding is amplified
(step times, an SDE's rough path) the tolerance says why. A few problems with a closed
form check the common answer too. A new solver joins the battery by being added to `SOLVERS`.
"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import fatjax

SOLVERS = [fatjax.Tsit5Unrolled]

# Tsit5 is not marked as converging to the Ito or the Stratonovich solution; diffrax says so
# on every SDE, for its own Tsit5 as for ours.
_sde_warning = pytest.mark.filterwarnings("ignore:.*is not marked as converging:UserWarning")


@pytest.fixture(params=SOLVERS, ids=lambda cls: cls.__name__)
def solver(request):
    return request.param()


def solve_both(solver, terms, t0, t1, dt0, y0, **kwargs):
    """(the solver's solution, `diffrax.Tsit5`'s) of one problem."""
    return tuple(diffrax.diffeqsolve(terms, s, t0, t1, dt0, y0, **kwargs) for s in (solver, diffrax.Tsit5()))


def assert_same(solution, reference, rtol=1e-10, atol=1e-10):
    """Same steps, outcome, times and states: the contract."""
    for key in ("num_steps", "num_accepted_steps", "num_rejected_steps"):
        np.testing.assert_array_equal(solution.stats[key], reference.stats[key], err_msg=key)
    assert np.all(solution.result == reference.result)
    close = lambda x, r: np.testing.assert_allclose(x, r, rtol=rtol, atol=atol)
    jax.tree.map(close, (solution.ts, solution.ys), (reference.ts, reference.ys))  # (None when only dense)


# Where the steps fall is not rounding-exact: the next step size divides by the error
# estimate, a sum of stages that nearly cancel, so summing them in another order moves it
# by up to ~1e-7 relative at tight tolerances, and the step times by ~1e-8. Values are
# compared at fixed save times, where that shift is second order.
STEP_TIMES_RTOL = 1e-7


def pid(rtol=1e-8, atol=1e-8):
    return diffrax.PIDController(rtol=rtol, atol=atol)


# A damped rotation, y' = A y: y(t) = e^(-t/2) R(-2t) y0.
_A = jnp.array([[-0.5, 2.0], [-2.0, -0.5]])
_Y0 = jnp.array([1.0, 0.5])
_TS = jnp.linspace(0.0, 2.0, 9)


def linear(t, y, args):
    return _A @ y


def linear_exact(t, y0=_Y0):
    c, s = jnp.cos(2 * t), jnp.sin(2 * t)
    return jnp.exp(-0.5 * t) * jnp.array([[c, s], [-s, c]]) @ y0


# Lotka-Volterra, a nonlinear ODE with parameters (a, b, c, d).
_THETA = jnp.array([1.5, 1.0, 3.0, 1.0])
_LV0 = jnp.array([1.0, 1.0])
_LV_TS = jnp.linspace(0.0, 10.0, 21)


def lotka_volterra(t, y, theta):
    prey, predator = y[0], y[1]
    a, b, c, d = theta[0], theta[1], theta[2], theta[3]
    return jnp.stack([a * prey - b * prey * predator, -c * predator + d * prey * predator])


def test_order_five_on_constant_steps(solver):
    errors = []
    for n in (16, 32, 64):
        # (dt0 as an array: a Python float is static under diffrax's jit, one compile per n)
        solution, reference = solve_both(solver, diffrax.ODETerm(linear), 0.0, 2.0, jnp.asarray(2.0 / n), _Y0)
        assert_same(solution, reference)
        errors.append(float(jnp.max(jnp.abs(solution.ys[-1] - linear_exact(2.0)))))
    slopes = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((slopes > 4.6) & (slopes < 5.4)), (errors, slopes)


def test_adaptive_steps_with_rejections(solver):
    # A first step far too large: the controller rejects, then settles.
    saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=_LV_TS), diffrax.SubSaveAt(steps=True)])
    solution, reference = solve_both(
        solver,
        diffrax.ODETerm(lotka_volterra),
        0.0,
        10.0,
        2.0,
        _LV0,
        args=_THETA,
        stepsize_controller=pid(),
        saveat=saveat,
    )
    assert int(reference.stats["num_rejected_steps"]) > 0
    for key in ("num_steps", "num_accepted_steps", "num_rejected_steps"):
        assert int(solution.stats[key]) == int(reference.stats[key]), key
    np.testing.assert_allclose(solution.ys[0], reference.ys[0], rtol=1e-10, atol=1e-10)
    n = int(reference.stats["num_accepted_steps"])
    np.testing.assert_allclose(solution.ts[1][:n], reference.ts[1][:n], rtol=STEP_TIMES_RTOL)


def test_reverse_time(solver):
    y2 = linear_exact(2.0)
    solution, reference = solve_both(
        solver,
        diffrax.ODETerm(linear),
        2.0,
        0.0,
        -0.1,
        y2,
        stepsize_controller=pid(1e-10, 1e-12),
        saveat=diffrax.SaveAt(ts=jnp.linspace(2.0, 0.0, 5)),
    )
    assert_same(solution, reference)
    np.testing.assert_allclose(solution.ys[-1], _Y0, rtol=1e-8)


def test_multiterm_of_odes(solver):
    # dt0=None: the initial step comes from the solver's `func`, a tuple of two fields here.
    # The two halves of `linear`: its decay and its rotation.
    decay = diffrax.ODETerm(lambda t, y, args: -0.5 * y)
    rotation = diffrax.ODETerm(lambda t, y, args: 2.0 * jnp.stack([y[1], -y[0]]))
    terms = diffrax.MultiTerm(decay, rotation)
    solution, reference = solve_both(
        solver, terms, 0.0, 2.0, None, _Y0, stepsize_controller=pid(1e-10, 1e-12), saveat=diffrax.SaveAt(ts=_TS)
    )
    assert_same(solution, reference)
    np.testing.assert_allclose(solution.ys, jax.vmap(linear_exact)(_TS), rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("jumps", [False, True], ids=["smooth", "jump_ts"])
def test_cde(solver, jumps):
    # dy = g(y) dX, X piecewise linear: the field is a (2, 2) matrix, not y-shaped. With the
    # knots as jump times, the stored last stage is thrown away at each one (made_jump).
    knots = jnp.linspace(0.0, 3.0, 7)
    path = diffrax.LinearInterpolation(ts=knots, ys=jnp.stack([knots, jnp.sin(3 * knots)], axis=-1))
    term = diffrax.ControlTerm(lambda t, y, args: jnp.array([[-y[0], 0.5], [y[1] * y[0], -0.2]]), path)
    controller = pid(1e-8, 1e-10)
    if jumps:
        controller = diffrax.ClipStepSizeController(controller, jump_ts=knots[1:-1])
    solution, reference = solve_both(
        solver, term, 0.0, 3.0, 0.1, _Y0, stepsize_controller=controller, saveat=diffrax.SaveAt(ts=knots * 0.9 + 0.1)
    )
    assert_same(solution, reference)


def _sde():
    brownian = diffrax.VirtualBrownianTree(0.0, 2.0, tol=1e-4, shape=(2,), key=jax.random.key(0))
    diffusion = lambda t, y, sigma: sigma * jnp.array([[y[0], 0.2], [0.1, y[1]]])
    drift = diffrax.ODETerm(lambda t, y, sigma: linear(t, y, None))
    return diffrax.MultiTerm(drift, diffrax.ControlTerm(diffusion, brownian))


def _sde_pid():
    # diffrax asks for the error order on an SDE: Tsit5's strong order 1/2 with general noise, plus 1/2.
    return diffrax.PIDController(rtol=1e-4, atol=1e-6, error_order=1.0)


@_sde_warning
def test_sde_with_virtual_brownian_tree(solver):
    # The last stage is reused on an SDE too, as diffrax does: the field does not depend on
    # the Brownian increment it is contracted with. On fixed steps, nothing but the order
    # of the sums differs.
    solution, reference = solve_both(
        solver,
        _sde(),
        0.0,
        2.0,
        0.05,
        _Y0,
        args=0.3,
        saveat=diffrax.SaveAt(ts=_TS),
        stepsize_controller=diffrax.ConstantStepSize(),
    )
    assert_same(solution, reference)
    # Adaptive: the same steps, but the ~1e-11 shift of the step times (STEP_TIMES_RTOL)
    # samples the Brownian path elsewhere, and it is rough: values move by ~3e-10.
    solution, reference = solve_both(
        solver, _sde(), 0.0, 2.0, 0.05, _Y0, args=0.3, saveat=diffrax.SaveAt(ts=_TS), stepsize_controller=_sde_pid()
    )
    assert int(reference.stats["num_rejected_steps"]) > 0
    assert_same(solution, reference, rtol=1e-8, atol=1e-8)


@_sde_warning
def test_sde_gradient_by_backsolve(solver):
    # The backsolve adjoint of an SDE flags its field as expensive: no reuse, `vf_prod`
    # stages. (Fixed steps: with adaptive ones, diffrax's own gradient moves by ~3e-6 when
    # y0 moves by 1e-15, so there is nothing to hold a second solver to.)
    def loss(y0, sigma, s):
        solution = diffrax.diffeqsolve(
            _sde(),
            s,
            0.0,
            2.0,
            0.05,
            y0,
            args=sigma,
            adjoint=diffrax.BacksolveAdjoint(),
            stepsize_controller=diffrax.ConstantStepSize(),
        )
        return jnp.sum(solution.ys**2)

    grads = [jax.grad(loss, argnums=(0, 1))(_Y0, 0.3, s) for s in (solver, diffrax.Tsit5())]
    assert all(np.all(np.isfinite(g)) and np.all(g != 0) for g in grads[0])
    jax.tree.map(lambda g, r: np.testing.assert_allclose(g, r, rtol=1e-10, atol=1e-12), *grads)


def test_event_with_root_find(solver):
    # x'' = -x from x=1 at rest: x first reaches 0 at t = pi/2.
    event = diffrax.Event(lambda t, y, args, **kwargs: y[0], root_finder=optx.Newton(rtol=1e-12, atol=1e-12))
    solution, reference = solve_both(
        solver,
        diffrax.ODETerm(lambda t, y, args: jnp.stack([y[1], -y[0]])),
        0.0,
        10.0,
        0.1,
        jnp.array([1.0, 0.0]),
        stepsize_controller=pid(),
        event=event,
    )
    assert_same(solution, reference)
    assert bool(solution.event_mask) and bool(reference.event_mask)
    np.testing.assert_allclose(solution.ts[-1], np.pi / 2, rtol=1e-9)


def test_dense_output(solver):
    solution, reference = solve_both(
        solver,
        diffrax.ODETerm(lotka_volterra),
        0.0,
        10.0,
        0.1,
        _LV0,
        args=_THETA,
        stepsize_controller=pid(),
        saveat=diffrax.SaveAt(dense=True),
    )
    assert_same(solution, reference)
    ts = jnp.linspace(0.0, 10.0, 37)
    np.testing.assert_allclose(
        jax.vmap(solution.evaluate)(ts), jax.vmap(reference.evaluate)(ts), rtol=1e-10, atol=1e-10
    )
    np.testing.assert_allclose(
        jax.vmap(solution.derivative)(ts), jax.vmap(reference.derivative)(ts), rtol=1e-9, atol=1e-9
    )


def test_dense_output_against_closed_form(solver):
    solution = diffrax.diffeqsolve(
        diffrax.ODETerm(linear),
        solver,
        0.0,
        2.0,
        0.1,
        _Y0,
        stepsize_controller=pid(1e-10, 1e-12),
        saveat=diffrax.SaveAt(dense=True),
    )
    ts = jnp.linspace(0.0, 2.0, 23)
    np.testing.assert_allclose(jax.vmap(solution.evaluate)(ts), jax.vmap(linear_exact)(ts), rtol=1e-8, atol=1e-9)


def test_vmap_over_initial_conditions(solver):
    y0s = jnp.array([[1.0, 1.0], [0.5, 2.0], [2.0, 0.3], [1.2, 1.1]])

    def batch(s):
        return jax.vmap(
            lambda y0: diffrax.diffeqsolve(
                diffrax.ODETerm(lotka_volterra),
                s,
                0.0,
                5.0,
                0.5,
                y0,
                args=_THETA,
                stepsize_controller=pid(),
                saveat=diffrax.SaveAt(ts=jnp.linspace(0.0, 5.0, 11)),
            )
        )(y0s)

    solution, reference = batch(solver), batch(diffrax.Tsit5())
    assert len(np.unique(reference.stats["num_steps"])) > 1  # members take their own steps
    assert_same(solution, reference)


def _lv_loss(theta, y0, s, adjoint):
    solution = diffrax.diffeqsolve(
        diffrax.ODETerm(lotka_volterra),
        s,
        0.0,
        3.0,
        0.1,
        y0,
        args=theta,
        stepsize_controller=pid(),
        saveat=diffrax.SaveAt(ts=jnp.linspace(0.0, 3.0, 7)),
        adjoint=adjoint,
    )
    return jnp.sum(solution.ys**2)


@pytest.mark.parametrize(
    "adjoint",
    [diffrax.RecursiveCheckpointAdjoint(), diffrax.DirectAdjoint(), diffrax.BacksolveAdjoint()],
    ids=["recursive_checkpoint", "direct", "backsolve"],
)
def test_gradient(solver, adjoint):
    grads = [jax.grad(_lv_loss, argnums=(0, 1))(_THETA, _LV0, s, adjoint) for s in (solver, diffrax.Tsit5())]
    assert all(np.all(np.isfinite(g)) and np.all(g != 0) for g in grads[0])
    jax.tree.map(lambda g, r: np.testing.assert_allclose(g, r, rtol=1e-9, atol=1e-12), *grads)


def test_forward_mode_jacobian(solver):
    jacobians = [
        jax.jacfwd(_lv_loss, argnums=(0, 1))(_THETA, _LV0, s, diffrax.ForwardMode()) for s in (solver, diffrax.Tsit5())
    ]
    assert all(np.all(np.isfinite(j)) and np.all(j != 0) for j in jacobians[0])
    jax.tree.map(lambda g, r: np.testing.assert_allclose(g, r, rtol=1e-9, atol=1e-12), *jacobians)


def test_gradient_of_a_steady_state_by_implicit_adjoint(solver):
    # y' = theta - y^3 settles at y* = theta^(1/3): dy*/dtheta = theta^(-2/3) / 3.
    def steady_state(theta, s):
        solution = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, theta: theta - y**3),
            s,
            0.0,
            jnp.inf,
            0.1,
            jnp.array([0.5, 1.0]),
            args=theta,
            stepsize_controller=pid(1e-10, 1e-10),
            event=diffrax.Event(diffrax.steady_state_event()),
            adjoint=diffrax.ImplicitAdjoint(),
            max_steps=4096,
        )
        return solution.ys[-1]

    theta = jnp.array([2.0, 0.5])
    # diffrax's implicit adjoint multiplies a time by the (int) direction of time, which
    # strict promotion refuses, for its own Tsit5 as for ours.
    with jax.numpy_dtype_promotion("standard"):
        jacobians = [jax.jacrev(steady_state)(theta, s) for s in (solver, diffrax.Tsit5())]
    np.testing.assert_allclose(jacobians[0], jacobians[1], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(jnp.diag(jacobians[0]), theta ** (-2 / 3) / 3, rtol=1e-6)


def test_float32(solver):
    # In float32, rounding alone can flip an accept/reject near the tolerance: on
    # Lotka-Volterra to t=10 at rtol=atol=1e-5, diffrax's Tsit5 rejects 13 steps in float64
    # and 14 in float32, ours 13 in float32. Held here where no decision is that close.
    f32 = jnp.float32
    term = diffrax.ODETerm(lambda t, y, args: _A.astype(f32) @ y)
    solution, reference = solve_both(
        solver,
        term,
        f32(0.0),
        f32(2.0),
        f32(0.5),
        _Y0.astype(f32),
        stepsize_controller=pid(1e-5, 1e-5),
        saveat=diffrax.SaveAt(ts=_TS.astype(f32)),
    )
    assert solution.ys.dtype == f32 and solution.ts.dtype == f32
    assert int(reference.stats["num_rejected_steps"]) > 0
    assert_same(solution, reference, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(solution.ys, jax.vmap(linear_exact)(_TS).astype(f32), rtol=1e-4, atol=1e-5)
