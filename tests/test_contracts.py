"""The contracts every plant, controller and robust term keeps, checked over the registry.

Every named plant of `fatjax.zoo.SETUPS` (plus a user's `ControlAffine` and a longer
chained form) is run through one battery: `G` has shape `(m, n)`, `G* G = I`, `P` is an
idempotent rank-`n` projection equal to `G G*`, closed forms equal the generic ones,
`error` wraps exactly the `rad` states, `default_box` has the state's shape. A new plant
joins by its registry entry. The abstract/final pattern is checked too: no class
overrides a concrete method of its abstract base, and fixed names are class variables.
"""

import dataclasses
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax import baselines, robust, samplers, zoo

rng = np.random.default_rng(0)

PLANTS = {name: build().system for name, build in zoo.SETUPS.items()}
PLANTS["chained6"] = fatjax.ChainedForm(6)
PLANTS["control-affine"] = fatjax.ControlAffine(
    fatjax.Unicycle().input_matrix, 3, 2, state_units=("m", "m", "rad"), input_units=("m/s", "rad/s")
)
NAMES = sorted(PLANTS)


def _states(system, count=12):
    """States where `G` has full rank and is well conditioned (the ball's `G` blows up at
    `v_o = +-pi/2`, where only its closed forms stay finite)."""
    try:
        low, high = samplers.default_box(system)
    except ValueError:
        low, high = -np.ones(system.state_dim), np.ones(system.state_dim)
    states = []
    while len(states) < count:
        x = rng.uniform(low, high)
        if np.linalg.cond(np.asarray(system.input_matrix(jnp.asarray(x)))) < 1e4:
            states.append(jnp.asarray(x))
    return states


def _spd(m):
    A = rng.normal(size=(m, m))
    return jnp.asarray(A @ A.T + m * np.eye(m))


@pytest.mark.parametrize("name", NAMES)
def test_dimensions_names_and_input_matrix_shape(name):
    system = PLANTS[name]
    m, n = system.state_dim, system.input_dim
    assert m > n >= 1
    assert len(system.state_names) == len(system.state_units) == m
    assert len(system.input_names) == len(system.input_units) == n
    x = jnp.zeros(m)
    assert system.input_matrix(x).shape == (m, n)
    assert system.pseudoinverse(x).shape == (n, m) and system.projector(x).shape == (m, m)
    assert system.xi(0.0, x).shape == (m,)


@pytest.mark.parametrize("weighted", [False, True], ids=["W=I", "W"])
@pytest.mark.parametrize("name", NAMES)
def test_pseudoinverse_and_projector(name, weighted):
    system = PLANTS[name]
    m, n = system.state_dim, system.input_dim
    W = _spd(m) if weighted else None
    for x in _states(system):
        G, Gs, P = system.input_matrix(x), system.pseudoinverse(x, W), system.projector(x, W)
        np.testing.assert_allclose(Gs @ G, np.eye(n), atol=1e-9)  # G* G = I
        np.testing.assert_allclose(P @ P, P, atol=1e-9)  # idempotent
        np.testing.assert_allclose(P, G @ Gs, atol=1e-9)
        assert np.linalg.matrix_rank(np.asarray(P), tol=1e-8) == n
        if W is None:
            np.testing.assert_allclose(P, P.T, atol=1e-12)  # orthogonal projection for W = I
            np.testing.assert_allclose(Gs, np.linalg.pinv(np.asarray(G)), atol=1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_closed_forms_are_the_generic_ones(name):
    system = PLANTS[name]
    for x in _states(system, 6):
        G = system.input_matrix(x)
        closed = system.closed_form_pseudoinverse(x), system.closed_form_projector(x)
        generic = fatjax.weighted_pseudoinverse(G), G @ fatjax.weighted_pseudoinverse(G)
        for form, reference in zip(closed, generic):
            if form is not None:
                np.testing.assert_allclose(form, reference, atol=1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_error_wraps_exactly_the_angles(name):
    system = PLANTS[name]
    angular = np.array([unit == "rad" for unit in system.state_units])
    x = jnp.asarray(rng.uniform(-10, 10, (7, system.state_dim)))
    error = np.asarray(system.error(x))
    np.testing.assert_array_equal(error[:, ~angular], np.asarray(x)[:, ~angular])
    np.testing.assert_array_equal(error[:, angular], np.asarray(fatjax.wrap_angle(x))[:, angular])
    assert np.all(error[:, angular] >= -np.pi) and np.all(error[:, angular] < np.pi)
    inside = jnp.asarray(rng.uniform(-3, 3, system.state_dim))
    np.testing.assert_array_equal(system.error(inside), inside)  # already wrapped: returned exactly


def test_wrap_angle_derivative_is_that_of_its_branches():
    # Its derivative is given directly (a custom_jvp): 1, as central differences say away
    # from the jumps at odd multiples of pi, forward and reverse.
    angles = jnp.asarray([-10.0, -3.0, 0.5, 3.0, 7.0, 20.0])
    step = 1e-6
    differences = (fatjax.wrap_angle(angles + step) - fatjax.wrap_angle(angles - step)) / (2 * step)
    np.testing.assert_allclose(differences, 1.0, rtol=1e-6)
    np.testing.assert_array_equal(jax.vmap(jax.grad(fatjax.wrap_angle))(angles), 1.0)
    _, tangent = jax.jvp(fatjax.wrap_angle, (angles,), (2 * jnp.ones_like(angles),))
    np.testing.assert_array_equal(tangent, 2.0)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_the_statistics_wrap_in_numpy_gives_jaxs_bits(dtype):
    # A study's final errors are taken on the host, in numpy; they must be what the model's
    # own wrap gives, bit for bit, at the jumps and for failed members' inf and nan too.
    turns = np.arange(-(2**20), 2**20, 4099.0)
    special = np.concatenate([turns * np.pi, turns * np.pi / 2, [np.pi, -np.pi, 0.0, -0.0, np.inf, -np.inf, np.nan]])
    angles = np.concatenate([rng.uniform(-1e6, 1e6, 5000), rng.uniform(-10, 10, 5000), special]).astype(dtype)
    x = np.stack([angles, angles[::-1]], axis=1)
    units = ("m", "rad")
    expected = np.abs(np.asarray(fatjax.wrap_angles(jnp.asarray(x), units)))
    ours = fatjax.statistics.final_error(x, units)
    assert ours.dtype == expected.dtype
    np.testing.assert_array_equal(ours.view(np.uint8), expected.view(np.uint8))


@pytest.mark.parametrize("name", NAMES)
def test_default_box(name):
    system = PLANTS[name]
    if isinstance(system, fatjax.ControlAffine):
        with pytest.raises(ValueError, match="fatjax.Box"):
            system.default_box()
        return
    low, high = samplers.default_box(system)
    assert low.shape == high.shape == (system.state_dim,) and np.all(low < high)
    assert fatjax.Box.default(system)(jax.random.key(0), 0).shape == (system.state_dim,)


@pytest.mark.parametrize("name", zoo.SYSTEM_NAMES)
def test_fixed_names_are_not_constructor_arguments(name):
    """A fixed plant's names and units are class variables: passing one is a TypeError,
    never a silent change (`Unicycle(state_units=("m", "m", "m"))` would stop wrapping)."""
    cls = type(PLANTS[name])
    fields = {field.name for field in dataclasses.fields(cls)}
    for attribute in ("state_names", "input_names", "state_units", "input_units"):
        if attribute not in fields:  # ChainedForm(n) derives them from n
            assert getattr(cls, attribute) == getattr(PLANTS[name], attribute)
            with pytest.raises(TypeError):
                cls(**{attribute: ("",) * PLANTS[name].state_dim})


def test_unicycle_units_cannot_be_changed():
    with pytest.raises(TypeError, match="state_units"):
        fatjax.Unicycle(state_units=("m", "m", "m"))
    assert fatjax.Unicycle.state_units == ("m", "m", "rad")


def _concrete_members(base):
    return {
        name: value
        for name, value in vars(base).items()
        if (inspect.isfunction(value) or isinstance(value, property))
        and not getattr(value.fget if isinstance(value, property) else value, "__isabstractmethod__", False)
        and not (name.startswith("__") and name.endswith("__"))
    }


FINAL_CLASSES = [
    (fatjax.AbstractSystem, [type(system) for system in PLANTS.values()] + [fatjax.RollingBall]),
    (fatjax.AbstractController, [fatjax.FATController, *(getattr(baselines, name) for name in baselines.__all__)]),
    (fatjax.AbstractSampler, [fatjax.Box, fatjax.Gaussian, fatjax.Grid, fatjax.InitialStates]),
    (fatjax.AbstractPerturbation, [fatjax.RandomBias, fatjax.RandomSinusoid, fatjax.ScaleParameter]),
    (fatjax.AbstractRobust, [fatjax.Sign, fatjax.Saturation, fatjax.Tanh]),
]


@pytest.mark.parametrize(("base", "classes"), FINAL_CLASSES, ids=lambda v: getattr(v, "__name__", ""))
def test_concrete_methods_are_never_overridden(base, classes):
    """equinox's abstract/final pattern: a method is abstract in the base and implemented
    once per final class, or concrete in the base and left alone."""
    concrete = _concrete_members(base)
    for cls in classes:
        assert not inspect.isabstract(cls), cls
        for name, value in concrete.items():
            assert inspect.getattr_static(cls, name) is value, f"{cls.__name__} overrides {base.__name__}.{name}"


@pytest.mark.parametrize("cls", [fatjax.Sign, fatjax.Saturation, fatjax.Tanh])
def test_robust_terms(cls):
    x = jnp.asarray([-3.0, -0.01, 0.0, 0.02, 5.0])
    term = cls(0.04)
    value = term(x)
    assert value.shape == x.shape and np.all(np.abs(value) <= 1)
    np.testing.assert_array_equal(term(-x), -value)  # odd
    expected = {"sign": np.sign(x), "saturation": np.clip(x / 0.04, -1, 1), "tanh": np.tanh(x / 0.04)}[term.name]
    np.testing.assert_allclose(value, expected, rtol=1e-15)
    assert robust.make_robust(term.name, 0.04) == term
    smooth = term.smooth()
    assert (smooth is term) != (cls is fatjax.Sign) and float(smooth.width) == 0.04
    with pytest.raises(ValueError, match="width must be"):
        cls(-1.0)
    with pytest.raises(ValueError, match="robust must be one of"):
        robust.make_robust("sigmoid")
