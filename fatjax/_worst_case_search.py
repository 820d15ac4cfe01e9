"""The worst-case search's method, on host: its plan for a budget, the exploration and
compass (pattern) search, the starts on the boundary of the failed region, and the random
comparison, with each method's trace (`fatjax._worst_case`'s docstring says why each step
is there). Plain numpy, in box coordinates scaled to `[0, 1]`: every batch of points goes
to `evaluate(points) -> (final errors, error vectors)` (nan where the rollout failed),
whose calls are the search's only rollouts; `problem.decode(p) -> (x0, bias)` maps a point
back to the box.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_int

__all__ = ["Sample", "SearchTrace", "late_gain", "plan", "random_sampling", "ranked", "search"]

INITIAL_STEP = 0.1  # of the box's width, in every search variable
TARGET_STEPS = 10  # compass steps per start the default `starts` aims at
BISECTIONS = 6  # halvings of a failed-to-finite segment: the boundary to 1/64 of it
MIN_STEP = 1e-3  # the smallest initial compass step of a boundary search


def plan(budget: int, size: int, starts: int | None = None, steps: int | None = None) -> tuple[int, int, int]:
    """`(starts, steps, exploration)` for a budget of rollouts and `size` search variables
    (see the module docstring), or `ValueError` naming what does not fit."""
    check_int("budget", budget, minimum=2)
    polls = 2 * size
    refine = budget - budget // 4
    if starts is None:
        starts = max(1, refine // (polls * TARGET_STEPS))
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


def compass(evaluate, points, values, errors, step, steps: int):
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


def ranked(values):
    """Final errors with failed rollouts (nan) ranked below every finite one."""
    return np.where(np.isnan(values), -np.inf, values)


def boundary_points(evaluate, explore, explored, errors, count: int):
    """Up to `count` points on the finite side of the failed region's boundary, with their
    values, error vectors and initial compass steps (module docstring, step 3)."""
    failed, finite = np.flatnonzero(np.isnan(explored)), np.flatnonzero(~np.isnan(explored))
    worst = explore[finite[np.argmax(explored[finite])]]
    chosen = failed[np.argsort(np.sum((explore[failed] - worst) ** 2, axis=1), kind="stable")[:count]]
    inside = explore[chosen]
    distances = np.sum((explore[finite][None] - inside[:, None]) ** 2, axis=-1)
    nearest = finite[np.argmin(distances, axis=1)]
    outside, values, vectors = explore[nearest], explored[nearest], errors[nearest]
    for _ in range(BISECTIONS):
        middle = (inside + outside) / 2
        value, vector = evaluate(middle)
        ok = ~np.isnan(value)
        outside = np.where(ok[:, None], middle, outside)
        values, vectors = np.where(ok, value, values), np.where(ok[:, None], vector, vectors)
        inside = np.where(ok[:, None], inside, middle)
    step = np.maximum(2 * np.max(np.abs(inside - outside), axis=1), MIN_STEP)
    return outside, values, vectors, step


def boundary_budget(explored, budget: int, starts: int, steps: int, fixed_steps: bool, size: int):
    """`(boundary searches, compass steps)` the budget leaves after exploring `explored`."""
    polls = 2 * size
    count = min(int(np.sum(np.isnan(explored))), starts) if np.any(~np.isnan(explored)) else 0
    while count:
        left = budget - explored.size - count * BISECTIONS
        if fixed_steps and left >= steps * polls * (starts + count):
            return count, steps
        if not fixed_steps and left // (polls * (starts + count)) >= 1:
            return count, left // (polls * (starts + count))
        count -= 1
    return 0, steps


def late_gain(curve: np.ndarray, evaluations: np.ndarray) -> float:
    """The relative gain of the best so far over the last quarter of the rollouts."""
    earlier = curve[evaluations <= 0.75 * evaluations[-1]]
    before = earlier[-1] if earlier.size else curve[0]
    if not (np.isfinite(before) and before > 0 and np.isfinite(curve[-1])):
        return float("nan")
    return float(curve[-1] / before - 1)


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
    boundary_starts: int  # local searches from the failed region's boundary (`fatjax._worst_case`)
    steps: int  # compass steps per start
    exploration: int  # uniform draws explored first (the random comparison's first members)
    candidates: np.ndarray  # (starts + boundary_starts, m): each local search's final point (initial states)
    candidate_errors: np.ndarray  # (starts + boundary_starts,): their exact final errors (nan: failed)


def _worst(problem, params, values, errors) -> dict:
    """The fields of a `Sample` for the worst of `params` (their `values` and `errors`)."""
    best = int(np.argmax(values))
    x0, bias = (None if v is None else np.asarray(v) for v in problem.decode(jnp.asarray(params[best])))
    final = float(values[best]) if np.isfinite(values[best]) else float("nan")
    return dict(x0=x0, bias=bias, final_error=final, final_abs_error=np.abs(errors[best]))


def search(problem, evaluate, explore, budget: int, starts: int, steps: int, fixed_steps: bool):
    """Evaluate the uniform points `explore`, then compass search from the `starts` worst:
    the trace, the searched points and their final errors, and what exploring evaluated
    (values and error vectors; the random comparison reuses them)."""
    began = time.perf_counter()
    explored, explored_errors = evaluate(explore)
    scores = ranked(explored)
    top = np.argsort(-scores, kind="stable")[:starts]
    points, values, errors = explore[top], scores[top], explored_errors[top]
    step = np.full(starts, INITIAL_STEP)
    boundary, steps = boundary_budget(explored, budget, starts, steps, fixed_steps, problem.size)
    best, counts = [np.max(scores)], [len(explore)]
    if boundary:
        found = boundary_points(evaluate, explore, explored, explored_errors, boundary)
        points, values, errors, step = (np.concatenate([a, b]) for a, b in zip((points, values, errors, step), found))
        best, counts = best + [max(best[0], np.max(found[1]))], counts + [evaluate.evaluations]
    points, values, errors, history = compass(evaluate, points, values, errors, step, steps)
    polls = 2 * problem.size * (starts + boundary)
    trace = SearchTrace(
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
    return trace, points, values, (explored, explored_errors)


def random_sampling(problem, evaluate, stream, explored):
    """The random comparison over the uniform `stream`, whose first part exploring has
    evaluated (`explored`: values, error vectors): its trace and its worst point."""
    began, failed = time.perf_counter(), evaluate.failed
    explored_values, explored_errors = explored
    drawn, drawn_errors = evaluate(stream[len(explored_values) :])
    scores = ranked(np.concatenate([explored_values, drawn]))
    sample = Sample(
        **_worst(problem, stream, scores, np.concatenate([explored_errors, drawn_errors])),
        evaluations=len(stream),
        failed=int(np.sum(np.isnan(explored_values))) + evaluate.failed - failed,
        best_so_far=np.maximum.accumulate(scores),
        best_so_far_evaluations=np.arange(1, len(stream) + 1),
        seconds=time.perf_counter() - began,
    )
    return sample, stream[int(np.argmax(scores))]
