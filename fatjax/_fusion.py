"""A batch's member field rewritten for XLA's CPU fusion.

Why: a model is written as matrices (`P(x) @ u*`, `psi @ dhat`), and on a CPU XLA gives
every `dot` a kernel of its own, which the elementwise work around it cannot fuse into.
With the small products written out as multiply-adds, XLA fuses them with the rest of the
field, and a step has far fewer kernels. Fused, though, a value is computed again for every
output entry that reads it, and a `sin` or `cos` costs many multiply-adds: the unicycle's
`P(x)`, an entry at a time, would compute six of them a member where two are needed. So
each transcendental is computed once, in a kernel whose result the rest reads
(`_materialised`). And XLA's float64 `sin` and `cos` call the C library an element at a
time: the two of an angle come instead from one range reduction in arithmetic that XLA
vectorises (`_sin_cos`, within an ulp). The benchmarks page has what each of these saves
(docs/benchmarks.md).

The rewrite is applied to batches only, the lockstep field and a study's independent
members (`vmap` of one-member solves): under reverse mode the products as `dot`s are the
cheaper, and the one-member path, which tuning and worst-case search differentiate, keeps
the model as it is written.
"""

from __future__ import annotations

import functools
import math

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


def for_fusion(fn, axis_name=None):
    """`fn` with every small `dot_general` of its trace (one contracting axis, no batch
    axes, at most `_LONGEST` long) as a sum of products, each float64 `sin` and `cos` as
    `_sin_cos` (one range reduction for the two of an angle), each other transcendental's
    result materialised, calls (`jit`, `checkpoint`) inlined, the rest of it as it is.

    The same values to rounding: XLA may contract the multiply-adds differently from a
    `dot`, `_sin_cos` is within an ulp of the correctly rounded value where XLA's
    `sin`/`cos` round correctly (about one result in six differs in its last bit), and a
    transcendental computed in a kernel of its own can differ in the last bit from one
    computed inside a larger loop. Under reverse mode a checkpoint's memory policy is
    lost; custom derivative rules are kept.

    An angle beyond `_sin_cos`'s reduction (`_REDUCIBLE`, or infinite) sends the
    evaluation to a branch that evaluates the field again with XLA's own `sin` and `cos`.
    One branch for the whole field, not one for each angle: a branch is a kernel boundary,
    and one per angle would split the field into pieces (more kernels a step for the
    rolling ball's two angles). `axis_name`: the name of a `vmap` that `fn` runs under, if any.
    Its members then decide together, so that the decision stays a branch, not the two
    ways computed for every member; the branch's values go to the members with an angle
    beyond only, so that each member's values depend on it alone."""

    @functools.wraps(fn)
    def written_out(*args):
        arrays, rest = eqx.partition(args, eqx.is_array)
        closed, shapes = jax.make_jaxpr(lambda a: fn(*eqx.combine(a, rest)), return_shape=True)(arrays)
        evaluate = functools.partial(_evaluate, closed.jaxpr, closed.consts, jax.tree.leaves(arrays))
        angles = []
        outs = evaluate(angles)
        if angles:
            mine = functools.reduce(jnp.logical_or, [jnp.any(jnp.abs(x) >= _REDUCIBLE) for x in angles])
            anyone = mine if axis_name is None else lax.psum(mine.astype(jnp.int32), axis_name) > 0
            # Only a member with an angle beyond takes the branch's values; the others
            # keep theirs bit for bit (XLA may round the same arithmetic differently there).
            outs = lax.cond(
                anyone, lambda: [jnp.where(mine, xla, out) for xla, out in zip(evaluate(None), outs)], lambda: outs
            )
        return jax.tree.unflatten(jax.tree.structure(shapes), outs)

    return written_out


def _evaluate(jaxpr, consts, args, angles):
    """`jaxpr` rewritten and evaluated. With `angles` a list, float64 `sin` and `cos` come
    from `_sin_cos` and their operands are appended to it (the caller checks them against
    the reduction's range); with `angles=None` they are XLA's, materialised."""
    env = {}
    pairs = {}  # operand -> stack([sin, cos]) of it: sin and cos of one angle share a reduction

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
            outs = _evaluate(*_CALLS[name](eqn.params), values, angles)
        elif eqn.primitive is lax.dot_general_p and _small(eqn, *values):
            outs = [_products(*values, eqn.params["dimension_numbers"][0])]
        elif name in ("sin", "cos") and values[0].dtype == jnp.float64 and angles is not None:
            operand = eqn.invars[0]
            key = operand if not isinstance(operand, jex.core.Literal) else object()
            if key not in pairs:
                pairs[key] = _sin_cos(values[0])
                angles.append(values[0])
            outs = [pairs[key][int(name == "cos")]]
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
    value, a NaN's too). Not `lax.optimization_barrier`: it is gone before fusion."""
    if not jnp.issubdtype(value.dtype, jnp.floating):
        return value  # a complex maximum is not defined
    return lax.reduce_max(jnp.stack([value, jnp.full_like(value, -jnp.inf)]), (0,))


# `_sin_cos`'s constants. fdlibm's minimax polynomials for sin and cos on [-pi/4, pi/4]
# (`__kernel_sin`, `__kernel_cos`), and pi/2 in three parts of 33 bits, each with the
# remainder after it (fdlibm's `pio2_1, pio2_1t, ...`): `n * part` is exact for
# `|n| < 2^20`, so the reduction is exact to about 150 bits below that.
_SIN = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_COS = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)
_TWO_OVER_PI = 6.36619772367581382433e-01
_PI_OVER_2 = (
    (1.57079632673412561417e00, 6.07710050650619224932e-11),
    (6.07710050630396597660e-11, 2.02226624879595063154e-21),
    (2.02226624871116645580e-21, 8.47842766036889956997e-32),
)
_REDUCIBLE = 2.0**19 * math.pi  # 2^20 pi/2: beyond it, XLA's own sin and cos
_TINY = 2.0**-27  # sin(x) = x to rounding below it (and -0.0 keeps its sign)


def _sin_cos(x):
    """`stack([sin(x), cos(x)])` of a float64 array with `|x| < _REDUCIBLE`, within an ulp
    of the correctly rounded values (beyond it, or infinite: NaN). Why: XLA's CPU `sin`
    and `cos` call the C library a float64 at a time; this is elementwise arithmetic that
    XLA vectorises, and it reads `x` once for the two (the benchmarks page has the
    measurement, docs/benchmarks.md). fdlibm's method:
    `x = n pi/2 + (y0 + y1)` with `|y0| <= pi/4` and `y1` the tail `y0` cannot hold, the
    polynomials at `y0` corrected by `y1`, and the quadrant `n mod 4` choosing and signing
    them. Left to XLA's fusion, not materialised: XLA computes it in a kernel of its own
    for its several readers, and a materialising reduction cost more than it saved."""
    return jnp.where(jnp.abs(x) < _REDUCIBLE, _reduced(x), jnp.nan)


def _reduced(x):
    """`_sin_cos` without its range check."""
    n = jnp.round(x * _TWO_OVER_PI)
    r, w = x - n * _PI_OVER_2[0][0], n * _PI_OVER_2[0][1]
    for part, rest in _PI_OVER_2[1:]:  # each term's rounding error carried into the next
        t, w = r, n * part
        r = t - w
        w = n * rest - ((t - r) - w)
    y0 = r - w
    y1 = (r - y0) - w
    z = y0 * y0
    v = z * y0
    tail = _SIN[1] + z * (_SIN[2] + z * (_SIN[3] + z * (_SIN[4] + z * _SIN[5])))
    sin = y0 - ((z * (0.5 * y1 - v * tail) - y1) - v * _SIN[0])
    sin = jnp.where(jnp.abs(x) < _TINY, x, sin)
    tail = z * (_COS[0] + z * (_COS[1] + z * (_COS[2] + z * (_COS[3] + z * (_COS[4] + z * _COS[5])))))
    half = 0.5 * z
    one = 1.0 - half
    cos = one + (((1.0 - one) - half) + (z * tail - y0 * y1))
    quadrant = n.astype(jnp.int32) & 3
    odd = (quadrant & 1) == 1
    return jnp.stack(
        [
            jnp.where(odd, cos, sin) * jnp.where((quadrant & 2) == 2, -1.0, 1.0),
            jnp.where(odd, sin, cos) * jnp.where(((quadrant + 1) & 2) == 2, -1.0, 1.0),
        ]
    )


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
