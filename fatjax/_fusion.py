"""A lockstep batch's member field rewritten for XLA's CPU fusion.

Why: a model is written as matrices (`P(x) @ u*`, `psi @ dhat`), and on a CPU XLA gives
every `dot` a kernel of its own, which the elementwise work around it cannot fuse into.
With the small products written out as multiply-adds, XLA fuses them with the rest of the
field: a unicycle's compiled step has 54 kernels against 86. Fused, though, a value is
computed again for every output entry that reads it, and a `sin` or `cos` costs about
10 ns a float64 on this CPU against under 1 for a multiply-add: the unicycle's `P(x)`, an
entry at a time, took six of them a member where two are needed. So each transcendental is
computed once, in a kernel whose result the rest reads (`_materialised`): a lockstep step
about a quarter faster on both paper plants (benchmarks/README.md, "What was done").

The rewrite is applied to the lockstep field only: under reverse mode the products as
`dot`s are the cheaper (the rolling ball's tuning gradient was 1.5x slower with them
written out), and the one-member path, which tuning differentiates, keeps the model as it
is written.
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

# Primitives computed once, not once for every fused consumer (by name: the objects move
# between JAX versions). Not `sqrt` or `div`: one instruction each on this CPU.
_TRANSCENDENTAL = frozenset(
    "sin cos tan asin acos atan atan2 sinh cosh tanh asinh acosh atanh exp exp2 expm1 log log1p pow "
    "logistic erf erfc erf_inv lgamma digamma".split()
)


def for_fusion(fn):
    """`fn` with every small `dot_general` of its trace (one contracting axis, no batch
    axes, at most `_LONGEST` long) as a sum of products, each transcendental's result
    materialised, calls (`jit`, `checkpoint`) inlined, the rest of it as it is. The same
    values to rounding: XLA may contract the multiply-adds differently from a `dot`, and a
    transcendental computed in a kernel of its own can differ in the last bit from one
    computed inside a larger loop. Under reverse mode a checkpoint's memory policy is
    lost; custom derivative rules are kept."""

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
        name = eqn.primitive.name
        if name in _CALLS:
            outs = _evaluate(*_CALLS[name](eqn.params), values)
        elif eqn.primitive is lax.dot_general_p and _small(eqn, *values):
            outs = [_products(*values, eqn.params["dimension_numbers"][0])]
        else:
            subfuns, params = _bind_arguments(eqn)
            with eqn.ctx.manager:
                outs = eqn.primitive.bind(*subfuns, *values, **params)
            outs = outs if eqn.primitive.multiple_results else [outs]
            if name in _TRANSCENDENTAL:
                outs = [_materialised(out) for out in outs]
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


def _materialised(value):
    """`value` itself, through a reduction, which XLA's CPU fusion does not fuse into a
    consumer: computed once in its own kernel and read by every consumer, where fused it
    would be computed again for each output entry (the maximum with minus infinity is the
    value, a NaN's too). `lax.optimization_barrier` was tried: it is gone before fusion."""
    if not jnp.issubdtype(value.dtype, jnp.floating):
        return value  # a complex maximum is not defined
    return lax.reduce_max(jnp.stack([value, jnp.full_like(value, -jnp.inf)]), (0,))


# Calls evaluated inline, by name, as (their jaxpr, its constants), so that the products
# and transcendentals inside them (the closed forms of `P(x)` are checkpointed) are seen.
_CALLS = {
    "jit": lambda params: (params["jaxpr"].jaxpr, params["jaxpr"].consts),
    "pjit": lambda params: (params["jaxpr"].jaxpr, params["jaxpr"].consts),
    "checkpoint": lambda params: (params["jaxpr"], ()),
    "remat2": lambda params: (params["jaxpr"], ()),
}


def _bind_arguments(eqn) -> tuple[list, dict]:
    """What `eqn`'s primitive is bound with besides its operands: JAX 0.7 gives
    `(subfuns, params)`, later versions the params alone."""
    bound = eqn.primitive.get_bind_params(eqn.params)
    return bound if isinstance(bound, tuple) else ([], bound)
