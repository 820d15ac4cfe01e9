"""Closed-loop cost of a controller over a batch of initial conditions: what `tune` minimises.

Per member, over `[0, t1]`, one of three objectives (`Cost(kind=...)`, a name or an
`AbstractCriterion`; CLI `--objective`):

- `"running"` (the default):

      J = integral of (x^T Q x + u^T R u) dt + x(t1)^T Q_f x(t1)
          + w_peak max_t |u(t)|_inf + w_dhat |dhat(t1)|^2

- `"terminal"`: `J = log e + w_peak ... + w_dhat ...`, with `e` the final error (below):
  each decade counts the same, so `1e-1 -> 1e-2` is worth what `1 -> 1e-1` is, where the
  quadratic cost rewards getting close fast and barely notices the last decades.
- `"converged"`: `J = sigmoid((log e - log tol) / scale) + ...`, one minus a smooth count
  of the member being within `tol`: the mean over a batch is a smooth surrogate of the
  fraction *not* converged, what a Monte-Carlo study measures. The sigmoid is in natural
  log units of the error: at `scale = 1` an error `e` times `tol` weighs `1 / (1 + e^-1)`.
  The scale is fixed, not annealed: a sharper sigmoid is closer to the count but gives
  the members far from `tol` (the ones that most need moving) a vanishing gradient.

`e` is a smooth version of `max_j |x_j(t1)|` (the error the studies test against `tol`):
`log e = (1/p) log sum_j (x_j^2 + floor^2)^(p/2)`, the log of a `p`-norm (`p = sharpness`,
default 8: at most `m^(1/p)`, 15 % for 3 states, above the max) with a `floor` that keeps
the log finite and stops members far below `tol` from pulling on the gradient.

The running integral is an extra state of the ODE (`_Costed` wraps the controller and
adds `c' = x^T Q x + u^T R u` to its state), not a quadrature over saved points: `u` is
computed inside the vector field anyway, the integral is then exact to the solver's
tolerance whatever the save grid, and it costs one scalar state. The peak input is read
from the saved points (`n_points` of them), so it is a lower bound of the true peak that
tightens as `n_points` grows. `x` in the costs is `system.error(x)`: angles (states in
`rad`) wrapped into `[-pi, pi)`, so that parking at heading `2 pi` costs what parking at
0 does.

A member whose solve fails (result code != 0) or whose values are not finite costs
`failure_penalty` instead (default per objective: `1e4` running, `log 1e3` terminal, an
error of a kilometre; `1` converged, not converged), and is counted in
`MemberCost.failed`; the values it produced
are replaced by zeros *before* they enter the cost (the double-`where`), so that neither
the loss nor its gradient becomes NaN.

An objective is a class (`Running`, `Terminal`, `Converged`): a new one derives from
`AbstractCriterion` and goes to `Cost(kind=...)`; `OBJECTIVES` names the ones the CLI offers.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import ClassVar, NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import _defaults
from ._checks import check_finite, check_int, check_nonnegative, check_positive, concrete
from ._options import OBJECTIVE_OPTIONS, SolveOptions
from ._simulate import simulate
from .controller import AbstractController, Feedback
from .disturbances import with_bias
from .systems import AbstractSystem

__all__ = [
    "OBJECTIVES",
    "AbstractCriterion",
    "Converged",
    "Cost",
    "MemberCost",
    "Objective",
    "Parts",
    "Running",
    "Terminal",
    "log_error",
]


class Parts(NamedTuple):
    """What one member's rollout gives an objective (the peak and `dhat` terms are added
    to every objective by `Objective`)."""

    running: Float[Array, ""]  # integral of x^T Q x + u^T R u over [0, t1]
    terminal: Float[Array, ""]  # x(t1)^T Q_f x(t1)
    log_error: Float[Array, ""]  # log of the smooth final error e (module docstring)


class AbstractCriterion(eqx.Module):
    """One member's objective `J` before the peak and `dhat` terms: `__call__(parts, cost)`
    with a `Parts` and the `Cost` (for its weights and tolerances), and the cost of a failed
    member unless `Cost(failure_penalty=...)` says otherwise."""

    failure_penalty: ClassVar[float]

    @abc.abstractmethod
    def __call__(self, parts: Parts, cost: Cost) -> Float[Array, ""]: ...


class Running(AbstractCriterion):
    """The quadratic cost: `integral of (x^T Q x + u^T R u) dt + x(t1)^T Q_f x(t1)`."""

    failure_penalty: ClassVar[float] = 1e4  # more than any member that finished

    def __call__(self, parts, cost):
        return parts.running + parts.terminal


class Terminal(AbstractCriterion):
    """`log e`: each decade of the final error counts the same."""

    failure_penalty: ClassVar[float] = float(np.log(1e3))  # an error of 1 km

    def __call__(self, parts, cost):
        return parts.log_error


class Converged(AbstractCriterion):
    """`sigmoid((log e - log tol) / scale)`: one minus a smooth count of `e < tol`."""

    failure_penalty: ClassVar[float] = 1.0  # not converged

    def __call__(self, parts, cost):
        dtype = parts.log_error.dtype
        return jax.nn.sigmoid((parts.log_error - jnp.log(cost.tol.astype(dtype))) / cost.scale.astype(dtype))


OBJECTIVES = {"running": Running, "terminal": Terminal, "converged": Converged}


def _as_float(value) -> Array:
    return jnp.asarray(value, dtype=jnp.result_type(float))


def _quadratic(v, weight):
    """`v^T W v` for a weight given as a scalar, a diagonal `(k,)` or a full `(k, k)` matrix."""
    weight = weight.astype(v.dtype)
    if weight.ndim == 2:
        return v @ weight @ v
    return jnp.sum(weight * v**2)


def _check_weight(name: str, weight, size: int) -> None:
    shape = np.shape(weight)
    if shape not in ((), (size,), (size, size)):
        raise ValueError(f"{name} must be a scalar, shape ({size},) or ({size}, {size}), got shape {shape}")
    array = concrete(weight)
    if array is None:
        return
    if array.ndim == 2:
        if not np.allclose(array, array.T) or np.any(np.linalg.eigvalsh(array) < 0):
            raise ValueError(f"{name} must be a symmetric positive semi-definite matrix")
    else:
        check_nonnegative(name, array)


class Cost(eqx.Module):
    """The weights of the closed-loop cost `J` (see the module docstring).

    - `state_weight` `Q`, `input_weight` `R`, `terminal_weight` `Q_f`: a scalar, a
      diagonal (shape `(m,)` or `(n,)`) or a full positive semi-definite matrix.
    - `peak_weight`: weight of the peak input `max_t |u(t)|_inf` (default 0, off).
    - `dhat_weight`: weight of `|dhat(t1)|^2`, the final parameter estimate (default 0).
    - `kind`: the objective, `"running"` (default), `"terminal"` or `"converged"` (see the
      module docstring), or an `AbstractCriterion` (`cost.kind` is always one). `Q`,
      `R`, `Q_f` enter only the running objective; the peak and `dhat` weights enter all
      three. The parts are reported whatever the objective.
    - `tol`: the converged objective's tolerance on `max_j |x_j(t1)|` (default 1e-2).
    - `scale`: the converged objective's sigmoid width, natural log units (default 1).
    - `floor`: the final error's floor in the log objectives (default `tol / 10`).
    - `sharpness`: `p` of the smooth max over states (default 8).
    - `failure_penalty`: what a failed member costs (finite, > 0; default the objective's
      own: 1e4 running, `log 1e3` terminal, 1 converged).
    """

    state_weight: Float[Array, "*m"]
    input_weight: Float[Array, "*n"]
    terminal_weight: Float[Array, "*m"]
    peak_weight: Float[Array, ""]
    dhat_weight: Float[Array, ""]
    failure_penalty: Float[Array, ""]
    tol: Float[Array, ""]
    scale: Float[Array, ""]
    floor: Float[Array, ""]
    sharpness: Float[Array, ""]
    kind: AbstractCriterion

    def __init__(
        self,
        state_weight=1.0,
        input_weight=0.0,
        terminal_weight=0.0,
        *,
        peak_weight=0.0,
        dhat_weight=0.0,
        failure_penalty=None,
        kind: str | AbstractCriterion = "running",
        tol=_defaults.TOL,
        scale=1.0,
        floor=None,
        sharpness=8.0,
    ):
        if isinstance(kind, str) and kind in OBJECTIVES:
            kind = OBJECTIVES[kind]()
        if not isinstance(kind, AbstractCriterion):
            raise ValueError(f"kind must be one of {', '.join(OBJECTIVES)} or an AbstractCriterion; got {kind!r}")
        failure_penalty = kind.failure_penalty if failure_penalty is None else failure_penalty
        check_positive("tol", tol)
        check_positive("scale", scale)
        floor = jnp.asarray(tol) / 10 if floor is None else floor
        check_positive("floor", floor)
        check_positive("sharpness", sharpness)
        for name, value in (
            ("state_weight", state_weight),
            ("input_weight", input_weight),
            ("terminal_weight", terminal_weight),
        ):
            check_finite(name, value)
            if np.ndim(value) == 2:
                _check_weight(name, value, np.shape(value)[0])
            else:
                check_nonnegative(name, value)
        check_nonnegative("peak_weight", peak_weight)
        check_nonnegative("dhat_weight", dhat_weight)
        check_positive("failure_penalty", failure_penalty)
        self.state_weight, self.input_weight, self.terminal_weight = map(
            _as_float, (state_weight, input_weight, terminal_weight)
        )
        self.peak_weight, self.dhat_weight, self.failure_penalty = map(
            _as_float, (peak_weight, dhat_weight, failure_penalty)
        )
        self.tol, self.scale, self.floor, self.sharpness = map(_as_float, (tol, scale, floor, sharpness))
        self.kind = kind

    def check(self, system: AbstractSystem) -> None:
        """Raise `ValueError` if the weights' shapes do not fit `system`."""
        _check_weight("state_weight", self.state_weight, system.state_dim)
        _check_weight("input_weight", self.input_weight, system.input_dim)
        _check_weight("terminal_weight", self.terminal_weight, system.state_dim)


class _Costed(AbstractController):
    """`controller` with the running cost `c' = x^T Q x + u^T R u` appended to its state.

    This is how the cost becomes an ODE state without a second copy of `simulate`: the
    wrapped controller's state is `(z, c)`, and `simulate` integrates it like any other.
    """

    controller: AbstractController
    cost: Cost

    def init(self, system, x0):
        return self.controller.init(system, x0), jnp.zeros((), x0.dtype)

    def check(self, system):
        self.controller.check(system)

    def __call__(self, t, x, z, system):
        inner, _ = z
        feedback = self.controller(t, x, inner, system)
        rate = _quadratic(system.error(x), self.cost.state_weight) + _quadratic(feedback.u, self.cost.input_weight)
        return Feedback(u=feedback.u, ustar=feedback.ustar, xdot=feedback.xdot, zdot=(feedback.zdot, rate))


class MemberCost(eqx.Module):
    """One member's cost and what it is made of. Batched members carry a leading axis.

    `total` is `failure_penalty` where `failed`; the parts of a failed member are zeros.
    """

    total: Float[Array, "*batch"]
    running: Float[Array, "*batch"]
    terminal: Float[Array, "*batch"]
    peak_input: Float[Array, "*batch"]
    final_dhat: Float[Array, "*batch"]  # |dhat(t1)|
    log_error: Float[Array, "*batch"]  # log of the smooth final error (module docstring)
    final_state: Float[Array, "*batch m"]
    failed: Bool[Array, "*batch"]
    result: Int[Array, "*batch"]
    num_steps: Int[Array, "*batch"]


def _safe(ok, value):
    """`value` where `ok`, else zeros: the inner `where` of the double-`where` trick."""
    return jnp.where(ok, value, jnp.zeros_like(value))


def log_error(error: Float[Array, " m"], floor, sharpness) -> Float[Array, ""]:
    """`log (sum_j (e_j^2 + floor^2)^(p/2))^(1/p)`, `p = sharpness`: the log of a smooth
    `max_j |e_j|` (a `p`-norm, within `m^(1/p)` above the max) that never goes below
    `log floor`. Computed in log space, so neither tiny nor huge errors overflow."""
    floor, sharpness = floor.astype(error.dtype), sharpness.astype(error.dtype)
    logs = 0.5 * jnp.log(error**2 + floor**2)
    return jax.nn.logsumexp(sharpness * logs) / sharpness


class Objective(eqx.Module):
    """The batch loss `mean_b J_b` of a controller on `system` over `[0, t1]`; `cost`
    (a `Cost`, default `Cost()`) says which objective `J` is (`cost.kind`).

    `n_points` saved points (for the peak input); `options` (a `fatjax.SolveOptions`,
    default `OBJECTIVE_OPTIONS`) go to `simulate`. Its `max_steps` is modest: under `vmap`
    every member runs as long as the slowest, and a member that needs more fails and is
    penalised rather than stalling the batch. The default adjoint,
    `fatjax.StoredStepsAdjoint`, keeps every accepted step of every member for the
    backward pass: `max_steps` states a member (the rolling ball's 21 states times 4,096
    steps). For very large batches, `options.replace(adjoint=
    diffrax.RecursiveCheckpointAdjoint())` gives the same gradient in bounded memory, slower.
    """

    system: AbstractSystem
    cost: Cost
    t1: Float[Array, ""]
    n_points: int = eqx.field(static=True)
    options: SolveOptions

    def __init__(
        self,
        system: AbstractSystem,
        cost: Cost | None = None,
        t1=5.0,
        *,
        n_points: int = 51,
        options: SolveOptions | None = None,
    ):
        if not isinstance(system, AbstractSystem):
            raise TypeError(f"system must be a fatjax system (e.g. fatjax.Unicycle()), got {system!r}")
        cost = Cost() if cost is None else cost
        if not isinstance(cost, Cost):
            raise TypeError(f"cost must be a fatjax.Cost, got {cost!r}")
        cost.check(system)
        check_positive("t1", t1)
        check_int("n_points", n_points, minimum=2)
        options = OBJECTIVE_OPTIONS if options is None else options
        if not isinstance(options, SolveOptions):
            raise TypeError(f"options must be a fatjax.SolveOptions, got {options!r}")
        self.system, self.cost, self.t1 = system, cost, _as_float(t1)
        self.n_points, self.options = n_points, options

    def member(self, controller: AbstractController, x0, bias=None) -> MemberCost:
        """The cost of one rollout from `x0`, with a constant disturbance `bias`, if given,
        added to the plant's own (as a study's `RandomBias` adds it)."""
        system = self.system if bias is None else with_bias(self.system, bias)
        rollout = simulate(
            system,
            _Costed(controller, self.cost),
            x0,
            self.t1.astype(x0.dtype),
            n_points=self.n_points,
            options=self.options,
        )
        dhat, running = rollout.dhat
        # Success is the rollout's own: a solve that succeeded with a non-finite state,
        # input or controller state (the running cost is one) is `RESULTS.non_finite`.
        ok = rollout.successful
        # Saved points a failed solve never reached hold inf; the inputs are recomputed
        # here from safe states (not taken from `rollout.us`) so that the zero cotangent
        # of a failed member never meets cos(inf) on the way back.
        ts, xs, dhat, running = _safe(ok, rollout.ts), _safe(ok, rollout.xs), _safe(ok, dhat), _safe(ok, running[-1])
        us = jax.vmap(lambda t, x, z: controller(t, x, z, system).u)(ts, xs, dhat)
        peak = jnp.max(jnp.abs(us))
        final_state, final_dhat = xs[-1], dhat[-1]
        cost, error = self.cost, system.error(final_state)
        terminal = _quadratic(error, cost.terminal_weight)
        dhat_square = jnp.sum(final_dhat**2)
        dtype = x0.dtype
        log_e = log_error(error, cost.floor, cost.sharpness)
        main = cost.kind(Parts(running, terminal, log_e), cost)
        total = main + cost.peak_weight.astype(dtype) * peak + cost.dhat_weight.astype(dtype) * dhat_square
        # The outer `where`: a failed member costs the (constant) penalty, so its gradient
        # is exactly zero, and the safe values above keep that zero from being 0 * NaN.
        total = jnp.where(ok, total, self.cost.failure_penalty.astype(dtype))
        return MemberCost(
            total=total,
            running=running,
            terminal=terminal,
            peak_input=peak,
            final_dhat=jnp.sqrt(dhat_square),
            log_error=log_e,
            final_state=final_state,
            failed=~ok,
            result=rollout.result,
            num_steps=rollout.num_steps,
        )

    def _batch(self, x0s, biases):
        x0s = jnp.asarray(x0s)
        m = self.system.state_dim
        if x0s.ndim != 2 or x0s.shape[1] != m:
            raise ValueError(f"x0s must have shape (batch, {m}), got {x0s.shape}")
        if biases is not None:
            biases = jnp.asarray(biases, x0s.dtype)
            if biases.shape != x0s.shape:
                raise ValueError(f"biases must have the shape of x0s {x0s.shape}, got {biases.shape}")
        return x0s, biases, None if biases is None else 0

    def __call__(self, controller: AbstractController, x0s, biases=None) -> tuple[Float[Array, ""], MemberCost]:
        """`(mean_b J_b, per-member costs)` over the rows of `x0s` (and of `biases`)."""
        x0s, biases, bias_axis = self._batch(x0s, biases)
        controller.check(self.system)
        members = jax.vmap(self.member, in_axes=(None, 0, bias_axis))(controller, x0s, biases)
        return jnp.mean(members.total), members

    def value_and_grad(self, parameterise: Callable, theta, x0s, biases=None):
        """`((mean_b J_b, per-member costs), gradient of the mean with respect to theta)`,
        where `parameterise(theta)` gives the controller.

        The members' gradients are taken apart (under `vmap`: the same one batched
        backward pass as for the gradient of the mean) and a failed member's is replaced
        by zeros before the average. The double-`where` keeps NaN out of a member's cost,
        but not out of the solve's own backward pass: a state that went NaN inside a
        failed solve meets a zero cotangent as 0 * NaN. Masking the gradient itself
        keeps that NaN in its member, whatever made the solve fail.

        With `options.adjoint = diffrax.ForwardMode()` the gradient is taken in forward
        mode (`jax.jacfwd`), else in reverse mode through the adjoint given.
        """
        x0s, biases, bias_axis = self._batch(x0s, biases)

        def member(theta, x0, bias):
            cost = self.member(parameterise(theta), x0, bias)
            return cost.total, cost

        if isinstance(self.options.adjoint, diffrax.ForwardMode):
            # Forward mode: one tangent per parameter, carried through the one solve
            # (`jacfwd`); cheaper than a reverse pass when the parameters are few.
            def forward(theta, x0, bias):
                total, cost = member(theta, x0, bias)
                return total, (total, cost)

            gradient = jax.jacfwd(forward, has_aux=True)
            grads, (totals, members) = jax.vmap(gradient, in_axes=(None, 0, bias_axis))(theta, x0s, biases)
        else:
            gradient = jax.value_and_grad(member, has_aux=True)
            (totals, members), grads = jax.vmap(gradient, in_axes=(None, 0, bias_axis))(theta, x0s, biases)

        def average(g):
            ok = jnp.reshape(~members.failed, (-1,) + (1,) * (g.ndim - 1))
            return jnp.sum(jnp.where(ok, g, jnp.zeros_like(g)), axis=0) / g.shape[0]

        return (jnp.mean(totals), members), jax.tree.map(average, grads)
