"""Rare failures: the probability that a start drawn from a sampler (uniform on a box, or
Gaussian) ends with a final error `max_j |e_j(t1)|` above a threshold, when that probability
is far too small for a plain study to see.

The estimator is subset simulation (S.-K. Au and J. L. Beck, "Estimation of small failure
probabilities in high dimensions by subset simulation", Probabilistic Engineering Mechanics
16(4), 2001) with adaptive conditional sampling (I. Papaioannou, W. Betz, K. Zwirglmaier and
D. Straub, "MCMC algorithms for subset simulation", Probabilistic Engineering Mechanics 41,
2015). The start is a function of standard normal variables `u` (`x0 = low + Phi(u) (high -
low)` for a box, `x0 = mean + std u` for a Gaussian), so that every level's samples keep the
same prior:

1. `n` independent starts; their final errors.
2. While fewer than a share `p0` of the level's samples end above the threshold: the level
   `b` is the final error that a share `p0` exceeds; those `p0 n` samples seed as many Markov
   chains, each grown to `1 / p0` samples by proposals `rho u + sqrt(1 - rho^2) xi` (they
   keep the normal prior, so a proposal is accepted exactly when it too ends above `b`), the
   proposal's spread adapted towards an acceptance of 0.44. The chains' samples are the next
   level's.
3. The probability is `p0^k` times the share of the last level's samples above the
   threshold.

Why this and not importance sampling: the failure region of a closed loop is found by its
levels, not assumed; nothing about the loop is linearised, and every sample is one exact
rollout with the real controller. Its cost grows with the logarithm of the probability:
about `n (1 - p0)` solves a factor `1 / p0`, against `1 / p` for plain sampling.

The interval: every later sample descends, through its chains, from one sample of the
first level, and those are independent. The error of `log(probability)`, to first order, is
a sum over the levels of each sample's share; gathered by root, the roots' sums are
independent, and the sum of their squares estimates its variance (a cluster-robust
variance: Au and Beck's estimate, which counts the correlation within each level's chains
but not between levels, gives intervals that are too narrow, and more so the deeper the
level; tests/test_rare_event.py measures the coverage on a probability known in closed
form). The interval is log-normal with that spread.

A failed rollout (the solver gave up, or the state left the floats) ends above every
threshold: a start that breaks the solve is a failure of the loop.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from . import _defaults
from ._checks import check_int, check_positive
from ._engine import Engine, fingerprint
from ._options import MONTECARLO_OPTIONS, SolveOptions
from ._settings import Execution
from ._worst_case import _Evaluator, _validated
from .controller import AbstractController
from .samplers import Box, Gaussian
from .systems import AbstractSystem

__all__ = ["Level", "RareEventResult", "rare_event", "subset_simulation"]

_ACCEPTANCE = 0.44  # the adaptive proposal's target: optimal for one-dimensional random walks
_FIRST_SCALE = 0.6  # the proposal spread's first factor on the seeds' spread (Papaioannou et al.)
_Z95 = 1.959963984540054
_FORMAT = 1  # chunk-file version, part of the configuration hash


@dataclasses.dataclass(frozen=True)
class Level:
    """One level of a subset simulation."""

    threshold: float  # the level's final error (the last level's: the threshold asked about)
    fraction: float  # the share of the level's samples above it
    acceptance: float  # the acceptance rate of the chains that drew the level (nan: level 0)
    solves: int  # rollouts spent drawing the level


@dataclasses.dataclass(frozen=True)
class RareEventResult:
    """What `rare_event` found: the probability of ending above `threshold`, its interval,
    what it cost, and the starts seen above it."""

    probability: float
    probability_ci95: tuple[float, float]
    cov: float  # the estimate's coefficient of variation
    solves: int  # every rollout spent (the chains' proposals included)
    threshold: float
    levels: tuple[Level, ...]
    failing_x0: np.ndarray  # the last level's starts that end above the threshold, distinct
    failing_final_error: np.ndarray  # their final errors (inf: the rollout failed)
    largest: float  # the largest final error of any rollout (where unreached levels pile up: the box's worst)
    # Every level's samples, level after level (a chain's start is its level's sample too):
    # their starts, final errors (inf: the rollout failed) and level (0: the uniform draws).
    samples_x0: np.ndarray
    samples_final_error: np.ndarray
    samples_level: np.ndarray
    state_names: tuple[str, ...]
    reached: bool  # False when the levels stopped climbing before the threshold (see `rare_event`)
    n: int
    p0: float
    t1: float
    computed: int  # rollouts this call solved (the rest were loaded from `execution.out`)
    devices: int

    @property
    def plain_solves(self) -> float:
        """The starts plain sampling would need for an interval as narrow, relative to its
        estimate, as this one (its coefficient of variation `sqrt((1 - p) / (n p))`)."""
        if not self.probability > 0:
            return math.inf
        return (1 - self.probability) / (self.probability * self.cov**2)


def _ranked(values: np.ndarray) -> np.ndarray:
    """Final errors with a failed rollout (nan) above every threshold."""
    return np.where(np.isnan(values), np.inf, values)


class _Chains:
    """Markov chains of conditional samples, each step one batch of rollouts: every chain
    proposes `rho u + sqrt(1 - rho^2) xi` and keeps it when it ends above `level`. The
    proposal's spread adapts, across levels, towards the target acceptance."""

    def __init__(self, evaluate, rng):
        self.evaluate, self.rng, self.scale = evaluate, rng, _FIRST_SCALE

    def grow(self, state, values, level: float, steps: int):
        """`steps` samples of each chain after its start `state`: `(samples, values,
        accepted)`, samples of shape `(chains, steps, size)`."""
        spread = np.minimum(1.0, np.std(state, axis=0)) if len(state) > 1 else np.ones(state.shape[1])
        chain, chain_values, accepted = [], [], 0
        for step in range(1, steps + 1):
            sigma = np.minimum(1.0, self.scale * spread)
            proposal = np.sqrt(1 - sigma**2) * state + sigma * self.rng.standard_normal(state.shape)
            proposal_values = _ranked(self.evaluate(proposal))
            keep = proposal_values > level
            state = np.where(keep[:, None], proposal, state)
            values = np.where(keep, proposal_values, values)
            chain.append(state)
            chain_values.append(values)
            accepted += int(np.sum(keep))
            self.scale *= math.exp((np.mean(keep) - _ACCEPTANCE) / math.sqrt(step))
        return np.stack(chain, axis=1), np.stack(chain_values, axis=1), accepted


def _level(values: np.ndarray, level: float, acceptance: float, solves: int) -> Level:
    return Level(float(level), float(np.mean(values > level)), acceptance, solves)


def _influence(total: np.ndarray, roots: np.ndarray, above: np.ndarray) -> None:
    """Add each sample's share of the error of `log(fraction)` to its root's."""
    fraction = np.mean(above)
    if fraction > 0:
        np.add.at(total, roots, (above - fraction) / (len(above) * fraction))


def subset_simulation(evaluate, size: int, threshold: float, *, rng, n: int, p0: float, max_levels: int):
    """Subset simulation of `P(evaluate(u) > threshold)` for `u` standard normal in `size`
    dimensions (the module docstring). `evaluate` takes a `(count, size)` array and returns
    `count` values (nan counts above every threshold); `rng` a `numpy.random.Generator`.

    Returns `(probability, cov, levels, drawn, reached)`: every level's samples and values in
    order (`drawn`, a list of pairs; the last is the last level's), and whether the levels
    reached the threshold (False when they stopped climbing, or `max_levels` ran out, first)."""
    seeds = round(p0 * n)
    length = n // seeds
    chains = _Chains(evaluate, rng)
    u = rng.standard_normal((n, size))
    values = _ranked(evaluate(u))
    drawn = [(u, values)]
    # Each sample's root: the first level's sample its chains descend from.
    roots, influence = np.arange(n), np.zeros(n)
    levels, conditioned, acceptance, solves = [], -math.inf, math.nan, n
    for k in range(max_levels + 1):
        order = np.argsort(-values, kind="stable")
        level = 0.5 * (values[order[seeds - 1]] + values[order[seeds]])
        reached = not level < threshold
        if reached or k == max_levels or (levels and not level > conditioned):
            break
        levels.append(_level(values, level, acceptance, solves))
        _influence(influence, roots, values > level)
        # The next level: a chain from each of the `seeds` samples above `level`.
        start, start_values = u[order[:seeds]], values[order[:seeds]]
        roots = np.repeat(roots[order[:seeds]], length)
        samples, sample_values, accepted = chains.grow(start, start_values, level, length - 1)
        solves = seeds * (length - 1)
        acceptance = accepted / solves if solves else math.nan
        # Chain-major: row `c * length + t` is chain `c`'s sample `t`, its start first.
        u = np.concatenate([start[:, None], samples], axis=1).reshape(n, size)
        values = np.concatenate([start_values[:, None], sample_values], axis=1).reshape(n)
        drawn.append((u, values))
        conditioned = level
    levels.append(_level(values, threshold, acceptance, solves))
    _influence(influence, roots, values > threshold)
    probability = math.prod(level.fraction for level in levels)
    # The spread of log(probability): the first level's samples are independent, and every
    # later sample descends from one of them, so the estimate's error is a sum over those
    # roots of what their descendants contributed, at every level.
    cov = math.sqrt(math.expm1(np.sum(influence**2))) if probability > 0 else math.inf
    return probability, cov, tuple(levels), drawn, reached


def _interval(probability: float, cov: float, levels: tuple[Level, ...], n: int) -> tuple[float, float]:
    """The log-normal 95 % interval of an estimate with coefficient of variation `cov`; with
    no sample above the threshold, from 0 to the probability that `n` samples of the last
    level all miss a share that large (one-sided 97.5 %)."""
    if probability == 0:
        reach = math.prod(level.fraction for level in levels[:-1])
        return 0.0, reach * (1 - 0.025 ** (1 / n))
    sigma = math.sqrt(math.log1p(cov**2))
    return probability * math.exp(-_Z95 * sigma), probability * math.exp(_Z95 * sigma)


def _uniform(u: np.ndarray) -> np.ndarray:
    """`Phi(u)`, the standard normal's distribution function, in float64."""
    return 0.5 * np.vectorize(math.erfc, otypes=[float])(-u / math.sqrt(2))


def _coordinates(sampler, system):
    """The box the search problem decodes its `[0, 1]` coordinates into, and the map from
    `u` to those coordinates: `Phi(u)` on a box; on a Gaussian the box `mean -+ std`, which
    `(1 + u) / 2` maps to `mean + std u` (outside `[0, 1]` where `|u| > 1`, as it should)."""
    if isinstance(sampler, Gaussian):
        sampler.check(system)
        mean = np.asarray(sampler.mean, dtype=float)
        std = np.broadcast_to(np.asarray(sampler.std, dtype=float), mean.shape)
        return (mean - std, mean + std), lambda u: (1 + u) / 2
    if sampler is None or isinstance(sampler, Box | tuple | list):
        return sampler, _uniform
    raise TypeError(f"sampler must be a fatjax.Box, a pair (low, high) or a fatjax.Gaussian, got {sampler!r}")


def rare_event(
    system: AbstractSystem,
    controller: AbstractController,
    threshold,
    *,
    key,
    n: int = _defaults.RARE_EVENT_N,
    p0: float = _defaults.RARE_EVENT_P0,
    max_levels: int = _defaults.RARE_EVENT_MAX_LEVELS,
    t1=_defaults.T1,
    sampler=None,
    options: SolveOptions | None = None,
    execution: Execution | None = None,
) -> RareEventResult:
    """The probability that a start drawn from `sampler` ends with a final error
    `max_j |e_j(t1)|` above `threshold` (a failed rollout counts as above), by subset
    simulation (see the module docstring for the method and its interval).

    - `sampler`: a `fatjax.Box` or `(low, high)` (uniform; default the plant's default box)
      or a `fatjax.Gaussian`.

    - `threshold`: the final error, in the states' units; a study's failure is `tol`.
    - `n` samples a level; a share `p0` of them seeds the next level's chains (`n p0` must
      be a whole number that divides `n`). A level costs about `n (1 - p0)` rollouts and
      brings the probability down by `p0`; the interval narrows like `1 / sqrt(n)`.
    - `max_levels`: at most this many levels (probabilities down to about `p0^max_levels`).
      Where the levels stop climbing before the threshold (no start in the box reaches
      it) or run out, `result.reached` is False and the estimate is the share of the last
      level above the threshold, possibly 0 with an upper bound.
    - `options`, `execution`: as for `fatjax.worst_case`; every batch of rollouts is a stage
      of a study on the engine, so `Execution(out=DIR)` keeps them and a run started again
      resumes. None of it changes the answer.

    Returns a `fatjax.RareEventResult` (`probability`, `probability_ci95`, `solves`,
    `levels`, `failing_x0`, every level's samples: `fatjax.export.table(result)`, ...).
    Raises `TypeError`/`ValueError` naming the argument, before anything compiles.

    ```python
    setup = fatjax.paper.unicycle()
    rare = fatjax.rare_event(setup.system, setup.controller, 3.0, key=jax.random.key(0), n=40, max_levels=2, t1=2.0)
    assert rare.probability_ci95[0] <= rare.probability <= rare.probability_ci95[1]
    ```
    """
    options = MONTECARLO_OPTIONS if options is None else options
    execution = Execution(progress=False) if execution is None else execution
    if not isinstance(execution, Execution):
        raise TypeError(f"execution must be a fatjax.Execution, got {execution!r}")
    check_positive("threshold", threshold)
    if np.ndim(threshold) != 0:
        raise ValueError(f"threshold must be a scalar, got shape {np.shape(threshold)}")
    check_int("n", n, minimum=2)
    check_positive("p0", p0)
    seeds = round(p0 * n) if p0 < 1 else 0
    if not (p0 < 1 and seeds >= 1 and abs(seeds - p0 * n) < 1e-9 and n % seeds == 0):
        raise ValueError(f"p0 * n must be a whole number of seeds that divides n, with p0 < 1: got p0 {p0}, n {n}")
    check_int("max_levels", max_levels, minimum=0)
    box, to_unit = _coordinates(sampler, system)
    problem, key = _validated(system, controller, key, t1, box, None, threshold, False, options)
    devices = len(jax.local_devices() if execution.devices is None else execution.devices)
    config = {
        "format": _FORMAT,
        "method": "subset simulation",
        "sampler": "gaussian" if isinstance(sampler, Gaussian) else "box",
        "threshold": float(threshold),
        "n": n,
        "p0": float(p0),
        "max_levels": max_levels,
        "t1": float(t1),
        **options.describe(),
        "state_names": list(system.state_names),
        "problem": fingerprint(problem),
        "key": fingerprint(key),
    }
    per_device = execution.chunk_size or -(-seeds // devices)
    engine = Engine(n, config=config, execution=execution, per_device=per_device, label="rare-event")
    evaluator = _Evaluator(engine, problem, key)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())

    def evaluate(u):
        values, _ = evaluator(to_unit(u))
        return values

    probability, cov, levels, drawn, reached = subset_simulation(
        evaluate, problem.size, float(threshold), rng=rng, n=n, p0=p0, max_levels=max_levels
    )
    low, high = np.asarray(problem.low), np.asarray(problem.high)
    u, values = drawn[-1]
    failing = values > threshold
    x0s, first = np.unique(low + to_unit(u[failing]) * (high - low), axis=0, return_index=True)
    return RareEventResult(
        probability=probability,
        probability_ci95=_interval(probability, cov, levels, n),
        cov=cov,
        solves=evaluator.evaluations,
        threshold=float(threshold),
        levels=levels,
        failing_x0=x0s,
        failing_final_error=values[failing][first],
        largest=float(np.max(values)),
        samples_x0=np.concatenate([low + to_unit(level_u) * (high - low) for level_u, _ in drawn]),
        samples_final_error=np.concatenate([level_values for _, level_values in drawn]),
        samples_level=np.repeat(np.arange(len(drawn)), n),
        state_names=tuple(system.state_names),
        reached=reached,
        n=n,
        p0=float(p0),
        t1=float(t1),
        computed=evaluator.computed,
        devices=len(engine.devices),
    )
