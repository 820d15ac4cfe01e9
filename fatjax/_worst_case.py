"""Worst-case search: the initial state (and, optionally, constant disturbance) in a box
from which the closed loop ends farthest from the goal.

The quantity maximised is the final error `max_j |e_j(t1)|`, `e = system.error(x)`
(angles wrapped). Every point the search looks at is one exact rollout with the real
controller, so the answer is the worst of everything evaluated, never a surrogate's.

The search, in box coordinates scaled to `[0, 1]` (one per state, and one per state of
the bias where `disturbance_bound` is given, so that one step size fits every state
whatever its unit):

1. **Exploration**: the first members of a uniform random stream (member `i` from
   `fold_in(key, i)`), about a quarter of the budget.
2. **Local refinement**: from each of the `starts` best explored points, a compass
   (pattern) search: each step polls the point `+-h` along every coordinate (clipped to
   the box), moves to the best poll if it is worse than the point (keeping `h`), and
   halves `h` otherwise; `h` starts at a tenth of the box.
3. **The failure boundary**, when exploring met rollouts that failed (the solver gave up,
   or the state left the floats): as many compass searches again, each started on the
   finite side of the boundary of the failed region. From each of the failed points
   nearest the worst finite one, the segment to its nearest finite explored point is
   halved `_BISECTIONS` times, keeping the finite end; the compass then starts there with
   `h` twice the bracket. Why: on a loop that diverges from part of the box, the largest
   errors a solve still reaches at `t1` are its members that have only just begun to
   diverge, and they lie next to the failed region, in thin slivers that neither random
   draws nor a compass search from the bulk find (the unicycle with a trailer: the two
   largest errors of 1,024 draws each had failed starts within 0.04 along a coordinate,
   and errors of half their size a little farther off). The compass steps pay for them;
   a loop without failures is searched exactly as before.

Why derivative-free: the closed loops of the zoo differ in kind. Where the final error is a
smooth function of the start (the paper's unicycle), a compass search climbs to the worst
corner as precisely as gradient ascent did, with forward solves only. Where the loop
diverges (the car and the chained form with `K = I`), the final error at `t1` depends on
the start chaotically: changing `x0` by `1e-9`, or the solver's tolerance, moves it by a
factor of several. A gradient there is the derivative of numerical noise, and ascent on it
did worse than random sampling; local polling of the worst points found still finds larger
values than random draws, because large errors cluster in regions of the box.

Budget: a *rollout* is one closed-loop solve of one member. With `S = starts`, `k`
search variables and `n` steps, the refinement polls `S * 2k` points a step and the
exploration takes the rest: `budget = exploration + n * S * 2k`, with at least `S`
explored points. By default `n` is about 10 and the exploration about a quarter. With
`F` boundary searches (at most `S`), `budget >= exploration + F * _BISECTIONS +
n * (S + F) * 2k`: `n` shrinks to fit (or, when `steps` is given, `F` does).

For comparison, `budget` uniform draws from the same stream are evaluated too (the
exploration is their first part, reused, not solved again): the best of random sampling
with the same number of rollouts. The result is the worst of both, and says which found it.

How good the answer is: the best so far after each step (`search.best_so_far`), the gain
of the last quarter of the search (`late_gain`: above 0, more budget was still helping),
and the worst start solved again at a 100 times tighter tolerance
(`tight_final_error`): where that differs by more than 1 % (`sensitive`), the final error
is not determined by the closed loop at the solver's tolerance, and the number is a sample
of a chaotic or diverging loop rather than a bound.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _defaults
from ._checks import as_key, check_finite, check_int, check_nonnegative, check_positive
from ._options import MONTECARLO_OPTIONS, SolveOptions
from ._simulate import Rollout, simulate
from .controller import AbstractController
from .disturbances import with_bias
from .samplers import Box, default_box
from .systems import AbstractSystem

__all__ = ["Sample", "SearchTrace", "WorstCaseResult", "worst_case"]

_INITIAL_STEP = 0.1  # of the box's width, in every search variable
_TARGET_STEPS = 10  # compass steps per start the default `starts` aims at
_SENSITIVE = 1e-2  # relative change under a tighter tolerance that marks a sensitive answer
_TIGHTER = 100.0  # how much tighter the confirming solve's tolerances are
_BISECTIONS = 6  # halvings of a failed-to-finite segment: the boundary to 1/64 of it
_MIN_STEP = 1e-3  # the smallest initial compass step of a boundary search


def _rollout(system: AbstractSystem, controller: AbstractController, x0, bias, t1, n_points, options) -> Rollout:
    """The one place this module calls `simulate`."""
    system = system if bias is None else with_bias(system, bias)
    return simulate(system, controller, x0, t1, n_points=n_points, options=options)


class _Problem(eqx.Module):
    """What one member's rollout depends on, apart from its search variables."""

    system: AbstractSystem
    controller: AbstractController
    low: Any
    high: Any
    bound: Any  # bias bound (m,), or None: no disturbance searched
    t1: Any
    options: SolveOptions

    @property
    def size(self) -> int:
        """The number of search variables."""
        m = self.low.shape[0]
        return m if self.bound is None else 2 * m

    def decode(self, p):
        """`(x0, bias)` from search variables `p` in `[0, 1]^size`."""
        m = self.low.shape[0]
        x0 = self.low + p[:m] * (self.high - self.low)
        bias = None if self.bound is None else self.bound * (2 * p[m:] - 1)
        return x0, bias

    def final(self, p):
        """`(e(t1), ok)` of the member at `p`: its final error vector and whether the solve
        succeeded with finite values (a failed member's error is zeros)."""
        x0, bias = self.decode(p)
        rollout = _rollout(self.system, self.controller, x0, bias, self.t1, 2, self.options)
        error = self.system.error(rollout.final_state)
        ok = rollout.successful & jnp.all(jnp.isfinite(error))
        return jnp.where(ok, error, jnp.zeros_like(error)), ok


@eqx.filter_jit
def _exact(problem, params):
    """Final errors `max_j |e_j(t1)|` (nan where the solve failed) and error vectors."""
    errors, ok = jax.vmap(problem.final)(params)
    return jnp.where(ok, jnp.max(jnp.abs(errors), axis=1), jnp.nan), errors


class _Evaluator:
    """Exact rollouts in fixed-shape chunks (the last padded with copies of its first), so
    that every call reuses one compiled program; counts what it solved and what failed."""

    def __init__(self, problem: _Problem, chunk: int):
        self.problem, self.chunk = problem, chunk
        self.evaluations = self.failed = 0

    def __call__(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        values, errors = [], []
        dtype = self.problem.low.dtype
        for begin in range(0, params.shape[0], self.chunk):
            part = params[begin : begin + self.chunk]
            count = part.shape[0]
            if count < self.chunk:
                part = np.concatenate([part, np.broadcast_to(part[:1], (self.chunk - count, part.shape[1]))])
            value, error = _exact(self.problem, jnp.asarray(part, dtype))
            values.append(np.asarray(value)[:count])
            errors.append(np.asarray(error)[:count])
        values = np.concatenate(values)
        self.evaluations += values.size
        self.failed += int(np.sum(np.isnan(values)))
        return values, np.concatenate(errors)


@dataclasses.dataclass(frozen=True)
class Sample:
    """The worst point one method found. Arrays are numpy; `bias` is None without a
    `disturbance_bound`; `final_error` is nan when every rollout failed."""

    x0: np.ndarray
    bias: np.ndarray | None
    final_error: float  # max_j |e_j(t1)|, exact (real controller)
    final_abs_error: np.ndarray  # |e_j(t1)| per state
    evaluations: int  # rollouts used
    failed: int  # of those, how many failed (solver or non-finite values)
    best_so_far: np.ndarray  # worst final error found after each batch of rollouts
    best_so_far_evaluations: np.ndarray  # rollouts used by then
    seconds: float  # wall time, compiles included


@dataclasses.dataclass(frozen=True)
class SearchTrace(Sample):
    """The search's own result, with what it explored and refined."""

    starts: int  # local searches from the worst points explored
    boundary_starts: int  # local searches from the boundary of the failed region (module docstring)
    steps: int  # compass steps per start
    exploration: int  # uniform draws explored first (the random comparison's first members)
    candidates: np.ndarray  # (starts + boundary_starts, m): each local search's final point (initial states)
    candidate_errors: np.ndarray  # (starts + boundary_starts,): their exact final errors (nan: failed)


@dataclasses.dataclass(frozen=True)
class WorstCaseResult:
    """What `worst_case` found: the worst of every point evaluated, the search's and the
    random comparison's (`found_by` says whose), with both methods' own results."""

    x0: np.ndarray  # the worst initial state seen
    bias: np.ndarray | None  # its constant disturbance
    final_error: float  # max_j |e_j(t1)| from x0, exact (real controller)
    final_abs_error: np.ndarray  # |e_j(t1)| per state
    worst_state: int  # the state j attaining the max
    found_by: str  # "search" or "random"
    search: SearchTrace
    random: Sample | None  # None when not compared
    late_gain: float  # relative gain of the search's last quarter of rollouts (> 0: still improving)
    tight_final_error: float  # the worst start solved again at 100x tighter tolerances
    budget: int
    t1: float
    tol: float
    system: AbstractSystem
    controller: AbstractController
    options: SolveOptions

    @property
    def evaluations(self) -> int:
        """Rollouts used: the search's and the random comparison's (the exploration once)."""
        extra = 0 if self.random is None else self.random.evaluations - self.search.exploration
        return self.search.evaluations + extra

    @property
    def converged(self) -> bool:
        """Whether even the worst case found ends within `tol` of the goal."""
        return bool(self.final_error < self.tol)

    @property
    def sensitive(self) -> bool:
        """Whether the worst final error moves by more than 1 % under 100x tighter solver
        tolerances: then it is not a property of the closed loop alone (a chaotic or
        diverging loop) and should be read as a sample, not a bound."""
        change = abs(self.tight_final_error - self.final_error)
        return bool(not change <= _SENSITIVE * abs(self.final_error))

    def rollout(self, n_points: int = 501, options: SolveOptions | None = None) -> Rollout:
        """The exact closed loop from the worst case found, saved at `n_points` times (one
        more rollout, outside the budget: for plots)."""
        check_int("n_points", n_points, minimum=2)
        dtype = jnp.result_type(float)
        bias = None if self.bias is None else jnp.asarray(self.bias, dtype)
        x0 = jnp.asarray(self.x0, dtype)
        options = self.options if options is None else options
        return _rollout(self.system, self.controller, x0, bias, self.t1, n_points, options)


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


def plan(budget: int, size: int, starts: int | None = None, steps: int | None = None) -> tuple[int, int, int]:
    """`(starts, steps, exploration)` for a budget of rollouts and `size` search variables
    (see the module docstring), or `ValueError` naming what does not fit."""
    check_int("budget", budget, minimum=2)
    polls = 2 * size
    refine = budget - budget // 4
    if starts is None:
        starts = max(1, refine // (polls * _TARGET_STEPS))
    check_int("starts", starts, minimum=1)
    if budget < starts * (1 + polls):
        raise ValueError(
            f"budget must be at least starts * (1 + 2 * {size}) = {starts * (1 + polls)} (each start explored "
            f"once and one compass step of {polls} polls), got budget {budget}; lower starts or raise budget"
        )
    if steps is None:
        steps = max(1, min(refine, budget - starts) // (polls * starts))
    check_int("steps", steps, minimum=1)
    exploration = budget - steps * polls * starts
    if exploration < starts:
        raise ValueError(
            f"steps must leave at least starts = {starts} rollouts to explore: steps <= "
            f"{(budget - starts) // (polls * starts)} for starts {starts} and budget {budget}, got {steps}"
        )
    return starts, steps, exploration


def _compass(evaluate: _Evaluator, points, values, errors, step, steps: int):
    """Compass search from each row of `points` (their final errors `values`, -inf where
    failed, error vectors `errors` and initial steps `step`): `steps` rounds of `+-h`
    polls along every coordinate, all starts in one batch. Returns the final points,
    values and error vectors, and the best value after each round."""
    starts, size = points.shape
    directions = np.concatenate([np.eye(size), -np.eye(size)])  # (2 size, size)
    rows = np.arange(starts)
    history = []
    for _ in range(steps):
        polls = np.clip(points[:, None, :] + step[:, None, None] * directions, 0.0, 1.0)
        polled, polled_errors = evaluate(polls.reshape(-1, size))
        polled = np.where(np.isnan(polled), -np.inf, polled).reshape(starts, 2 * size)
        best = np.argmax(polled, axis=1)
        better = polled[rows, best] > values
        points = np.where(better[:, None], polls[rows, best], points)
        values = np.where(better, polled[rows, best], values)
        errors = np.where(better[:, None], polled_errors.reshape(starts, 2 * size, -1)[rows, best], errors)
        step = np.where(better, step, step / 2)
        history.append(float(np.max(values)))
    return points, values, errors, np.asarray(history)


def _ranked(values):
    """Final errors with failed rollouts (nan) ranked below every finite one."""
    return np.where(np.isnan(values), -np.inf, values)


def _worst(problem: _Problem, params, values, errors) -> dict:
    """The fields of a `Sample` for the worst of `params` (their `values` and `errors`)."""
    best = int(np.argmax(values))
    x0, bias = (None if v is None else np.asarray(v) for v in problem.decode(jnp.asarray(params[best])))
    final = float(values[best]) if np.isfinite(values[best]) else float("nan")
    return dict(x0=x0, bias=bias, final_error=final, final_abs_error=np.abs(errors[best]))


def _late_gain(curve: np.ndarray, evaluations: np.ndarray) -> float:
    """The relative gain of the best so far over the last quarter of the rollouts."""
    earlier = curve[evaluations <= 0.75 * evaluations[-1]]
    before = earlier[-1] if earlier.size else curve[0]
    if not (np.isfinite(before) and before > 0 and np.isfinite(curve[-1])):
        return float("nan")
    return float(curve[-1] / before - 1)


def _validated(system, controller, key, t1, box, disturbance_bound, tol, compare_random, options):
    """Every argument checked, before anything compiles: `(the search's problem, key)`."""
    if not isinstance(system, AbstractSystem):
        raise TypeError(f"system must be a fatjax system (e.g. fatjax.Unicycle()), got {system!r}")
    if not isinstance(controller, AbstractController):
        raise TypeError(f"controller must be a fatjax controller (e.g. fatjax.FATController()), got {controller!r}")
    controller.check(system)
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
    check_positive("tol", tol)
    if np.ndim(tol) != 0:
        raise ValueError(f"tol must be a scalar, got shape {np.shape(tol)}")
    if not isinstance(compare_random, bool):
        raise TypeError(f"compare_random must be True or False, got {compare_random!r}")
    if not isinstance(options, SolveOptions):
        raise TypeError(f"options must be a fatjax.SolveOptions, got {options!r}")
    key = as_key(key)
    dtype = jnp.result_type(float)
    bound = None if disturbance_bound is None else jnp.broadcast_to(jnp.asarray(disturbance_bound, dtype), (m,))
    problem = _Problem(
        system, controller, jnp.asarray(low, dtype), jnp.asarray(high, dtype), bound, jnp.asarray(t1, dtype), options
    )
    return problem, key


def _tight_final_error(problem: _Problem, p) -> float:
    """`max_j |e_j(t1)|` from `p` solved again with 100x tighter tolerances and 10x the step
    budget (nan when the options' step-size controller has no tolerances, or it fails)."""
    if problem.options.tolerances is None:
        return float("nan")
    rtol, atol = problem.options.tolerances
    options = problem.options.replace(
        rtol=rtol / _TIGHTER, atol=atol / _TIGHTER, max_steps=10 * problem.options.max_steps
    )
    value, _ = _exact(dataclasses.replace(problem, options=options), jnp.asarray(p)[None])
    return float(value[0])


def _boundary(evaluate: _Evaluator, explore, explored, errors, count: int):
    """Up to `count` points on the finite side of the failed region's boundary, with their
    values, error vectors and initial compass steps (module docstring, step 3)."""
    failed, finite = np.flatnonzero(np.isnan(explored)), np.flatnonzero(~np.isnan(explored))
    worst = explore[finite[np.argmax(explored[finite])]]
    chosen = failed[np.argsort(np.sum((explore[failed] - worst) ** 2, axis=1), kind="stable")[:count]]
    inside = explore[chosen]
    distances = np.sum((explore[finite][None] - inside[:, None]) ** 2, axis=-1)
    nearest = finite[np.argmin(distances, axis=1)]
    outside, values, vectors = explore[nearest], explored[nearest], errors[nearest]
    for _ in range(_BISECTIONS):
        middle = (inside + outside) / 2
        value, vector = evaluate(middle)
        ok = ~np.isnan(value)
        outside = np.where(ok[:, None], middle, outside)
        values, vectors = np.where(ok, value, values), np.where(ok[:, None], vector, vectors)
        inside = np.where(ok[:, None], inside, middle)
    step = np.maximum(2 * np.max(np.abs(inside - outside), axis=1), _MIN_STEP)
    return outside, values, vectors, step


def _boundary_budget(explored, budget: int, starts: int, steps: int, fixed_steps: bool, size: int):
    """`(boundary searches, compass steps)` the budget leaves after exploring `explored`."""
    polls = 2 * size
    count = min(int(np.sum(np.isnan(explored))), starts) if np.any(~np.isnan(explored)) else 0
    while count:
        left = budget - explored.size - count * _BISECTIONS
        if fixed_steps and left >= steps * polls * (starts + count):
            return count, steps
        if not fixed_steps and left // (polls * (starts + count)) >= 1:
            return count, left // (polls * (starts + count))
        count -= 1
    return 0, steps


def _search(problem, evaluate, explore, budget: int, starts: int, steps: int, fixed_steps: bool):
    """Evaluate the uniform points `explore`, then compass search from the `starts` worst:
    the trace, the searched points and their final errors, and what exploring evaluated
    (values and error vectors; the random comparison reuses them)."""
    began = time.perf_counter()
    explored, explored_errors = evaluate(explore)
    ranked = _ranked(explored)
    top = np.argsort(-ranked, kind="stable")[:starts]
    points, values, errors = explore[top], ranked[top], explored_errors[top]
    step = np.full(starts, _INITIAL_STEP)
    boundary, steps = _boundary_budget(explored, budget, starts, steps, fixed_steps, problem.size)
    best, counts = [np.max(ranked)], [len(explore)]
    if boundary:
        found = _boundary(evaluate, explore, explored, explored_errors, boundary)
        points, values, errors, step = (np.concatenate([a, b]) for a, b in zip((points, values, errors, step), found))
        best, counts = best + [max(best[0], np.max(found[1]))], counts + [evaluate.evaluations]
    points, values, errors, history = _compass(evaluate, points, values, errors, step, steps)
    polls = 2 * problem.size * (starts + boundary)
    search = SearchTrace(
        **_worst(problem, points, values, errors),
        evaluations=evaluate.evaluations,
        failed=evaluate.failed,
        best_so_far=np.concatenate([best, history]),
        best_so_far_evaluations=np.concatenate([counts, counts[-1] + polls * np.arange(1, steps + 1)]),
        seconds=time.perf_counter() - began,
        starts=starts,
        boundary_starts=boundary,
        steps=steps,
        exploration=len(explore),
        candidates=np.asarray(jax.vmap(lambda p: problem.decode(p)[0])(jnp.asarray(points))),
        candidate_errors=np.where(np.isfinite(values), values, np.nan),
    )
    return search, points, values, (explored, explored_errors)


def _random(problem, evaluate, stream, explored):
    """The random comparison over the uniform `stream`, whose first part exploring has
    evaluated (`explored`: values, error vectors): its trace and its worst point."""
    began, failed = time.perf_counter(), evaluate.failed
    explored_values, explored_errors = explored
    drawn, drawn_errors = evaluate(stream[len(explored_values) :])
    ranked = _ranked(np.concatenate([explored_values, drawn]))
    sample = Sample(
        **_worst(problem, stream, ranked, np.concatenate([explored_errors, drawn_errors])),
        evaluations=len(stream),
        failed=int(np.sum(np.isnan(explored_values))) + evaluate.failed - failed,
        best_so_far=np.maximum.accumulate(ranked),
        best_so_far_evaluations=np.arange(1, len(stream) + 1),
        seconds=time.perf_counter() - began,
    )
    return sample, stream[int(np.argmax(ranked))]


def worst_case(
    system: AbstractSystem,
    controller: AbstractController,
    *,
    key,
    budget: int = _defaults.WORST_CASE_BUDGET,
    starts: int | None = None,
    steps: int | None = None,
    t1=_defaults.T1,
    box=None,
    disturbance_bound=None,
    tol: float = _defaults.TOL,
    compare_random: bool = True,
    options: SolveOptions | None = None,
) -> WorstCaseResult:
    """The initial state in `box` (default `system.default_box()`; a `fatjax.Box` or
    `(low, high)`) with the largest final error `max_j |e_j(t1)|` under `controller`:
    uniform exploration, then a compass search from the `starts` worst points explored
    (see the module docstring for the method, the budget and the checks of the answer).

    - `budget`: rollouts the search may use, at least `starts * (1 + 2k)` for `k` search
      variables (the states, and the bias's with `disturbance_bound`).
    - `starts` local searches (default: about 10 compass steps each) of `steps` steps
      (default: what the budget leaves after exploring about a quarter of it).
    - `disturbance_bound`: a scalar or one value per state; with it a constant bias
      `|xi_j| <= bound_j` (eq. 1), added to the plant's own disturbance, is searched too.
    - `tol`: `result.converged` says whether the worst case found is within it.
    - `compare_random`: also evaluate `budget` uniform draws (member `i` from
      `fold_in(key, i)`; the exploration is their first part). The result is the worst of
      both.
    - `options`: how each rollout is integrated (`fatjax.SolveOptions`, default
      `MONTECARLO_OPTIONS`: a batch of starts waits for its slowest member).

    Returns a `fatjax.WorstCaseResult` (`x0`, `final_error`, `found_by`, `search`,
    `random`, `sensitive`, ...). Raises `TypeError`/`ValueError` naming the argument,
    before anything compiles.

    ```python
    setup = fatjax.paper.unicycle()
    worst = fatjax.worst_case(setup.system, setup.controller, key=jax.random.key(0), budget=28, starts=2, t1=2.0)
    assert worst.final_error >= worst.random.final_error
    ```
    """
    options = MONTECARLO_OPTIONS if options is None else options
    problem, key = _validated(system, controller, key, t1, box, disturbance_bound, tol, compare_random, options)
    fixed_steps = steps is not None
    starts, steps, exploration = plan(budget, problem.size, starts, steps)
    polls = 2 * problem.size * starts
    draws = budget if compare_random else exploration
    dtype = problem.low.dtype
    stream = np.asarray(
        jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(key, i), (problem.size,), dtype))(jnp.arange(draws))
    )
    evaluate = _Evaluator(problem, polls)

    search, points, values, explored = _search(
        problem, evaluate, stream[:exploration], budget, starts, steps, fixed_steps
    )
    random, worst, p = None, search, points[int(np.argmax(values))]
    if compare_random:
        random, drawn = _random(problem, evaluate, stream, explored)
        if _ranked(random.final_error) > _ranked(search.final_error):
            worst, p = random, drawn
    return WorstCaseResult(
        x0=worst.x0,
        bias=worst.bias,
        final_error=worst.final_error,
        final_abs_error=worst.final_abs_error,
        worst_state=int(np.argmax(worst.final_abs_error)),
        found_by="search" if worst is search else "random",
        search=search,
        random=random,
        late_gain=_late_gain(search.best_so_far, search.best_so_far_evaluations),
        tight_final_error=_tight_final_error(problem, p),
        budget=budget,
        t1=float(t1),
        tol=float(tol),
        system=system,
        controller=controller,
        options=options,
    )
