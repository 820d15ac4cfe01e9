"""`Unrolled(method)`: one of diffrax's first-same-as-last explicit Runge-Kutta methods
(`Tsit5`, `Dopri5`, `Dopri8`, `Bosh3`) with its stages written out as one straight-line
step; `Tsit5Unrolled()` is `Unrolled(diffrax.Tsit5())`, the default solver.

diffrax's Runge-Kutta solvers evaluate their stages in an inner loop over a `k` buffer
(dynamic slices in and out), which keeps XLA from fusing the vector field with the stage
sums. For a small closed loop under `vmap` that loop structure, not the arithmetic, is
most of a step's cost (the benchmarks page has the measurement, docs/benchmarks.md). This solver runs the
method's own tableau, error estimate and first-same-as-last reuse, and hands diffrax the
method's own dense output (`method.interpolation_cls`), so diffrax's integral controller
takes the same steps and the solutions agree to rounding; the tests check both against the
method. Under the PI controller (the default) they agree to the tolerance: its next step
depends on the last one's, so a last-digit difference in one error estimate (the stages
sum in another order) travels along the step sequence, where the integral controller
forgets it in a step.

Use it like any diffrax solver: `fatjax.SolveOptions(fatjax.Unrolled(diffrax.Dopri8()))`.
`Tsit5Unrolled()` is `SolveOptions`'s default solver: faster under `vmap` (Monte-Carlo,
tuning, batches). One unbatched rollout with a dense save grid is the exception, where
`diffrax.Tsit5()` is quicker (the benchmarks page has the measurement,
docs/benchmarks.md). It takes every term its method takes
(`ODETerm`, `MultiTerm`, a CDE's or an SDE's `ControlTerm`) and, like it, reuses the last
stage on each (the field does not depend on the control), unless the term flags its field
as expensive (a backsolve adjoint of an SDE or CDE); tests/test_solver_contract.py holds it
to `diffrax.Tsit5` on each, and tests/test_solvers.py to every method it takes.
"""

from __future__ import annotations

import diffrax
import equinox.internal as eqxi
import jax
import jax.numpy as jnp

from . import _defaults

__all__ = ["METHODS", "Tsit5Unrolled", "Unrolled", "make_solver"]

# diffrax's explicit methods whose last stage is taken at the solution (first same as last,
# and solution as last stage): what the unrolled step relies on.
METHODS = (diffrax.Tsit5, diffrax.Dopri5, diffrax.Dopri8, diffrax.Bosh3)


def _weighted_sum(coefficients, ks):
    """`sum_i coefficients[i] k_i` over pytrees, zero coefficients skipped."""
    return jax.tree.map(lambda *stages: sum(c * k for c, k in zip(coefficients, stages) if c != 0.0), *ks)


class Unrolled(diffrax.AbstractAdaptiveSolver):
    """`method` (one of `METHODS`: `diffrax.Tsit5()`, `Dopri5()`, `Dopri8()`, `Bosh3()`)
    with its stages unrolled (see the module docstring): the same order, error estimate,
    steps and dense output."""

    method: diffrax.AbstractERK
    term_structure = diffrax.AbstractTerm

    def __check_init__(self):
        if not isinstance(self.method, METHODS):
            names = ", ".join(f"diffrax.{cls.__name__}()" for cls in METHODS)
            raise TypeError(f"method must be one of {names} (first same as last), got {self.method!r}")

    @property
    def interpolation_cls(self):  # the method's own dense output
        return self.method.interpolation_cls

    def order(self, terms):
        return self.method.order(terms)

    def _coefficients(self):
        """The tableau as Python floats: weakly typed, so float32 states stay float32 under
        strict promotion."""
        tableau = self.method.tableau
        a = tuple(tuple(float(x) for x in row) for row in tableau.a_lower)
        return a, tuple(float(b) for b in tableau.b_error), tuple(float(c) for c in tableau.c)

    def init(self, terms, t0, t1, y0, args):
        if terms.is_vf_expensive(t0, t1, y0, args):
            return None  # no FSAL: see `step`
        # The first stage, evaluated here rather than in the first step: the solver state
        # at any step's start is then the field there, a function of that step's start
        # alone, which lets `fatjax.StoredStepsAdjoint` rebuild it and carry its
        # cotangent from step to step. (diffrax's solvers defer it behind a flag and a
        # `cond`, whose transpose is a large part of a ball step's backward pass with
        # respect to its parameters.)
        return terms.vf(t0, y0, args)

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        a_lower, b_error, c_stages = self._coefficients()
        control = terms.contr(t0, t1)
        dt = t1 - t0
        # A term flags its field as expensive when it is cheaper to contract it with the
        # control than to build it (diffrax's backsolve adjoint of an SDE or a CDE): then,
        # as diffrax does, every stage is a `vf_prod` and there is no stored stage to reuse.
        fsal = solver_state is not None
        if fsal:
            # The last stage of a step is the field at its end (FSAL): the next step starts
            # from it, except after a jump. Under vmap, every member evaluates it if any
            # one must (as diffrax does), so the `cond` stays a branch; a caller that
            # knows there is no jump (a Python `False`) gets no `cond` at all.
            f = solver_state
            if made_jump is not False:
                f = jax.lax.cond(eqxi.unvmap_any(made_jump), lambda: terms.vf(t0, y0, args), lambda: f)
            ks = [terms.prod(f, control)]
        else:
            ks = [terms.vf_prod(t0, y0, args, control)]
        for c, a in zip(c_stages, a_lower):
            y = jax.tree.map(jnp.add, y0, _weighted_sum(a, ks))
            if fsal:
                f = terms.vf(t0 + c * dt, y, args)
                ks.append(terms.prod(f, control))
            else:
                ks.append(terms.vf_prod(t0 + c * dt, y, args, control))
        # The last row of `a` is the solution weights (`b_sol`, whose last is 0): the last
        # stage, f, was taken at the solution, which is what makes the method FSAL.
        y1 = y
        y_error = _weighted_sum(b_error, ks)
        dense_info = dict(y0=y0, y1=y1, k=jax.tree.map(lambda *k: jnp.stack(k), *ks))
        new_state = f if fsal else None
        return y1, y_error, dense_info, new_state, diffrax.RESULTS.successful


def Tsit5Unrolled() -> Unrolled:  # noqa: N802 - named as the solver it makes, as diffrax names its solvers
    """Tsitouras' 5(4) method, as `diffrax.Tsit5`, with its stages unrolled: the default solver."""
    return Unrolled(diffrax.Tsit5())


def make_solver(name: str) -> Unrolled:
    """The unrolled method called `name` (one of `_defaults.SOLVER_NAMES`: "tsit5",
    "dopri5", "dopri8", "bosh3"), what the CLI's `--solver` takes."""
    methods = dict(zip(_defaults.SOLVER_NAMES, METHODS, strict=True))
    if name not in methods:
        raise ValueError(f"solver must be one of {', '.join(methods)}; got {name!r}")
    return Unrolled(methods[name]())
