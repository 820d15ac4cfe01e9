"""Lie brackets and the accessibility rank: closed forms, the paper's ranks, degenerate plants."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax.analysis import _all_levels
from fatjax.cli import main


def unicycle_fields(x):
    return jnp.array([jnp.cos(x[2]), jnp.sin(x[2]), 0.0]), jnp.array([0.0, 0.0, 1.0]) + 0 * x


def test_unicycle_bracket_closed_form():
    # g1 = (cos th, sin th, 0), g2 = (0, 0, 1): [g1, g2] = Dg2 g1 - Dg1 g2 = -d g1 / d th.
    g1 = lambda x: unicycle_fields(x)[0]
    g2 = lambda x: unicycle_fields(x)[1]
    for x in np.random.default_rng(0).uniform(-3, 3, (5, 3)):
        np.testing.assert_allclose(
            fatjax.lie_bracket(g1, g2)(jnp.asarray(x)), [np.sin(x[2]), -np.cos(x[2]), 0.0], atol=1e-14
        )
        np.testing.assert_allclose(
            fatjax.lie_bracket(g2, g1)(jnp.asarray(x)), [-np.sin(x[2]), np.cos(x[2]), 0.0], atol=1e-14
        )


def test_linear_fields_bracket_is_the_commutator():
    # [Ax, Bx] = (B A - A B) x in the convention [f, g] = Dg f - Df g.
    rng = np.random.default_rng(1)
    A, B, x = rng.normal(size=(3, 3)), rng.normal(size=(3, 3)), rng.normal(size=3)
    bracket = fatjax.lie_bracket(lambda y: jnp.asarray(A) @ y, lambda y: jnp.asarray(B) @ y)(jnp.asarray(x))
    np.testing.assert_allclose(bracket, (B @ A - A @ B) @ x, rtol=1e-12)


def test_brockett_and_chained_brackets():
    G = fatjax.BrockettIntegrator().input_matrix
    bracket = fatjax.lie_bracket(lambda x: G(x)[:, 0], lambda x: G(x)[:, 1])(jnp.array([0.3, -0.7, 2.0]))
    np.testing.assert_allclose(bracket, [0.0, 0.0, 2.0], atol=1e-14)
    # Chained form: ad_{g1}^k g2 = (-1)^k e_(k+2), at any state.
    n = 5
    G = fatjax.ChainedForm(n).input_matrix
    field = lambda x: G(x)[:, 1]
    x = jnp.asarray(np.random.default_rng(2).normal(size=n))
    for k in range(1, n - 1):
        field = fatjax.lie_bracket(lambda y: G(y)[:, 0], field)
        np.testing.assert_allclose(field(x), (-1) ** k * np.eye(n)[k + 1], atol=1e-13)


def test_bracket_words_counts_and_jacobi_reduction_keep_the_span():
    for n in (2, 3, 5):
        sizes = [len(level) for level in fatjax.bracket_words(n, 3)]
        assert sizes == [n, n * (n - 1) // 2, (n**3 - n) // 3]
    # The levels, evaluated together, match nested `lie_bracket` calls word by word.
    system = fatjax.Unicycle()
    x = jnp.asarray(np.random.default_rng(3).uniform(-1, 1, 3))
    fields = lambda y: system.projector(y).T
    column = lambda i: lambda y: fields(y)[i]
    levels = _all_levels(fields, 3, 3)(x)
    for words, values in zip(fatjax.bracket_words(3, 3), levels):
        for word, value in zip(words, values):
            nested = column(word[-1])
            for i in reversed(word[:-1]):
                nested = fatjax.lie_bracket(column(i), nested)
            np.testing.assert_allclose(value, nested(x), atol=1e-12)


@pytest.mark.parametrize("restructured", [False, True])
def test_paper_ranks_at_the_equilibrium(restructured):
    # Section III: rank 3 for the unicycle, 5 for the rolling ball (depth 3).
    assert int(fatjax.accessibility_rank(fatjax.Unicycle(), jnp.zeros(3), restructured=restructured)) == 3
    result = fatjax.accessibility(fatjax.RollingBall(), jnp.zeros(5), restructured=restructured)
    assert int(result.rank) == 5 and bool(result.full_rank)
    assert result.singular_values.shape == (5,) and result.depth == 3 and result.state_dim == 5
    # The fields alone are not enough: the plant is nonholonomic.
    assert int(fatjax.accessibility_rank(fatjax.Unicycle(), jnp.zeros(3), 1, restructured=restructured)) == 2


def dead_direction(x):
    # The unicycle with a fourth state nothing moves.
    return jnp.stack(
        [
            jnp.stack([jnp.cos(x[2]), 0 * x[0]]),
            jnp.stack([jnp.sin(x[2]), 0 * x[0]]),
            jnp.stack([0 * x[0], 1 + 0 * x[0]]),
            jnp.stack([0 * x[0], 0 * x[0]]),
        ]
    )


def test_unreachable_direction_is_reported():
    system = fatjax.ControlAffine(dead_direction, 4, 2)
    for restructured in (False, True):
        result = fatjax.accessibility(system, jnp.array([0.5, -1.0, 0.3, 2.0]), 3, restructured=restructured)
        assert int(result.rank) == 3 and not bool(result.full_rank)
        assert float(result.singular_values[-1]) <= float(result.tolerance)


def test_vmap_over_states_maps_where_the_rank_drops():
    # g1 = e1, g2 = (0, 1, x1^2): [g1, g2] = (0, 0, 2 x1), so depth 2 loses rank at x1 = 0.
    system = fatjax.ControlAffine(
        lambda x: jnp.stack(
            [jnp.stack([1 + 0 * x[0], 0 * x[0]]), jnp.stack([0 * x[0], 1 + 0 * x[0]]), jnp.stack([0 * x[0], x[0] ** 2])]
        ),
        3,
        2,
    )
    xs = jnp.stack([jnp.linspace(-1.0, 1.0, 5), jnp.zeros(5), jnp.ones(5)], axis=1)
    ranks = jax.vmap(lambda x: fatjax.accessibility_rank(system, x, 2))(xs)
    assert ranks.tolist() == [3, 3, 2, 3, 3]
    assert ranks.tolist() == [int(fatjax.accessibility_rank(system, x, 2)) for x in xs]
    assert jax.vmap(lambda x: fatjax.accessibility_rank(system, x, 3))(xs).tolist() == [3] * 5


def test_rtol_is_relative_to_the_largest_singular_value():
    system = fatjax.ControlAffine(
        lambda x: jnp.stack(
            [jnp.stack([1 + 0 * x[0], 0 * x[0]]), jnp.stack([0 * x[0], 1 + 0 * x[0]]), jnp.stack([0 * x[0], x[0] ** 2])]
        ),
        3,
        2,
    )
    x = jnp.array([1e-3, 0.0, 0.0])  # [g1, g2] = (0, 0, 2e-3)
    assert int(fatjax.accessibility_rank(system, x, 2)) == 3
    assert int(fatjax.accessibility_rank(system, x, 2, rtol=1e-2)) == 2


def test_float32_state():
    result = fatjax.accessibility(fatjax.RollingBall(), jnp.zeros(5, jnp.float32), restructured=True)
    assert result.singular_values.dtype == jnp.float32 and int(result.rank) == 5


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda: fatjax.accessibility(lambda x: x, jnp.zeros(3)), TypeError, "system"),
        (lambda: fatjax.accessibility(fatjax.Unicycle(), jnp.zeros(4)), ValueError, "x must have shape"),
        (lambda: fatjax.accessibility(fatjax.Unicycle(), jnp.zeros(3), 0), ValueError, "depth"),
        (lambda: fatjax.accessibility(fatjax.Unicycle(), jnp.zeros(3), rtol=0.0), ValueError, "rtol"),
    ],
)
def test_bad_arguments(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_cli_check_json(capsys):
    assert main(["check", "rolling-ball", "--restructured", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert {"rank", "state_dim", "singular_values", "depth", "tolerance"} <= set(info)
    assert info["rank"] == 5 and info["state_dim"] == 5 and info["depth"] == 3 and len(info["singular_values"]) == 5
    assert main(["check", "chained", "--depth", "2", "--at", "0", "0", "0", "1"]) == 0
    assert "rank 3 of 4" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["check", "unicycle", "--at", "1", "2"], "--at"),
        (["check", "unicycle", "--depth", "0"], "--depth"),
        (["check", "unicycle", "--at", "1", "nan", "0"], "--at"),
        (["check", "boat"], "system"),
    ],
)
def test_cli_check_bad_input(capsys, args, names):
    assert main(args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and names in lines[0] and captured.out == ""
