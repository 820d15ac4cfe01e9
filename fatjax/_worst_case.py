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
   halved `BISECTIONS` times (`fatjax._worst_case_search`), keeping the finite end; the compass then starts there with
   `h` twice the bracket. Why: on a loop that diverges from part of the box, the largest
   errors a solve still reaches at `t1` are its members that have only just begun to
   diverge, and they lie next to the failed region, in thin slivers that neither random
   draws nor a compass search from the bulk find (the unicycle with a trailer's largest
   errors lie there: the worst-case guide's table of every plant). The
   compass steps pay for them; a loop without failures has no boundary searches.

Why derivative-free: the closed loops of the zoo differ in kind. Where the final error is a
smooth function of the start (the paper's unicycle), a compass search climbs to the worst
corner as precisely as gradient ascent, with forward solves only. Where the loop
diverges (the car and the chained form with `K = I`), the final error at `t1` depends on
the start chaotically: changing `x0` by `1e-9`, or the solver's tolerance, moves it by a
factor of several. A gradient there is the derivative of numerical noise, and ascent on it
climbs no better than random sampling; local polling of the worst points found still finds
larger values than random draws, because large errors cluster in regions of the box.

Budget: a *rollout* is one closed-loop solve of one member. With `S = starts`, `k`
search variables and `n` steps, the refinement polls `S * 2k` points a step and the
exploration takes the rest: `budget = exploration + n * S * 2k`, with at least `S`
explored points. By default `n` is about 10 and the exploration about a quarter. With
`F` boundary searches (at most `S`), `budget >= exploration + F * BISECTIONS +
n * (S + F) * 2k`: `n` shrinks to fit (or, when `steps` is given, `F` does).

For comparison, `budget` uniform draws from the same stream are evaluated too (the
exploration is their first part, reused, not solved again): the best of random sampling
with the same number of rollouts. The result is the worst of both, and says which found it.

Where it runs: every batch of rollouts (the exploration, each bisection, each compass step,
the random comparison's draws) is one stage of a study on the study engine
(`fatjax._engine`): fixed-shape chunks over every device, and with `Execution(out=DIR)`
each finished chunk kept in the study folder under the search's configuration hash. The
search is deterministic given that configuration, so a search run again on its folder
meets the same batches in the same order, loads the ones it finished and computes only the
rest: an interrupted search resumes and gives the answer it would have given. Each
rollout's numbers do not depend on the chunking or the device count, and so neither does
the answer.

How good the answer is: the best so far after each step (`search.best_so_far`), the gain
of the last quarter of the search (`late_gain`: above 0, more budget was still helping),
and the worst start solved again at a 100 times tighter tolerance
(`tight_final_error`): where that differs by more than 1 % (`sensitive`), the final error
is not determined by the closed loop at the solver's tolerance, and the number is a sample
of a chaotic or diverging loop rather than a bound.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _defaults, _worst_case_search
from ._checks import as_key, check_finite, check_int, check_nonnegative, check_positive
from ._engine import Engine, Study, fingerprint
from ._options import MONTECARLO_OPTIONS, SolveOptions
from ._settings import Execution
from ._simulate import Rollout, simulate
from ._worst_case_search import Sample, SearchTrace, plan
from .controller import AbstractController
from .disturbances import with_bias
from .samplers import Box, default_box
from .systems import AbstractSystem

__all__ = ["Sample", "SearchTrace", "WorstCaseResult", "plan", "worst_case"]

_SENSITIVE = 1e-2  # relative change under a tighter tolerance that marks a sensitive answer
_TIGHTER = 100.0  # how much tighter the confirming solve's tolerances are
_FORMAT = 1  # chunk-file version, part of the configuration hash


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
        """`(e(t1), ok)` of the member at `p`: its final error vector and whether its
        rollout was successful (`Rollout.successful`: a non-finite state is a failure
        too); a failed member's error is zeros."""
        x0, bias = self.decode(p)
        rollout = _rollout(self.system, self.controller, x0, bias, self.t1, 2, self.options)
        ok = rollout.successful
        error = self.system.error(rollout.final_state)
        return jnp.where(ok, error, jnp.zeros_like(error)), ok


def _evaluated(problem: _Problem, params):
    """Final errors `max_j |e_j(t1)|` (nan where the rollout failed) and error vectors of
    the members at `params`."""
    errors, ok = jax.vmap(problem.final)(params)
    return jnp.where(ok, jnp.max(jnp.abs(errors), axis=1), jnp.nan), errors


_exact = eqx.filter_jit(_evaluated)  # one solve apart from the search (`tight_final_error`)


class _Batch(eqx.Module):
    """One batch of the search as a study on the engine: member `i` is row `i` of `points`
    (fixed in shape, so that every batch runs the one compiled chunk program)."""

    problem: _Problem
    points: Any


def _members(batch: _Batch, key, indices):
    """One device's share of a chunk: the exact rollouts of its members' points."""
    values, errors = _evaluated(batch.problem, batch.points[indices])
    return {"value": values, "error": errors}


class _Evaluator:
    """Exact rollouts of batches of points, each batch one stage of the search's study on
    the engine (the module docstring, "Where it runs"). Counts what it evaluated, what
    failed, and what it computed itself (the rest came from the study folder)."""

    def __init__(self, engine: Engine, problem: _Problem, key):
        self.engine, self.problem, self.key = engine, problem, key
        self.batches = self.evaluations = self.failed = self.computed = 0

    def __call__(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        count, size = params.shape
        points = np.zeros((self.engine.n, size), np.dtype(self.problem.low.dtype))
        points[:count] = params
        study = Study(
            _members,
            _Batch(self.problem, jnp.asarray(points)),
            self.key,
            split_by_device=not self.problem.options.implicit,
        )
        records = self.engine.records(study)
        records.done[count:] = True  # rows past the batch's points are not members of it
        stage = f"batch{self.batches:04d}"  # the search meets its batches in one order
        self.batches += 1
        self.engine.load(stage, study, records)
        computed, _ = self.engine.run(stage, study, records)
        values, errors = records.members["value"][:count], records.members["error"][:count]
        self.evaluations += count
        self.failed += int(np.sum(np.isnan(values)))
        self.computed += computed
        return values, errors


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
    computed: int  # rollouts of the search this call solved (the rest were loaded from `execution.out`)
    devices: int  # the devices they were solved on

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
    execution: Execution | None = None,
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
    - `execution`: `fatjax.Execution(chunk_size=None, devices=None, out=None,
      progress=False)`: rollouts per device per compiled step (None: one compass step's
      polls shared over the devices), the devices, a study folder each batch's chunks are
      written to and an interrupted search resumed from, a progress bar per batch. None
      of it changes the answer.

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
    execution = Execution(progress=False) if execution is None else execution
    if not isinstance(execution, Execution):
        raise TypeError(f"execution must be a fatjax.Execution, got {execution!r}")
    problem, key = _validated(system, controller, key, t1, box, disturbance_bound, tol, compare_random, options)
    fixed_steps = steps is not None
    starts, steps, exploration = plan(budget, problem.size, starts, steps)
    draws = budget if compare_random else exploration
    dtype = problem.low.dtype
    stream = np.asarray(
        jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(key, i), (problem.size,), dtype))(jnp.arange(draws))
    )
    devices = len(jax.local_devices() if execution.devices is None else execution.devices)
    # A chunk is about one compass step's polls (of the `starts` searches), over the devices.
    per_device = execution.chunk_size or -(-2 * problem.size * starts // devices)
    config = {
        "format": _FORMAT,
        "budget": budget,
        "starts": starts,
        "steps": steps,
        "fixed_steps": fixed_steps,
        "compare_random": compare_random,
        "t1": float(t1),
        **options.describe(),
        "dtype": str(np.dtype(dtype)),
        "state_names": list(system.state_names),
        "problem": fingerprint(problem),
        "key": fingerprint(key),
    }
    engine = Engine(budget, config=config, execution=execution, per_device=per_device, label="worst-case")
    evaluate = _Evaluator(engine, problem, key)

    search, points, values, explored = _worst_case_search.search(
        problem, evaluate, stream[:exploration], budget, starts, steps, fixed_steps
    )
    random, worst, p = None, search, points[int(np.argmax(values))]
    if compare_random:
        random, drawn = _worst_case_search.random_sampling(problem, evaluate, stream, explored)
        if _worst_case_search.ranked(random.final_error) > _worst_case_search.ranked(search.final_error):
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
        late_gain=_worst_case_search.late_gain(search.best_so_far, search.best_so_far_evaluations),
        tight_final_error=_tight_final_error(problem, p),
        budget=budget,
        t1=float(t1),
        tol=float(tol),
        system=system,
        controller=controller,
        options=options,
        computed=evaluate.computed,
        devices=len(engine.devices),
    )
