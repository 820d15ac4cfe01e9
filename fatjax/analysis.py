"""Lie brackets and the accessibility rank condition for a plant's input vector fields.

A driftless plant `xdot = sum_i g_i(x) u_i` is locally accessible at `x` when the fields
`g_i` and their iterated Lie brackets span `R^m` there (Chow's theorem; the Lie algebra
rank condition); for a driftless plant that is also local controllability. The paper
checks this by hand at the equilibrium for the restructured fields `g_i*`, the columns of
`P = G G*` (section III: rank 3 for the unicycle, 5 for the rolling ball); here it is a
function of any system and any state, and it maps over sampled states with `jax.vmap`.

Convention: `[f, g](x) = Dg(x) f(x) - Df(x) g(x)`, as in the paper.

Brackets are generated level by level. Level 1 is the fields themselves; level 2 is
`[g_i, g_j]` for `i < j` (antisymmetry makes the others redundant); level `k + 1` is
`[g_i, L]` for every field `g_i` and every `L` of level `k`, which spans all brackets of
depth `k + 1` (every bracket of depth `k + 1` is, by the Jacobi identity, a combination
of these right-nested ones). At level 3 the Jacobi identity
`[g_j, [g_i, g_k]] = [g_i, [g_j, g_k]] + [g_k, [g_i, g_j]]` removes one more bracket per
triple `i < j < k`, which leaves exactly the dimension of the free Lie algebra,
`(n^3 - n) / 3`. Each level is one function `x -> (count, m)` and its Jacobian is taken
once for the whole level with `jax.jacfwd`, so no bracket is ever recomputed for another.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from . import _defaults
from ._checks import check_int, check_positive
from ._simulate import cast_floats
from .systems import AbstractSystem

__all__ = ["Accessibility", "accessibility", "accessibility_rank", "bracket_words", "lie_bracket"]


def lie_bracket(f: Callable, g: Callable) -> Callable:
    """`[f, g]`: the function `x -> Dg(x) f(x) - Df(x) g(x)`, by two Jacobian-vector products."""

    def bracket(x):
        _, dg_f = jax.jvp(g, (x,), (f(x),))
        _, df_g = jax.jvp(f, (x,), (g(x),))
        return dg_f - df_g

    return bracket


def bracket_words(n: int, depth: int) -> list[list[tuple[int, ...]]]:
    """The brackets evaluated at each level, as words: `(i, j, k)` means `[g_i, [g_j, g_k]]`.

    Level 1 is `(i,)` for each field; see the module docstring for which brackets are
    kept and why they span every bracket up to `depth`.
    """
    check_int("n", n, minimum=1)
    check_int("depth", depth, minimum=1)
    levels = [[(i,) for i in range(n)]]
    if depth >= 2:
        levels.append([(i, j) for i in range(n) for j in range(i + 1, n)])
    for level in range(3, depth + 1):
        words = [(i, *word) for i in range(n) for word in levels[-1]]
        if level == 3:
            words = [(j, i, k) for j, i, k in words if not i < j < k]
        levels.append(words)
    return levels


def _next_level(previous: Callable, field_index, previous_index) -> Callable:
    """Extend `previous` (`x -> [level 1, ..., level k]`) by level `k + 1`, the brackets
    `[g_i, L_l]` for `(i, l)` in `zip(field_index, previous_index)`."""

    def levels(x):
        def differentiated(y):
            values = previous(y)
            return (values[0], values[-1]), values

        # One forward-mode pass gives every lower level's values and the two Jacobians
        # this level needs, Dg and DL; nothing below is evaluated twice.
        (dg, dL), values = jax.jacfwd(differentiated, has_aux=True)(x)
        g, L = values[0], values[-1]
        # [g_i, L_l] = DL_l g_i - Dg_i L_l, rows gathered by static index arrays.
        bracket = jnp.einsum("kab,kb->ka", dL[previous_index], g[field_index]) - jnp.einsum(
            "kab,kb->ka", dg[field_index], L[previous_index]
        )
        return [*values, bracket]

    return levels


def _all_levels(fields: Callable, n: int, depth: int) -> Callable:
    """The function `x -> [values of level 1, ..., level depth]` of `bracket_words(n, depth)`."""
    words = bracket_words(n, depth)
    levels = lambda x: [fields(x)]
    for k in range(1, depth):
        # Level k + 1 brackets a field with a word of level k; find that word's row.
        row = {word: r for r, word in enumerate(words[k - 1])}
        field_index = np.array([word[0] for word in words[k]], dtype=int)
        previous_index = np.array([row[word[1:]] for word in words[k]], dtype=int)
        levels = _next_level(levels, field_index, previous_index)
    return levels


class Accessibility(eqx.Module):
    """The outcome of the accessibility rank test at one state (or a batch, under vmap).

    - `rank`: the number of singular values above `tolerance`;
    - `singular_values`: of the `m x count` matrix of all fields and brackets, descending;
    - `tolerance`: the absolute threshold, `rtol` times the largest singular value;
    - `depth`, `num_fields`, `state_dim`: the bracket depth, how many fields and brackets
      were evaluated, and `m` (full rank means `rank == state_dim`).
    """

    rank: Int[Array, "*batch"]
    singular_values: Float[Array, "*batch m"]
    tolerance: Float[Array, "*batch"]
    depth: int = eqx.field(static=True)
    num_fields: int = eqx.field(static=True)
    state_dim: int = eqx.field(static=True)

    @property
    def full_rank(self):
        return self.rank == self.state_dim


def _check(system, x, depth, rtol):
    if not isinstance(system, AbstractSystem):
        raise TypeError(f"system must be a fatjax system (e.g. fatjax.Unicycle()), got {system!r}")
    check_int("depth", depth, minimum=1)
    if rtol is not None:
        check_positive("rtol", rtol)
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if x.shape != (system.state_dim,):
        raise ValueError(
            f"x must have shape ({system.state_dim},) for {type(system).__name__} "
            f"(states {', '.join(system.state_names)}), got shape {x.shape}; vmap over a batch of states"
        )
    return x


@eqx.filter_jit
def _accessibility(system, x, depth, restructured, weight, rtol):
    system = cast_floats(system, x.dtype)
    m = system.state_dim
    if restructured:
        fields, n = (lambda y: system.projector(y, weight).T), m
    else:
        fields, n = (lambda y: system.input_matrix(y).T), system.input_dim
    matrix = jnp.concatenate(_all_levels(fields, n, depth)(x), axis=0)
    # Fewer fields than states (depth 1) still reports m values: the missing ones are 0.
    singular_values = (
        jnp.zeros(m, x.dtype).at[: min(m, matrix.shape[0])].set(jnp.linalg.svd(matrix, compute_uv=False)[:m])
    )
    tolerance = rtol.astype(x.dtype) * singular_values[0]
    return Accessibility(
        rank=jnp.sum(singular_values > tolerance),
        singular_values=singular_values,
        tolerance=tolerance,
        depth=depth,
        num_fields=matrix.shape[0],
        state_dim=m,
    )


def accessibility(
    system: AbstractSystem,
    x,
    depth: int = _defaults.BRACKET_DEPTH,
    *,
    restructured: bool = False,
    weight=None,
    rtol=None,
) -> Accessibility:
    """The accessibility rank test for `system` at the state `x`, brackets up to `depth`.

    The fields are the columns of `G(x)` or, with `restructured=True`, the columns of
    `P(x) = G G*` (the paper's `g_i*`, eq. 4; `weight` is the `W` of eq. 3). `depth=1`
    tests the fields alone, `depth=2` adds `[g_i, g_j]`, and so on.

    The rank counts singular values `s > rtol * s_max` of the matrix of all fields and
    brackets at `x`; `rtol` defaults to the square root of the float type's epsilon
    (1.5e-8 in float64, 3.5e-4 in float32). Fields with different units have different
    scales, so a rank that changes with `rtol` is a near-degenerate state, not a number
    to trust: look at `singular_values`.
    """
    x = _check(system, x, depth, rtol)
    rtol = jnp.sqrt(jnp.finfo(x.dtype).eps) if rtol is None else jnp.asarray(rtol, x.dtype)
    return _accessibility(system, x, depth, bool(restructured), weight, rtol)


def accessibility_rank(
    system: AbstractSystem,
    x,
    depth: int = _defaults.BRACKET_DEPTH,
    *,
    restructured: bool = False,
    weight=None,
    rtol=None,
) -> Int[Array, ""]:
    """The rank of the fields and their brackets up to `depth` at `x` (see `accessibility`).

    An integer array, so that it maps over states with `jax.vmap`; `int()` it for one state.
    """
    return accessibility(system, x, depth, restructured=restructured, weight=weight, rtol=rtol).rank
