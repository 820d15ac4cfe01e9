"""Monte-Carlo stability studies: the closed loop (eqs. 1, 11, 18) from many sampled
initial states, plants and disturbances.

A study is a member function on the study engine (`fatjax._engine`: chunks, devices,
processes, the study folder, resume): member `i` draws its initial state and plant from
`fold_in(key, i)`, is simulated, and is reduced on device to a few numbers (final state,
result code, steps, settling time, peaks, and whether it is within `tol` at each save
time); no trajectory leaves the device. Statistics (`fatjax.statistics`) are computed on
host from those records, so any prefix of the members has its exact statistics: a
sequential study (`until_ci`) is the fixed-size study of the size it stopped at.

A failed member (`RESULTS` not successful: the solver failed, or a state went
non-finite) is counted and listed and kept out of every statistic; `retry=` re-runs
only those with other solve options.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _defaults, statistics
from ._checks import as_key, check_int, check_positive
from ._engine import Engine, Study, chunk_length, fingerprint
from ._montecarlo_result import MonteCarloResult
from ._options import MONTECARLO_OPTIONS, SolveOptions
from ._results import is_successful
from ._settings import AbstractSolving, AbstractStoppingRule, Execution, FixedSize, Independent, Lockstep, UntilInterval
from .controller import AbstractController
from .noise import ProcessNoise
from .noise import checked as noise_checked
from .samplers import AbstractPerturbation, AbstractSampler, Box, member_keys, noise_key
from .systems import AbstractSystem

__all__ = ["MEMBER_FIELDS", "MonteCarloResult", "montecarlo"]

# What is kept of each member, in every chunk file and in `MonteCarloResult`.
MEMBER_FIELDS = ("x0", "final_state", "result", "num_steps", "settling_time", "peak_input", "peak_dhat")
_FORMAT = 3  # chunk-file version, part of the configuration hash (3: typed results, per-member curves)


class _Problem(eqx.Module):
    """Everything one member's rollout depends on, apart from its key and index."""

    system: AbstractSystem
    controller: AbstractController
    sampler: AbstractSampler
    perturbations: tuple
    t1: Any
    ts: Any
    tol: Any
    options: SolveOptions
    # How its members are solved (without the study's `retry`, which is the retry's problem).
    solving: AbstractSolving = eqx.field(static=True)
    noise: ProcessNoise | None = None


def _draw(problem: _Problem, key, index):
    """Member `index`'s initial state and (perturbed) plant, from its own key."""
    x_key, plant_key = member_keys(key, index)
    x0 = problem.sampler(x_key, index)
    system = problem.system
    for number, perturbation in enumerate(problem.perturbations):
        system = perturbation(jax.random.fold_in(plant_key, number), system)
    return x0, system


def _drawn_parameters(problem: _Problem, key, index) -> list[dict]:
    """What each perturbation of member `index` drew (`parameters`), by `_draw`'s keys."""
    _, plant_key = member_keys(key, index)
    system, drawn = problem.system, []
    for number, perturbation in enumerate(problem.perturbations):
        perturbation_key = jax.random.fold_in(plant_key, number)
        drawn.append(perturbation.parameters(perturbation_key, system))
        system = perturbation(perturbation_key, system)
    return drawn


def _perturbation_columns(problem: _Problem, key, n: int) -> dict[str, np.ndarray]:
    """`{column: (n,) values}`: every member's perturbation parameters, one column per
    number (`bias_x`, `scale_radius`, ...; a name two perturbations share is numbered:
    `bias1_x`, `bias2_x`). Empty without perturbations."""
    if not problem.perturbations:
        return {}
    draw = eqx.filter_jit(eqx.filter_vmap(_drawn_parameters, in_axes=(None, None, 0)))
    drawn = jax.device_get(draw(problem, key, jnp.arange(n, dtype=jnp.result_type(int))))
    names = [name for parameters in drawn for name in parameters]
    seen: dict[str, int] = {}
    columns = {}
    for perturbation, parameters in zip(problem.perturbations, drawn, strict=True):
        for name, values in parameters.items():
            scalar = np.ndim(values) == 1  # one number per member
            values = np.asarray(values).reshape(n, -1)
            if names.count(name) > 1:
                seen[name] = seen.get(name, 0) + 1
                name = f"{name}{seen[name]}"
            if scalar:
                parts = [""]
            elif perturbation.per_state and values.shape[1] == len(problem.system.state_names):
                parts = [f"_{state}" for state in problem.system.state_names]
            else:
                parts = [f"_{j}" for j in range(values.shape[1])]
            columns |= {f"{name}{part}": values[:, j] for j, part in enumerate(parts)}
    return columns


def _reduce(problem: _Problem, x0, rollout):
    """One member's trajectory reduced to the kept numbers."""
    xs = rollout.xs
    peak_dhat = functools.reduce(
        # Stateless controllers (the baselines) carry an empty state: nothing to take a peak of.
        jnp.maximum,
        [jnp.max(jnp.abs(leaf)) for leaf in jax.tree_util.tree_leaves(rollout.dhat) if leaf.size],
        jnp.zeros((), xs.dtype),
    )
    inside = (jnp.max(jnp.abs(problem.system.error(xs)), axis=-1) < problem.tol) & rollout.successful
    # `held[k]`: inside at every save time from k to the end; settled from the first such k.
    held = jax.lax.cummin(inside.astype(jnp.int32), axis=0, reverse=True) == 1
    return dict(
        x0=x0,
        final_state=xs[-1],
        result=rollout.result._value,
        num_steps=rollout.num_steps,
        settling_time=jnp.where(held[-1], problem.ts[jnp.argmax(held)], jnp.inf),
        peak_input=jnp.max(jnp.abs(rollout.us)),
        peak_dhat=peak_dhat,
        within_tol=inside,
    )


def _members(problem: _Problem, key, indices):
    """One device's share of a chunk: its members drawn, solved as `problem.solving`
    says, and reduced."""

    def draw(index):
        x0, system = _draw(problem, key, index)
        return x0, system, None if problem.noise is None else noise_key(key, index)

    return problem.solving.solve_share(
        draw,
        functools.partial(_reduce, problem),
        problem.controller,
        indices,
        t1=problem.t1,
        ts=problem.ts,
        options=problem.options,
        noise=problem.noise,
    )


@dataclasses.dataclass(frozen=True)
class _SolveAlone:
    """A chunk whose members share a solve (lockstep): if one failed, the chunk is solved
    again the way its solving strategy falls back to (`study`: one by one, so that each
    failure is its own)."""

    study: Study

    def needed(self, arrays: dict) -> bool:
        return bool(not np.all(is_successful(arrays["result"])))


def _checked(system, controller, sampler, n, perturbations, options, solving, stop, execution, noise):
    """The eager checks; returns `(sampler, n, perturbations, options, solving, stop, execution)`
    with the defaults filled in."""
    if not isinstance(system, AbstractSystem):
        raise TypeError(f"system must be a fatjax system (e.g. fatjax.Unicycle()), got {system!r}")
    if not isinstance(controller, AbstractController):
        raise TypeError(f"controller must be a fatjax controller (e.g. fatjax.FATController()), got {controller!r}")
    controller.check(system)
    sampler = Box.default(system) if sampler is None else sampler
    if not isinstance(sampler, AbstractSampler):
        raise TypeError(f"sampler must be a fatjax sampler (Box, Gaussian, Grid, InitialStates), got {sampler!r}")
    sampler.check(system)
    perturbations = tuple(perturbations)
    for perturbation in perturbations:
        if not isinstance(perturbation, AbstractPerturbation):
            raise TypeError(f"perturbations must be fatjax perturbations (RandomBias, ...), got {perturbation!r}")
        perturbation.check(system)
    if n is None:
        if sampler.size is None:
            raise ValueError(f"n (the number of members) is needed for a {type(sampler).__name__} sampler")
        n = sampler.size
    check_int("n", n, minimum=1)
    if sampler.size is not None and n > sampler.size:
        raise ValueError(f"n = {n} exceeds the {sampler.size} members {type(sampler).__name__} has")
    if options is not None and not isinstance(options, SolveOptions):
        raise TypeError(f"options must be a fatjax.SolveOptions, got {options!r}")
    for name, value, kind, example in (
        ("solving", solving, AbstractSolving, "fatjax.Lockstep() or fatjax.Independent()"),
        ("stop", stop, AbstractStoppingRule, "fatjax.FixedSize() or fatjax.UntilInterval(0.01)"),
        ("execution", execution, Execution, "fatjax.Execution(chunk_size=..., out=...)"),
    ):
        if value is not None and not isinstance(value, kind):
            raise TypeError(f"{name} must be {example}, got {value!r}")
    noise_checked(noise, system)
    if noise is not None:
        solving = Independent() if solving is None else solving.with_noise()
    return (
        sampler,
        n,
        perturbations,
        MONTECARLO_OPTIONS if options is None else options,
        Lockstep() if solving is None else solving,
        FixedSize() if stop is None else stop,
        Execution() if execution is None else execution,
    )


def montecarlo(
    system: AbstractSystem,
    controller: AbstractController,
    sampler: AbstractSampler | None = None,
    n: int | None = None,
    *,
    key,
    t1,
    tol: float = _defaults.TOL,
    n_points: int = _defaults.N_POINTS,
    perturbations=(),
    options: SolveOptions | None = None,
    solving: AbstractSolving | None = None,
    stop: AbstractStoppingRule | None = None,
    execution: Execution | None = None,
    noise: ProcessNoise | None = None,
) -> MonteCarloResult:
    """Simulate the closed loop of `system` under `controller` for `n` members.

    - `sampler` gives each member's `x0` (default `Box.default(system)`: uniform on the
      plant's default box); `n` defaults to the sampler's size (a `Grid`'s cells, the rows
      of `InitialStates`). `perturbations` (`RandomBias`, `RandomSinusoid`,
      `ScaleParameter`, ...) change each member's plant.
    - `key` is the study's root key; member `i` uses `fold_in(key, i)`.
    - Trajectories are saved at `n_points` evenly spaced times over `[0, t1]` (the grid of
      the settling time, the peaks and the convergence curve) and reduced on device.
    - `options` (`fatjax.SolveOptions`; default `MONTECARLO_OPTIONS`, `simulate`'s with
      20,000 steps).
    - `solving`: `fatjax.Lockstep()` (the default: each device's share of a chunk solved as
      one ODE, one step size; numbers within the tolerance of one-by-one solves, depending
      on `execution.chunk_size` but not on devices or processes; its throughput against
      one-by-one solves is measured in benchmarks/README.md, section 1) or `fatjax.Independent()` (each member
      alone; bitwise independent of the chunk size). Either takes `retry=SolveOptions(...)`
      to solve the failed members again (e.g. `SolveOptions(diffrax.Kvaerno5(),
      max_steps=200_000)`).
    - `stop`: `fatjax.FixedSize()` (the default: all `n`) or `fatjax.UntilInterval(H)`, a
      sequential study adding members until the converged fraction's 95 % Wilson interval
      has half-width at most `H` (looking after every chunk, `n` being the cap); the result
      holds the members used, and equals the fixed-size study of that size.
    - `execution`: `fatjax.Execution(chunk_size=None, devices=None, out=None,
      progress=True)`: members per device per compiled step (None: 256 on a CPU, 1,024 on
      an accelerator), the devices, a study folder that each chunk is written to and
      resumed from, the progress bar.
    - `noise`: a `fatjax.ProcessNoise(sigma)`: each member's plant is the SDE
      `dx = (G u + xi) dt + sigma dW`, its Brownian path from its own key
      (`fatjax.samplers.noise_key`), so members stay reproducible and independent of the
      chunking. Members are then solved one by one (`Independent()`), with the noise's
      fixed-step method.

    Returns a `fatjax.MonteCarloResult` (per member: `x0`, `final_state`, `converged`,
    `successful`, ...; `converged_fraction` and its `converged_fraction_ci95`;
    `fatjax.statistics.summary(result)` for the statistics). Raises
    `TypeError`/`ValueError` naming the argument, before anything compiles.

    ```python
    setup = fatjax.paper.unicycle()
    result = fatjax.montecarlo(
        setup.system, setup.controller, None, 8, key=jax.random.key(0), t1=setup.t1,
        execution=fatjax.Execution(progress=False),
    )
    low, high = result.converged_fraction_ci95
    assert low <= result.converged_fraction <= high
    ```
    """
    sampler, n, perturbations, options, solving, stop, execution = _checked(
        system, controller, sampler, n, perturbations, options, solving, stop, execution, noise
    )
    check_positive("t1", t1)
    check_positive("tol", tol)
    check_int("n_points", n_points, minimum=2)
    key = as_key(key)
    start = time.perf_counter()
    # Whole SIMD vectors per group, whatever the device count (see fatjax._engine).
    group = chunk_length(min(execution.members_per_device(), n), 1)
    problem = _Problem(
        system=system,
        controller=controller,
        sampler=sampler,
        perturbations=perturbations,
        t1=jnp.asarray(float(t1), jnp.result_type(float)),
        ts=jnp.asarray(np.linspace(0.0, float(t1), n_points), jnp.result_type(float)),
        tol=jnp.asarray(tol, jnp.result_type(float)),
        options=options,
        solving=dataclasses.replace(solving, retry=None),
        noise=noise,
    )
    retry = None
    if solving.retry is not None:  # the failed members are retried one by one, each failure its own
        retry = dataclasses.replace(problem, options=solving.retry, solving=Independent())
    # As given, not as stored in the float type (the configuration hash must not move with it).
    given = {"t1": float(t1), "tol": float(tol), "n_points": n_points}
    config = _config(problem, retry, key, n, group, given)
    engine = Engine(
        n,
        config=config,
        execution=execution,
        # A device's share of a chunk is one group (in lockstep, solved as one).
        per_device=group,
        label="montecarlo",
        lanes=solving.lanes(group),
    )
    members, retried, computed = _run(engine, problem, retry, key, stop, group, given["tol"])
    return _packed(problem, key, members, retried, engine, config, computed, time.perf_counter() - start, stop)


def _config(problem: _Problem, retry: _Problem | None, key, n: int, group: int, given: dict) -> dict:
    """The study's configuration as plain data: its hash names the study folder."""
    return {
        "format": _FORMAT,
        "n": n,
        **given,
        **problem.options.describe(),
        **problem.solving.describe(group),
        "dtype": str(np.dtype(problem.t1.dtype)),
        "retry": None if retry is None else retry.options.describe(),
        # Only when set: a noiseless study's configuration reads as it did.
        **({} if problem.noise is None else {"noise": problem.noise.describe()}),
        "state_names": list(problem.system.state_names),
        "problem": fingerprint((problem, retry)),
        "key": fingerprint(key),
    }


def _study(problem: _Problem, key) -> Study:
    return Study(_members, problem, key, split_by_device=not problem.options.implicit)


def _run(engine: Engine, problem: _Problem, retry: _Problem | None, key, stop, group: int, tol: float):
    """The study's members: `(records of the members used, which were retried, how many
    were computed by this call)`."""
    study = _study(problem, key)
    records = engine.records(study)
    engine.load("chunk", study, records)
    system = problem.system

    def enough(records, m):
        done = records.members
        ok = is_successful(done["result"][:m])
        final = statistics.final_error(done["final_state"][:m][ok], system.state_units)
        return stop.stop(int(np.sum(np.max(final, axis=1) < float(problem.tol))), int(ok.sum()), m)

    alone = problem.solving.fallback()
    fallback = None if alone is None else _SolveAlone(_study(dataclasses.replace(problem, solving=alone), key))
    computed, stopped = engine.run(
        "chunk", study, records, fallback=fallback, stop=None if isinstance(stop, FixedSize) else enough, looks=group
    )
    used = engine.n if stopped is None else stopped
    members = {name: value[:used] for name, value in records.members.items()}
    retried = np.zeros(used, dtype=bool)
    if retry is not None:
        retried = ~is_successful(members["result"])
        # A fresh set of records for the retried members: their new values replace the old ones.
        again = dataclasses.replace(records.copy(), done=np.ones(engine.n, dtype=bool))
        again.done[:used] = ~retried
        study = _study(retry, key)
        engine.load("retry", study, again)
        count, _ = engine.run("retry", study, again, shrink=True)
        computed += count
        members = {name: value[:used] for name, value in again.members.items()}
    return members, retried, computed


def _packed(problem, key, members, retried, engine, config, computed, seconds, stop) -> MonteCarloResult:
    """The members' records as a `MonteCarloResult`."""
    within_tol = members.pop("within_tol")
    system = problem.system
    return MonteCarloResult(
        **members,
        retried=retried,
        ts=np.linspace(0.0, config["t1"], config["n_points"]),
        within_tol_count=np.sum(within_tol & is_successful(members["result"])[:, None], axis=0),
        state_names=tuple(system.state_names),
        state_units=tuple(system.state_units),
        tol=config["tol"],
        t1=config["t1"],
        devices=len(engine.devices),
        chunk_size=engine.chunk,
        seconds=seconds,
        compile_seconds=engine.compile_seconds,
        computed=int(computed),
        config=config,
        config_hash=engine.config_hash,
        until_ci=stop.half_width if isinstance(stop, UntilInterval) else None,
        perturbation=_perturbation_columns(problem, key, members["result"].shape[0]),
    )
