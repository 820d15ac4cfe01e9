"""Worst-case search: the initial state (and, optionally, constant disturbance) in a box
from which the closed loop ends farthest from the goal.

The quantity maximised is the final error `max_j |e_j(t1)|`, `e = system.error(x)`
(angles wrapped). The search is multi-start projected gradient ascent with optax through
the closed loop:

- The search variables are the box's coordinates scaled to `[0, 1]` (one per state, and
  one per state of the bias where `disturbance_bound` is given), so that one learning
  rate fits every state whatever its unit; projection is a clip to `[0, 1]`.
- The ascent climbs a smooth surrogate: the log-sum-exp, at `temperature`, of
  `log |e_j(t1)|`. In log space the temperature is a relative one (0.1: errors within
  ~10 % of the largest share the gradient), and starts whose errors differ by orders of
  magnitude get steps of the same size. The controller's sign robust term (eq. 15),
  whose derivative is zero almost everywhere, is replaced by its `tanh` version during
  the search (`fatjax.tune.smooth`).
- Every start is tracked at its best point so far (by the hard max of the search
  rollout); at the end each start's best point is re-evaluated exactly, with the real
  controller, and the worst of those is reported.

Budget: a *rollout* is one closed-loop solve of one member; a value-and-gradient counts as
one. With `S = starts` and `k = steps`, the search uses `S * k` value-and-gradients (the
first of each start's evaluates the random start itself) and `S` exact re-evaluations:
`evaluations = S * (k + 1) <= budget`. By default `S = max(1, budget // 16)` and
`k = (budget - S) // S`.

For comparison, `budget` states drawn uniformly from the box with the same key (member
`i` from `fold_in(key, i)`; the search's starts are members `0..S-1`) are evaluated
exactly: the best of random sampling at the same number of rollouts.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._checks import check_finite, check_int, check_nonnegative, check_positive
from ._montecarlo import MONTECARLO_OPTIONS
from ._options import SolveOptions
from ._simulate import Rollout, simulate
from .controller import AbstractController
from .disturbances import ConstantBias, Sum
from .samplers import Box, default_box
from .systems import AbstractSystem
from .tune import smooth

__all__ = ["WorstCaseResult", "worst_case"]

_TINY = 1e-30  # keeps log(e^2) finite where a final error is exactly 0


def _rollout(system: AbstractSystem, controller: AbstractController, x0, bias, t1, n_points, options) -> Rollout:
    """The one place this module calls `simulate`."""
    if bias is not None:
        xi = ConstantBias(bias) if system.disturbance is None else Sum(system.disturbance, ConstantBias(bias))
        system = eqx.tree_at(lambda s: s.disturbance, system, xi, is_leaf=lambda node: node is None)
    return simulate(system, controller, x0, t1, n_points=n_points, options=options)


class _Problem(eqx.Module):
    """What one member's rollout depends on, apart from its search variables."""

    system: AbstractSystem
    low: Any
    high: Any
    bound: Any  # bias bound (m,), or None: no disturbance searched
    t1: Any
    options: SolveOptions

    def decode(self, p):
        """`(x0, bias)` from search variables `p` in `[0, 1]^k`."""
        m = self.low.shape[0]
        x0 = self.low + p[:m] * (self.high - self.low)
        bias = None if self.bound is None else self.bound * (2 * p[m:] - 1)
        return x0, bias

    def final(self, controller, p):
        """`(e(t1), ok)` of the member at `p`: its final error vector and whether the solve
        succeeded with finite values (a failed member's error is zeros)."""
        x0, bias = self.decode(p)
        rollout = _rollout(self.system, controller, x0, bias, self.t1, 2, self.options)
        error = self.system.error(rollout.final_state)
        ok = rollout.successful & jnp.all(jnp.isfinite(error))
        return jnp.where(ok, error, jnp.zeros_like(error)), ok


def _surrogate(error, temperature):
    """Smooth max of `log |e_j|`: `T logsumexp(log|e_j| / T)`."""
    log_abs = 0.5 * jnp.log(error**2 + jnp.asarray(_TINY, error.dtype))
    return temperature * jax.nn.logsumexp(log_abs / temperature)


@eqx.filter_jit
def _ascent_step(problem, controller, params, opt_state, best_params, best_error, temperature, learning_rate):
    """One value-and-gradient per start, one Adam step (ascent), the clip to the box,
    and each start's best point so far (by the hard max of its search rollout). Adam is
    built here from a traced learning rate, so that a new rate does not recompile."""

    def member(p):
        error, ok = problem.final(controller, p)
        value = jnp.where(ok, _surrogate(error, temperature), jnp.zeros((), error.dtype))
        return value, (jnp.max(jnp.abs(error)), ok)

    (_, (hard, ok)), grads = jax.vmap(jax.value_and_grad(member, has_aux=True))(params)
    ok = ok & jnp.all(jnp.isfinite(grads), axis=1)
    grads = jnp.where(ok[:, None], grads, jnp.zeros_like(grads))
    hard = jnp.where(ok, hard, -jnp.inf)
    improved = hard > best_error
    best_params = jnp.where(improved[:, None], params, best_params)
    best_error = jnp.where(improved, hard, best_error)
    with jax.numpy_dtype_promotion("standard"):  # optax's int step counts meet floats
        updates, opt_state = optax.adam(learning_rate).update(-grads, opt_state, params)  # optax descends; we ascend
        params = jnp.clip(optax.apply_updates(params, updates), 0.0, 1.0)
    return params, opt_state, best_params, best_error, jnp.sum(~ok)


@eqx.filter_jit
def _exact(problem, controller, params):
    """Exact final errors `max_j |e_j(t1)|` (nan where the solve failed) and final errors."""
    errors, ok = jax.vmap(lambda p: problem.final(controller, p))(params)
    return jnp.where(ok, jnp.max(jnp.abs(errors), axis=1), jnp.nan), errors


def _exact_chunked(problem, controller, params, chunk: int):
    """`_exact` over fixed-shape chunks of `chunk` members (the last padded with copies
    of its first), so that every call reuses one compiled program."""
    values, errors = [], []
    for begin in range(0, params.shape[0], chunk):
        part = params[begin : begin + chunk]
        count = part.shape[0]
        if count < chunk:
            part = jnp.concatenate([part, jnp.broadcast_to(part[:1], (chunk - count, part.shape[1]))])
        value, error = _exact(problem, controller, part)
        values.append(np.asarray(value)[:count])
        errors.append(np.asarray(error)[:count])
    return np.concatenate(values), np.concatenate(errors)


class WorstCaseResult(NamedTuple):
    """What `worst_case` found. Arrays are numpy; `bias` fields are None without a
    `disturbance_bound`."""

    x0: np.ndarray  # the worst initial state found
    bias: np.ndarray | None  # its constant disturbance
    final_error: float  # max_j |e_j(t1)| from x0, exact (real controller)
    final_abs_error: np.ndarray  # |e_j(t1)| per state
    worst_state: int  # the state j attaining the max
    evaluations: int  # rollouts the search used (<= budget)
    budget: int
    starts: int
    steps: int  # ascent steps per start
    best_so_far: np.ndarray  # (steps,): best search-rollout error after each step (all starts)
    best_so_far_evaluations: np.ndarray  # (steps,): rollouts used by then (starts * (step + 1))
    candidates: np.ndarray  # (starts, m): each start's best point
    candidate_errors: np.ndarray  # (starts,): their exact final errors (nan: failed)
    failed: int  # rollouts of the search (ascent and exact) whose solve failed
    random_x0: np.ndarray | None  # the worst of `budget` uniform draws (exact)
    random_bias: np.ndarray | None
    random_final_error: float | None
    random_evaluations: int  # budget, or 0 when not compared
    random_best_so_far: np.ndarray | None  # (budget,): running max over the draws
    random_failed: int
    t1: float
    tol: float
    seconds: float  # wall time of the search, compiles included
    random_seconds: float
    system: AbstractSystem
    controller: AbstractController
    options: SolveOptions

    @property
    def converged(self) -> bool:
        """Whether even the worst case found ends within `tol` of the goal."""
        return bool(self.final_error < self.tol)

    def rollout(self, n_points: int = 501) -> Rollout:
        """The exact closed loop from the worst case found, saved at `n_points` times (one
        more rollout, outside the budget: for plots)."""
        check_int("n_points", n_points, minimum=2)
        dtype = jnp.result_type(float)
        bias = None if self.bias is None else jnp.asarray(self.bias, dtype)
        x0 = jnp.asarray(self.x0, dtype)
        return _rollout(self.system, self.controller, x0, bias, self.t1, n_points, self.options)


def _check_box(box, system: AbstractSystem) -> tuple[np.ndarray, np.ndarray]:
    if box is None:
        return default_box(system)
    if isinstance(box, Box):
        low, high = np.asarray(box.low, dtype=float), np.asarray(box.high, dtype=float)
    else:
        try:
            low, high = box
        except (TypeError, ValueError):
            raise TypeError(f"box must be a fatjax.Box or a pair (low, high), got {box!r}") from None
        check_finite("box", low)
        check_finite("box", high)
        low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    m = system.state_dim
    if low.shape != (m,) or high.shape != (m,):
        raise ValueError(
            f"box must have low and high of shape ({m},) for {type(system).__name__} "
            f"(states {', '.join(system.state_names)}), got shapes {low.shape} and {high.shape}"
        )
    if not np.all(low <= high):
        raise ValueError(f"box needs low <= high in every state, got low {low.tolist()}, high {high.tolist()}")
    return low, high


def _check_key(key):
    if isinstance(key, jax.Array) and jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and key.shape == ():
        return key
    if isinstance(key, (jax.Array, np.ndarray)) and key.dtype == np.uint32 and key.shape == (2,):
        return jax.random.wrap_key_data(key)
    raise TypeError(f"key must be one jax.random.key(seed), got {key!r}")


def worst_case(
    system: AbstractSystem,
    controller: AbstractController,
    *,
    key,
    budget: int = 512,
    starts: int | None = None,
    steps: int | None = None,
    t1=10.0,
    box=None,
    disturbance_bound=None,
    temperature: float = 0.1,
    learning_rate: float = 0.05,
    tol: float = 1e-2,
    compare_random: bool = True,
    options: SolveOptions | None = None,
) -> WorstCaseResult:
    """The initial state in `box` (default `system.default_box()`; a `fatjax.Box` or
    `(low, high)`) with the largest final error `max_j |e_j(t1)|` under `controller`,
    found by multi-start projected gradient ascent (Adam at `learning_rate`, in box
    coordinates scaled to `[0, 1]`) on a log-sum-exp surrogate at `temperature`; see the
    module docstring for the surrogate and the budget.

    - `budget`: rollouts the search may use (a value-and-gradient counts as one), at
      least `2 * starts`: one ascent step and one exact re-evaluation per start.
    - `starts` (default `max(1, budget // 16)`) random starts, `steps` ascent steps each
      (default `(budget - starts) // starts`; `starts * (steps + 1) <= budget`).
    - `disturbance_bound`: a scalar or one value per state; with it a constant bias
      `|xi_j| <= bound_j` (eq. 1) is searched too.
    - `tol`: `result.converged` says whether the worst case found is within it.
    - `compare_random`: also evaluate `budget` uniform draws from the box with the exact
      controller (member `i` from `fold_in(key, i)`; the starts are the first `starts`).
    - `options`: how each rollout is integrated (`fatjax.SolveOptions`, default
      `MONTECARLO_OPTIONS`: a batch of starts waits for its slowest member).
    """
    if not isinstance(system, AbstractSystem):
        raise TypeError(f"system must be a fatjax system (e.g. fatjax.Unicycle()), got {system!r}")
    if not isinstance(controller, AbstractController):
        raise TypeError(f"controller must be a fatjax controller (e.g. fatjax.FATController()), got {controller!r}")
    controller.check(system)
    key = _check_key(key)
    check_int("budget", budget, minimum=2)
    if starts is None:
        starts = max(1, budget // 16)
    check_int("starts", starts, minimum=1)
    if budget < 2 * starts:
        raise ValueError(
            f"budget must be at least 2 * starts = {2 * starts} (one ascent step and one exact "
            f"re-evaluation per start), got budget {budget}; lower starts or raise budget"
        )
    if steps is None:
        steps = (budget - starts) // starts
    check_int("steps", steps, minimum=1)
    if starts * (steps + 1) > budget:
        raise ValueError(
            f"steps must satisfy starts * (steps + 1) <= budget, i.e. steps <= {budget // starts - 1} "
            f"for starts {starts} and budget {budget}, got {steps}"
        )
    check_positive("t1", t1)
    if np.ndim(t1) != 0:
        raise ValueError(f"t1 must be a scalar, got shape {np.shape(t1)}")
    low, high = _check_box(box, system)
    m = system.state_dim
    if disturbance_bound is not None:
        check_nonnegative("disturbance_bound", disturbance_bound)
        if np.shape(disturbance_bound) not in ((), (m,)):
            raise ValueError(
                f"disturbance_bound must be a scalar or of shape ({m},), got shape {np.shape(disturbance_bound)}"
            )
    for name, value in (("temperature", temperature), ("learning_rate", learning_rate), ("tol", tol)):
        check_positive(name, value)
        if np.ndim(value) != 0:
            raise ValueError(f"{name} must be a scalar, got shape {np.shape(value)}")
    if not isinstance(compare_random, bool):
        raise TypeError(f"compare_random must be True or False, got {compare_random!r}")
    options = MONTECARLO_OPTIONS if options is None else options
    if not isinstance(options, SolveOptions):
        raise TypeError(f"options must be a fatjax.SolveOptions, got {options!r}")

    dtype = jnp.result_type(float)
    bound = None if disturbance_bound is None else jnp.broadcast_to(jnp.asarray(disturbance_bound, dtype), (m,))
    problem = _Problem(
        system, jnp.asarray(low, dtype), jnp.asarray(high, dtype), bound, jnp.asarray(t1, dtype), options
    )
    size = m if bound is None else 2 * m
    # Member i of the random stream; the search starts from members 0..starts-1.
    draws = budget if compare_random else starts
    stream = jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(key, i), (size,), dtype))(jnp.arange(draws))

    began = time.perf_counter()
    search_controller = smooth(controller)
    params = stream[:starts]
    learning_rate_, temperature_ = jnp.asarray(learning_rate, dtype), jnp.asarray(temperature, dtype)
    with jax.numpy_dtype_promotion("standard"):
        opt_state = optax.adam(learning_rate_).init(params)
    best_params, best_error = params, jnp.full((starts,), -jnp.inf, dtype)
    history, failed = [], 0
    for _ in range(steps):
        params, opt_state, best_params, best_error, n_failed = _ascent_step(
            problem, search_controller, params, opt_state, best_params, best_error, temperature_, learning_rate_
        )
        history.append(float(jnp.max(best_error)))
        failed += int(n_failed)
    candidate_errors, candidate_abs = _exact_chunked(problem, controller, best_params, starts)
    failed += int(np.sum(np.isnan(candidate_errors)))
    evaluations = starts * (steps + 1)
    if np.all(np.isnan(candidate_errors)):
        worst = 0
        final_error = float("nan")
    else:
        worst = int(np.nanargmax(candidate_errors))
        final_error = float(candidate_errors[worst])
    x0, bias = (None if v is None else np.asarray(v) for v in problem.decode(best_params[worst]))
    final_abs = np.abs(candidate_abs[worst])
    seconds = time.perf_counter() - began

    random_x0 = random_bias = random_error = random_curve = None
    random_failed, random_seconds = 0, 0.0
    if compare_random:
        began = time.perf_counter()
        errors, _ = _exact_chunked(problem, controller, stream[:budget], starts)
        random_seconds = time.perf_counter() - began
        random_failed = int(np.sum(np.isnan(errors)))
        ranked = np.where(np.isnan(errors), -np.inf, errors)
        random_curve = np.maximum.accumulate(ranked)
        best = int(np.argmax(ranked))
        random_error = float(errors[best])
        random_x0, random_bias = (None if v is None else np.asarray(v) for v in problem.decode(stream[best]))

    return WorstCaseResult(
        x0=x0,
        bias=bias,
        final_error=final_error,
        final_abs_error=final_abs,
        worst_state=int(np.argmax(final_abs)),
        evaluations=evaluations,
        budget=budget,
        starts=starts,
        steps=steps,
        best_so_far=np.asarray(history),
        best_so_far_evaluations=starts * np.arange(1, steps + 1),
        candidates=np.asarray(jax.vmap(lambda p: problem.decode(p)[0])(best_params)),
        candidate_errors=candidate_errors,
        failed=failed,
        random_x0=random_x0,
        random_bias=random_bias,
        random_final_error=random_error,
        random_evaluations=budget if compare_random else 0,
        random_best_so_far=random_curve,
        random_failed=random_failed,
        t1=float(t1),
        tol=float(tol),
        seconds=seconds,
        random_seconds=random_seconds,
        system=system,
        controller=controller,
        options=options,
    )
