"""`Tsit5Unrolled`: diffrax's `Tsit5`, with its seven stages written out as one
straight-line step.

diffrax's Runge-Kutta solvers evaluate their stages in an inner loop over a `k` buffer
(dynamic slices in and out), which keeps XLA from fusing the vector field with the stage
sums. For a small closed loop under `vmap` that loop structure, not the arithmetic, is
most of a step's cost (benchmarks/README.md, "Where the time goes"). This solver runs the
same tableau (`diffrax.Tsit5.tableau`), the same error estimate and first-same-as-last
reuse, and hands diffrax the same dense output (`diffrax.Tsit5.interpolation_cls`), so a
PID controller takes the same steps and the solutions agree to rounding; the tests check
both against `diffrax.Tsit5`.

Use it like any diffrax solver: `fatjax.simulate(..., solver=fatjax.Tsit5Unrolled())`. It is
`fatjax.default_solver()`: 2-3x faster under `vmap` (Monte-Carlo, tuning, batches). One
unbatched rollout with a dense save grid is the exception (501 saved points: 7.1 against
3.6 ms on the unicycle; the README's solver section), where `diffrax.Tsit5()` is quicker.
ODEs only (a term with a control other than `t1 - t0`, e.g. an SDE's Brownian motion, is
outside what it was checked for).
"""

from __future__ import annotations

import diffrax
import equinox.internal as eqxi
import jax
import jax.numpy as jnp

__all__ = ["Tsit5Unrolled"]

_TABLEAU = diffrax.Tsit5.tableau
# Python floats: weakly typed, so float32 states stay float32 under strict promotion.
_A = tuple(tuple(float(a) for a in row) for row in _TABLEAU.a_lower)
_B_ERROR = tuple(float(b) for b in _TABLEAU.b_error)
_C = tuple(float(c) for c in _TABLEAU.c)


def _weighted_sum(coefficients, ks):
    """`sum_i coefficients[i] k_i` over pytrees, zero coefficients skipped."""
    return jax.tree.map(lambda *stages: sum(c * k for c, k in zip(coefficients, stages) if c != 0.0), *ks)


class Tsit5Unrolled(diffrax.AbstractAdaptiveSolver):
    """Tsitouras' 5(4) method, as `diffrax.Tsit5`, with the stages unrolled (see the
    module docstring). Same order, error estimate, steps and dense output."""

    term_structure = diffrax.AbstractTerm
    interpolation_cls = diffrax.Tsit5.interpolation_cls

    def order(self, terms):
        return 5

    def init(self, terms, t0, t1, y0, args):
        # (no valid first stage yet, the vector field at the start of the next step)
        return jnp.array(True), jax.tree.map(jnp.zeros_like, y0)

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        stale, f0 = solver_state
        control = terms.contr(t0, t1)
        dt = t1 - t0
        # The last stage of a step is the field at its end (FSAL): the next step starts
        # from it, except on the first step and after a jump. Under vmap, every member
        # evaluates it if any one must (as diffrax does), so the `cond` stays a branch.
        f = jax.lax.cond(eqxi.unvmap_any(stale | made_jump), lambda: terms.vf(t0, y0, args), lambda: f0)
        ks = [terms.prod(f, control)]
        for c, a in zip(_C, _A):
            y = jax.tree.map(jnp.add, y0, _weighted_sum(a, ks))
            f = terms.vf(t0 + c * dt, y, args)
            ks.append(terms.prod(f, control))
        # Tsit5's last row of `a` is its solution weights (`b_sol`, whose seventh is 0):
        # the last stage, f, was taken at the solution, which is what makes it FSAL.
        y1 = y
        y_error = _weighted_sum(_B_ERROR, ks)
        dense_info = dict(y0=y0, y1=y1, k=jax.tree.map(lambda *k: jnp.stack(k), *ks))
        return y1, y_error, dense_info, (jnp.array(False), f), diffrax.RESULTS.successful
