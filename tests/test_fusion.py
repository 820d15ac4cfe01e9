"""`for_fusion`, the batch field's rewrite: small products the same values as numpy's,
no `dot` left where one was small, the others left alone, transcendentals materialised
with their exact values, float64 sin and cos within an ulp of numpy's (correctly rounded
here) with one branch for a batch, calls inlined, the same derivatives; over the
registry's plants, the rewritten closed loop equals the plain one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import fatjax
from fatjax import zoo
from fatjax._fusion import _sin_cos, for_fusion
from fatjax._simulate import _flat, _lockstep_vector_field, _vector_field

rng = np.random.default_rng(0)


def _primitives(fn, *args) -> set[str]:
    return {eqn.primitive.name for eqn in jax.make_jaxpr(fn)(*args).jaxpr.eqns}


@pytest.mark.parametrize(
    "fn, reference, shapes",
    [
        (lambda a, b: a @ b, np.matmul, [(3, 3), (3,)]),  # P(x) u*
        (lambda a, b: a @ b, np.matmul, [(4,), (4, 2)]),  # psi @ dhat
        (lambda a, b: a @ b, np.matmul, [(2, 5), (5, 3)]),
        (
            lambda a, b: jnp.tensordot(a, b, axes=([0], [1])),
            lambda a, b: np.tensordot(a, b, axes=([0], [1])),
            [(3, 2), (4, 3)],
        ),
        (jnp.vdot, np.vdot, [(6,), (6,)]),
    ],
)
def test_small_products_are_written_out_with_numpys_values(fn, reference, shapes):
    a, b = (rng.normal(size=shape) for shape in shapes)
    written = for_fusion(fn)
    assert "dot_general" in _primitives(fn, a, b)
    assert "dot_general" not in _primitives(written, a, b)
    np.testing.assert_allclose(written(a, b), reference(a, b), rtol=1e-13)


def test_long_and_batched_products_stay_dots():
    long = rng.normal(size=(3, 40)), rng.normal(size=40)
    batched = rng.normal(size=(5, 3, 3)), rng.normal(size=(5, 3))
    matvecs = lambda a, b: jnp.einsum("bij,bj->bi", a, b)
    assert "dot_general" in _primitives(for_fusion(lambda a, b: a @ b), *long)
    assert "dot_general" in _primitives(for_fusion(matvecs), *batched)
    np.testing.assert_allclose(for_fusion(matvecs)(*batched), np.einsum("bij,bj->bi", *batched), rtol=1e-13)


def test_derivatives_match_finite_differences():
    a, b = rng.normal(size=(3, 3)), rng.normal(size=3)
    f = for_fusion(lambda a, b: jnp.sin(a @ b) @ b)
    grad = jax.grad(f, argnums=(0, 1))(a, b)
    eps = 1e-6
    for k, (x, g) in enumerate(zip((a, b), grad)):
        for index in np.ndindex(x.shape):
            up, down = [np.array(a), np.array(b)], [np.array(a), np.array(b)]
            up[k][index] += eps
            down[k][index] -= eps
            assert float(g[index]) == pytest.approx((float(f(*up)) - float(f(*down))) / (2 * eps), rel=1e-6, abs=1e-9)


def test_transcendentals_are_materialised_with_their_values():
    # A value read by several fused entries is computed once: through a reduction, which
    # must give the value itself, infinities and NaNs included.
    f = lambda x: jnp.stack([jnp.tanh(x[0]) * x[1], jnp.tanh(x[0]) * x[2], jnp.exp(x[1]) + jnp.sqrt(x[2])])
    written = for_fusion(f)
    assert "reduce_max" in _primitives(written, jnp.ones(3))
    assert "reduce_max" not in _primitives(f, jnp.ones(3))
    for x in ([0.3, -1.2, 2.0], [np.inf, 1.0, 1.0], [np.nan, 1.0, 1.0], [0.0, -np.inf, 0.0], [1e300, 800.0, 4.0]):
        np.testing.assert_array_equal(jax.jit(written)(jnp.array(x)), jax.jit(f)(jnp.array(x)))


def _ulps(got, want):
    return np.abs(np.asarray(got) - want) / np.spacing(np.abs(want))


def test_sin_cos_within_an_ulp_of_numpy():
    # numpy's sin and cos round correctly here (XLA's give the same bits); the hard cases
    # are the doubles nearest multiples of pi/2, where the reduction cancels the most.
    # Through `for_fusion`, so that an angle beyond the reduction takes its branch.
    pair = jax.jit(for_fusion(lambda x: (jnp.sin(x), jnp.cos(x))))
    multiples = np.arange(-(2**20) + 1, 2**20, 97) * (np.pi / 2)
    angles = [
        rng.uniform(-np.pi / 4, np.pi / 4, 200_000),
        rng.uniform(-50.0, 50.0, 200_000),
        rng.uniform(-1.6e6, 1.6e6, 200_000),
        np.concatenate([multiples, np.nextafter(multiples, np.inf), np.nextafter(multiples, -np.inf)]),
        np.array([1e-9, -1e-300, 5e-324, 2.0**-27, -(2.0**-28)]),  # where sin(x) is x
        rng.uniform(1.7e6, 1e12, 1_000),  # beyond the reduction: XLA's own
        np.array([2.0**19 * np.pi, -(2.0**19) * np.pi, 1e300, 0.3]),
    ]
    for x in angles:
        sin, cos = pair(jnp.asarray(x))
        assert _ulps(sin, np.sin(x)).max() <= 1.0 and _ulps(cos, np.cos(x)).max() <= 1.0
    # -0.0 keeps its sign and NaN stays NaN in the reduction; infinities take the branch.
    for x in ([0.0, -0.0, np.nan], [np.inf, -np.inf, 1.0]):
        sin, cos = (np.asarray(value) for value in pair(jnp.array(x)))
        with np.errstate(invalid="ignore"):  # numpy warns of sin(inf)
            want_sin, want_cos = np.sin(x), np.cos(x)
        np.testing.assert_array_equal(sin, want_sin)
        np.testing.assert_array_equal(np.signbit(sin), np.signbit(want_sin))
        np.testing.assert_array_equal(cos, want_cos)
    # `_sin_cos` alone is for the reduction's range: beyond it, NaN, never a wrong number.
    beyond = np.asarray(_sin_cos(jnp.array([2.0**19 * np.pi, -1e300, np.inf])))
    assert np.isnan(beyond).all()


def test_sin_cos_branch_once_for_a_named_batch():
    # Under the lockstep field's vmap the members decide together: one `cond` for the
    # batch and the whole field, however many angles it has, not both ways for every
    # member; one member beyond the reduction takes the batch there, and changes no other
    # member's bits (a study's independent members depend on themselves alone).
    f = lambda x: jnp.sin(x) * jnp.cos(x) + jnp.cos(2.0 * x) + jnp.sin(x**2)
    batched = jax.vmap(for_fusion(f, axis_name="members"), axis_name="members")
    x = jnp.asarray(rng.uniform(-5.0, 5.0, 64))
    eqns = jax.make_jaxpr(batched)(x).jaxpr.eqns
    assert [eqn.primitive.name for eqn in eqns].count("cond") == 1
    assert "select_n" not in _primitives(batched, x)
    beyond = x.at[7].set(3e9)
    within, across = (np.asarray(jax.jit(batched)(angles)) for angles in (x, beyond))
    np.testing.assert_allclose(within, f(x), rtol=0, atol=1e-15)  # 2 ulps of 3
    np.testing.assert_allclose(across, f(beyond), rtol=0, atol=1e-15)
    others = np.arange(64) != 7
    np.testing.assert_array_equal(across[others], within[others])


def test_calls_are_inlined():
    # The closed forms of P(x) are checkpointed, and jnp's functions are jitted: the
    # products and transcendentals inside them are rewritten too.
    inner = jax.checkpoint(lambda a, b: jnp.sin(a) @ b)
    f = jax.jit(lambda a, b: inner(a, b) + jnp.cumsum(b))
    a, b = rng.normal(size=(3, 3)), rng.normal(size=3)
    assert "dot_general" not in _primitives(for_fusion(f), a, b)
    assert "cond" in _primitives(for_fusion(f), a, b)  # _sin_cos's
    np.testing.assert_allclose(for_fusion(f)(a, b), f(a, b), rtol=1e-13)


def test_pytrees_and_static_parts_pass_through():
    # A module holding a function (as a user's plant may) and a tuple of outputs.
    system = fatjax.ControlAffine(fatjax.Unicycle().input_matrix, 3, 2)
    x = jnp.array([0.3, -0.2, 1.1])
    fn = lambda system, x: (system.projector(x) @ x, system.input_matrix(x))
    for got, want in zip(for_fusion(fn)(system, x), fn(system, x)):
        np.testing.assert_allclose(got, want, rtol=1e-13)


@pytest.mark.parametrize("name", sorted(zoo.SETUPS))
def test_closed_loop_written_out_equals_the_model(name):
    setup = zoo.SETUPS[name]()
    system, controller = setup.system, setup.controller
    x = jnp.asarray(setup.x0, dtype=float) * 0.7 + 0.1
    state = (x, controller.init(system, x))
    field = lambda t, state: _vector_field(t, state, (system, controller))
    for got, want in zip(jax.tree.leaves(for_fusion(field)(1.3, state)), jax.tree.leaves(field(1.3, state))):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_lockstep_field_has_no_small_dots():
    setup = fatjax.paper.unicycle()
    x0s = jnp.tile(setup.x0, (4, 1))
    z0s = jax.vmap(lambda x: setup.controller.init(setup.system, x))(x0s)
    unravel = ravel_pytree((x0s[0], z0s[0]))[1]
    ys = jax.vmap(lambda x, z: ravel_pytree((x, z))[0])(x0s, z0s)
    args = (setup.system, setup.controller)
    field = lambda ys: _lockstep_vector_field(False, unravel, 1.0, ys, args)
    assert "dot_general" in _primitives(lambda ys: jax.vmap(lambda y: _flat(unravel)(1.0, y, args))(ys), ys)
    assert "dot_general" not in _primitives(field, ys)
