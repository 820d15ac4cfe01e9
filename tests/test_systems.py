"""Plants, pseudoinverses and projections: properties, closed forms, the ball's singularity."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import sympy as sp

import fatjax

from . import reference

rng = np.random.default_rng(0)


def _states(m, count=20):
    return rng.uniform(-3, 3, size=(count, m))


@pytest.mark.parametrize("system", [fatjax.Unicycle(), fatjax.RollingBall(0.8)])
@pytest.mark.parametrize("weighted", [False, True])
def test_projection_properties(system, weighted):
    m, n = system.state_dim, system.input_dim
    W = None
    if weighted:
        A = rng.normal(size=(m, m))
        W = jnp.asarray(A @ A.T + m * np.eye(m))
    for x in _states(m):
        x = jnp.asarray(x)
        G, Gs, P = system.input_matrix(x), system.pseudoinverse(x, W), system.projector(x, W)
        np.testing.assert_allclose(Gs @ G, np.eye(n), atol=1e-10)  # G* G = I
        np.testing.assert_allclose(P @ P, P, atol=1e-10)  # idempotent
        assert np.linalg.matrix_rank(np.asarray(P), tol=1e-8) == n
        np.testing.assert_allclose(P, G @ Gs, atol=1e-10)
        if W is None:
            np.testing.assert_allclose(P, P.T, atol=1e-12)  # orthogonal projection for W = I


def test_generic_pseudoinverse_matches_numpy():
    for x in _states(5):
        G = reference.rolling_ball_G(x, 1.3)
        W = np.diag(rng.uniform(0.5, 2.0, 5))
        np.testing.assert_allclose(fatjax.weighted_pseudoinverse(jnp.asarray(G)), np.linalg.pinv(G), atol=1e-9)
        np.testing.assert_allclose(
            fatjax.weighted_pseudoinverse(jnp.asarray(G), jnp.asarray(W)), reference.pseudoinverse(G, W), atol=1e-9
        )


@pytest.mark.parametrize("system", [fatjax.Unicycle(), fatjax.RollingBall(0.6)])
def test_closed_forms_match_generic(system):
    generic = fatjax.ControlAffine(system.input_matrix, system.state_dim, system.input_dim)
    for x in _states(system.state_dim):
        x = jnp.asarray(x)
        if system.state_dim == 5 and abs(np.cos(x[3])) < 0.1:
            continue  # the generic normal equations lose accuracy near v_o = pi/2
        np.testing.assert_allclose(system.pseudoinverse(x), generic.pseudoinverse(x), atol=1e-9)
        np.testing.assert_allclose(system.projector(x), generic.projector(x), atol=1e-9)


def test_ball_closed_forms_rederived_symbolically():
    """Derive G* = (G^T G)^-1 G^T and P = G G* from eq. (28) with sympy; prove the
    singularity-free closed forms (PAPER.md's repaired eq. 30, and G* derived the same way)
    equal them exactly, each difference's numerator reducing to zero modulo
    sin^2 + cos^2 = 1; then check fatjax computes those closed forms, at v_o = pi/2 too."""
    R, a, b, s, c = sp.symbols("R a b s c", real=True)  # a, b = sin, cos psi; s, c = sin, cos v_o
    G = sp.Matrix([[0, R, 0], [-R, 0, 0], [-a / c, -b / c, 0], [-b, a, 0], [-a * s / c, -b * s / c, -1]])
    A = G.T * G
    Gstar = A.adjugate() * G.T / A.det()
    P = G * Gstar
    g1, e = 1 + R**2, 1 + R**2 * c**2
    D = g1 * e
    P_closed = sp.Matrix(
        [
            [R**2 * (R**2 * c**2 + a**2 + b**2 * c**2) / D, R**2 * a * b * s**2 / D, -R * b * c / e, R * a / g1, 0],
            [R**2 * a * b * s**2 / D, R**2 * (1 + R**2 - R**2 * s**2 - a**2 * s**2) / D, R * a * c / e, R * b / g1, 0],
            [-R * b * c / e, R * a * c / e, 1 / e, 0, 0],
            [R * a / g1, R * b / g1, 0, 1 / g1, 0],
            [0, 0, 0, 0, 1],
        ]
    )
    Gstar_closed = sp.Matrix(
        [
            [-R * a * b * s**2 / D, -R * (g1 * c**2 + b**2 * s**2) / D, -a * c / e, -b / g1, 0],
            [R * (1 + R**2 * c**2 - b**2 * s**2) / D, R * a * b * s**2 / D, -b * c / e, a / g1, 0],
            [-R * b * s * c / e, R * a * s * c / e, s / e, 0, -1],
        ]
    )
    ideal = [a**2 + b**2 - 1, s**2 + c**2 - 1]
    for derived, closed in ((Gstar, Gstar_closed), (P, P_closed)):
        for entry in derived - closed:
            numerator, _ = sp.fraction(sp.together(entry))
            assert sp.reduced(sp.expand(numerator), ideal, a, s, b, c, R)[1] == 0

    evaluate = {name: sp.lambdify((R, a, b, s, c), m, "numpy") for name, m in (("G*", Gstar_closed), ("P", P_closed))}
    states = list(_states(5)) + [
        np.array([0.2, -0.1, 0.4, np.pi / 2, 0.9]),
        np.array([0.0, 0.0, 0.0, -np.pi / 2, -2.0]),
    ]
    for radius in (0.5, 1.0, 1.7):
        ball = fatjax.RollingBall(radius)
        for x in states:
            trig = (radius, np.sin(x[4]), np.cos(x[4]), np.sin(x[3]), np.cos(x[3]))
            np.testing.assert_allclose(ball.pseudoinverse(jnp.asarray(x)), evaluate["G*"](*trig), atol=1e-12)
            np.testing.assert_allclose(ball.projector(jnp.asarray(x)), evaluate["P"](*trig), atol=1e-12)


def test_ball_singularity_is_finite():
    x = jnp.array([0.3, 0.2, 0.1, jnp.pi / 2, 0.7])
    ball = fatjax.RollingBall(1.0)
    assert not np.all(np.isfinite(ball.input_matrix(x)[2])) or np.max(np.abs(ball.input_matrix(x))) > 1e10
    assert np.all(np.isfinite(ball.pseudoinverse(x))) and np.all(np.isfinite(ball.projector(x)))
    setup = fatjax.paper.rolling_ball(order=1, t1=2.0, x0=x)
    rollout = fatjax.simulate(*setup)
    assert rollout.successful
    assert np.all(np.isfinite(rollout.xs)) and np.all(np.isfinite(rollout.us))


def test_control_affine_checks_shapes_eagerly():
    with pytest.raises(ValueError, match="input_matrix"):
        fatjax.ControlAffine(lambda x: jnp.zeros((3, 3)), state_dim=3, input_dim=2)
    with pytest.raises(ValueError, match="input_dim"):
        fatjax.ControlAffine(lambda x: jnp.zeros((3, 3)), state_dim=3, input_dim=3)
    with pytest.raises(TypeError, match="input_matrix"):
        fatjax.ControlAffine("G", state_dim=3, input_dim=2)
    with pytest.raises(ValueError, match="state_names"):
        fatjax.ControlAffine(lambda x: jnp.zeros((3, 2)), state_dim=3, input_dim=2, state_names=("a", "b"))
    with pytest.raises(ValueError, match="radius"):
        fatjax.RollingBall(-1.0)


def test_names_and_units():
    assert fatjax.Unicycle().state_names == ("x", "y", "theta")
    assert fatjax.RollingBall().input_names == ("omega_x", "omega_y", "omega_z")
    assert len(fatjax.RollingBall().state_units) == 5


@pytest.mark.parametrize("name", fatjax.BASIS_NAMES)
def test_bases_shapes(name):
    basis = fatjax.make_basis(name, 3, 10.0, fatjax.Unicycle())
    x = jnp.array([0.5, -1.0, 0.3])
    values = jax.vmap(lambda t: basis(t, x))(jnp.linspace(0, 12, 7))
    assert values.shape == (7, basis.size) and np.all(np.isfinite(values))


def test_state_bases_match_numpy():
    x, t = np.array([0.5, -1.0, 0.3]), 1.7
    product = fatjax.StateProduct(fatjax.Polynomial(2), (0, 2))(t, jnp.asarray(x))
    b = t ** np.arange(3)
    np.testing.assert_allclose(product, np.concatenate([b, x[0] * b, x[2] * b]), rtol=1e-12)
    fourier = fatjax.StateFourier((1, 2), period=4.0)(t, jnp.asarray(x))
    w = 2 * np.pi / 4.0
    np.testing.assert_allclose(
        fourier,
        [1.0, x[1] * np.cos(w * t), x[2] * np.cos(w * t), x[1] * np.sin(w * t), x[2] * np.sin(w * t)],
        rtol=1e-12,
    )
    centers = np.array([[0.0, 0.0, 0.0], [1.0, -1.0, 0.0]])
    radial = fatjax.Radial(centers, 0.5)(t, jnp.asarray(x))
    np.testing.assert_allclose(radial[1:], np.exp(-0.5 * np.sum((x - centers) ** 2, axis=1) / 0.25), rtol=1e-12)
    assert radial[0] == 1.0
    custom = fatjax.Custom(lambda t, x: jnp.array([x[0] * t, jnp.sin(x[1])]), 2)(t, jnp.asarray(x))
    np.testing.assert_allclose(custom, [x[0] * t, np.sin(x[1])], rtol=1e-12)
    grid = fatjax.Radial.on_box([-1.0, -1.0, 0.0], [1.0, 1.0, 0.0], per_state=3)
    assert grid.centers.shape == (27, 3) and float(grid.radius) == 1.0


def test_state_bases_refuse_what_does_not_fit():
    with pytest.raises(ValueError, match="states"):
        fatjax.StateProduct(fatjax.Polynomial(1), (0, 0))
    with pytest.raises(ValueError, match="past the plant"):
        fatjax.FATController(fatjax.StateFourier((3,))).check(fatjax.Unicycle())
    with pytest.raises(ValueError, match="coordinates"):
        fatjax.FATController(fatjax.Radial(np.zeros((2, 5)))).check(fatjax.Unicycle())
    with pytest.raises(ValueError, match="needs the plant"):
        fatjax.make_basis("radial", 2)
    with pytest.raises(TypeError, match="fn must be"):
        fatjax.Custom(3, 2)


def test_bases_match_numpy():
    ts = np.linspace(0, 10, 11)
    x = jnp.zeros(3)
    s = 2 * ts / 10 - 1
    poly = np.stack([fatjax.Polynomial(4)(t, x) for t in ts])
    np.testing.assert_allclose(poly, ts[:, None] ** np.arange(5), rtol=1e-12)
    for basis, evaluate in (
        (fatjax.Legendre(5, 10.0), np.polynomial.legendre.legval),
        (fatjax.Chebyshev(5, 10.0), np.polynomial.chebyshev.chebval),
    ):
        got = np.stack([basis(t, x) for t in ts])
        want = np.stack([evaluate(s, np.eye(6)[i]) for i in range(6)], axis=1)
        np.testing.assert_allclose(got, want, atol=1e-12)
    fourier = np.stack([fatjax.Fourier(2, 5.0)(t, x) for t in ts])
    w = 2 * np.pi / 5
    np.testing.assert_allclose(
        fourier,
        np.stack([np.ones_like(ts), np.cos(w * ts), np.sin(w * ts), np.cos(2 * w * ts), np.sin(2 * w * ts)], 1),
        atol=1e-12,
    )
    bumps = np.stack([fatjax.GaussianBumps([0.0, 5.0], 2.0)(t, x) for t in ts])
    np.testing.assert_allclose(bumps, np.exp(-0.5 * ((ts[:, None] - np.array([0.0, 5.0])) / 2.0) ** 2), rtol=1e-12)


def test_gains():
    gain = fatjax.paper.unicycle_gain()
    np.testing.assert_allclose(gain(1.0), [5.0, 5.0, np.exp(1.5) / 50])
    np.testing.assert_allclose(
        fatjax.paper.rolling_ball_gain()(0.0), np.exp(0.5) * np.array([0.1, 0.1, 0.1, 0.5, 0.04])
    )
    with pytest.raises(ValueError, match="a \\+ b"):
        fatjax.ExponentialGain(a=0.0, b=0.0)
    with pytest.raises(ValueError, match="k must be"):
        fatjax.ConstantGain(-1.0)
