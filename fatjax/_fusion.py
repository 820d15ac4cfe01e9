"""Small matrix products written out as multiply-adds, for a lockstep batch's field.

Why: a model is written as matrices (`P(x) @ u*`, `psi @ dhat`), and on a CPU XLA gives
every `dot` a kernel of its own, which the elementwise work around it cannot fuse into.
In a lockstep batch those kernels were a good part of a step; with the products written
out, XLA fuses them with the rest of the field: a unicycle's compiled step has 54 kernels
against 86 (benchmarks/README.md, "What was done"). The rewrite is applied
to the lockstep field only: under reverse mode the products as `dot`s are the cheaper
(the rolling ball's tuning gradient was 1.5x slower with them written out), and the
one-member path, which tuning differentiates, keeps the model as it is written.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.extend as jex
import jax.numpy as jnp
from jax import lax

# A product is written out when its contraction is at most this long: a model's matrices
# are a state's or an input's size; a longer sum is a `dot`'s job.
_LONGEST = 16


def multiply_adds(fn):
    """`fn` with every small `dot_general` of its trace (one contracting axis, no batch
    axes, at most `_LONGEST` long) as a sum of products, the rest of it as it is: the
    same values to rounding (XLA may contract the multiply-adds differently from a `dot`)."""

    @functools.wraps(fn)
    def written_out(*args):
        arrays, rest = eqx.partition(args, eqx.is_array)
        closed, shapes = jax.make_jaxpr(lambda a: fn(*eqx.combine(a, rest)), return_shape=True)(arrays)
        outs = _evaluate(closed.jaxpr, closed.consts, jax.tree.leaves(arrays))
        return jax.tree.unflatten(jax.tree.structure(shapes), outs)

    return written_out


def _evaluate(jaxpr, consts, args):
    env = {}

    def read(var):
        return var.val if isinstance(var, jex.core.Literal) else env[var]

    for var, value in zip(jaxpr.constvars, consts):
        env[var] = value
    for var, value in zip(jaxpr.invars, args):
        env[var] = value
    for eqn in jaxpr.eqns:
        values = [read(var) for var in eqn.invars]
        if eqn.primitive is lax.dot_general_p and _small(eqn, *values):
            outs = [_products(*values, eqn.params["dimension_numbers"][0])]
        else:
            subfuns, params = _bind_arguments(eqn)
            with eqn.ctx.manager:
                outs = eqn.primitive.bind(*subfuns, *values, **params)
            outs = outs if eqn.primitive.multiple_results else [outs]
        for var, value in zip(eqn.outvars, outs):
            env[var] = value
    return [read(var) for var in jaxpr.outvars]


def _small(eqn, lhs, rhs) -> bool:
    (lhs_axes, rhs_axes), batch = eqn.params["dimension_numbers"]
    return (
        batch == ((), ())
        and len(lhs_axes) == 1
        and lhs.dtype == rhs.dtype == eqn.outvars[0].aval.dtype
        and lhs.shape[lhs_axes[0]] <= _LONGEST
    )


def _products(lhs, rhs, axes):
    """`dot_general` contracting `lhs`'s axis `axes[0]` with `rhs`'s `axes[1]`: the sum over
    `k` of the outer products of their slices `k`, in the dot's axis order (the free
    axes of `lhs`, then those of `rhs`)."""
    (i,), (j,) = axes

    def term(k):
        left, right = lax.index_in_dim(lhs, k, i, keepdims=False), lax.index_in_dim(rhs, k, j, keepdims=False)
        return jnp.expand_dims(left, tuple(range(left.ndim, left.ndim + right.ndim))) * right

    return functools.reduce(lax.add, [term(k) for k in range(lhs.shape[i])])


def _bind_arguments(eqn) -> tuple[list, dict]:
    """What `eqn`'s primitive is bound with besides its operands: JAX 0.7 gives
    `(subfuns, params)`, later versions the params alone."""
    bound = eqn.primitive.get_bind_params(eqn.params)
    return bound if isinstance(bound, tuple) else ([], bound)
