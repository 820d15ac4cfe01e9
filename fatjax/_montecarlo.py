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
from ._engine import LANE_MULTIPLE, Engine, Study, chunk_length, fingerprint
from ._options import MONTECARLO_OPTIONS, SolveOptions
from ._results import RESULTS, result_code
from ._settings import AbstractSolving, AbstractStoppingRule, Execution, FixedSize, Independent, Lockstep, UntilInterval
from ._simulate import MEMBERS, simulate_batch, simulate_member
from .controller import AbstractController
from .noise import ProcessNoise
from .noise import checked as noise_checked
from .samplers import AbstractPerturbation, AbstractSampler, Box, member_keys, noise_key
from .systems import AbstractSystem

__all__ = ["MEMBER_FIELDS", "MonteCarloResult", "montecarlo"]

# What is kept of each member, in every chunk file and in `MonteCarloResult`.
MEMBER_FIELDS = ("x0", "final_state", "result", "num_steps", "settling_time", "peak_input", "peak_dhat")
_FORMAT = 3  # chunk-file version, part of the configuration hash (3: typed results, per-member curves)
_SUCCESS = int(result_code(RESULTS.successful))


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
    lockstep: bool = eqx.field(static=True)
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


def _member(problem: _Problem, key, index):
    """One member on its own: draw, simulate, reduce."""
    x0, system = _draw(problem, key, index)
    rollout = simulate_member(
        system,
        problem.controller,
        x0,
        problem.t1,
        t0=0.0,
        ts=problem.ts,
        n_points=problem.ts.shape[0],
        options=problem.options,
        throw=False,
        noise=problem.noise,
        key=None if problem.noise is None else noise_key(key, index),
        members=MEMBERS,
    )
    return _reduce(problem, x0, rollout)


def _group(problem: _Problem, key, indices):
    """The members `indices` solved together, in lockstep (`simulate_batch`)."""
    x0s, systems = eqx.filter_vmap(_draw, in_axes=(None, None, 0), out_axes=eqx.if_array(0))(problem, key, indices)
    rollouts = simulate_batch(
        systems, problem.controller, x0s, problem.t1, batch_system=True, ts=problem.ts, options=problem.options
    )
    return jax.vmap(_reduce, in_axes=(None, 0, 0))(problem, x0s, rollouts)


def _members(problem: _Problem, key, indices):
    """One device's share of a chunk: each member solved on its own (`vmap`), or, in
    lockstep, the share as one group (the engine makes a share exactly one group)."""
    if problem.lockstep:
        return _group(problem, key, indices)
    return jax.vmap(_member, in_axes=(None, None, 0), axis_name=MEMBERS)(problem, key, indices)


@dataclasses.dataclass(frozen=True)
class _SolveAlone:
    """A lockstep chunk shares one solve: if it failed, its members are solved again one
    by one (`study`), so that each failure is its own, as without lockstep."""

    study: Study

    def needed(self, arrays: dict) -> bool:
        return bool(np.any(arrays["result"] != _SUCCESS))


class MonteCarloResult(eqx.Module):
    """What a Monte-Carlo study keeps: per-member records (numpy arrays, member `i` at row
    `i`) and the per-time counts its convergence curve comes from.

    A member is *failed* when its `result` is not `RESULTS.successful` (the solver
    failed, or a state went non-finite); failed members are excluded from every
    statistic (and listed in `failed_indices`). A member has *converged* when
    `max_j |e_j(t1)| < tol`, with `e` its error to the goal (`final_error`: angles
    wrapped). Fractions are over successful members, with 95 % Wilson intervals.
    """

    x0: np.ndarray  # (n, m)
    final_state: np.ndarray  # (n, m)
    result: np.ndarray  # (n,) `RESULTS` codes, 0 = success; `fatjax.result_name` names them
    num_steps: np.ndarray  # (n,)
    settling_time: np.ndarray  # (n,) first save time after which max_j |e_j| < tol to t1; inf if never
    peak_input: np.ndarray  # (n,) max over the save grid of max_j |u_j|
    peak_dhat: np.ndarray  # (n,) max over the save grid of the largest |dhat| entry
    retried: np.ndarray  # (n,) re-run with the retry options
    ts: np.ndarray  # (T,) the save grid
    within_tol_count: np.ndarray  # (T,) successful members with max_j |e_j(t)| < tol
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    tol: float
    t1: float
    devices: int
    chunk_size: int
    seconds: float  # wall time of the call that produced this result
    compile_seconds: float
    computed: int  # members simulated by that call (the rest were loaded from `out`)
    config: dict
    config_hash: str
    until_ci: float | None = None  # the stopping half-width of a sequential study
    # `{column: (n,)}`: each member's drawn perturbation parameters (`bias_x`,
    # `scale_radius`, ...; see `AbstractPerturbation.parameters`); empty without perturbations.
    perturbation: dict[str, np.ndarray] = eqx.field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.result.shape[0])

    @property
    def successful(self) -> np.ndarray:
        return self.result == _SUCCESS

    @property
    def failed_indices(self) -> np.ndarray:
        return np.flatnonzero(~self.successful)

    @property
    def n_failed(self) -> int:
        return int(np.sum(~self.successful))

    @property
    def final_error(self) -> np.ndarray:
        """`|e_j(t1)|` per member and state, angles wrapped (`fatjax.statistics.final_error`)."""
        return statistics.final_error(self.final_state, self.state_units)

    @property
    def converged(self) -> np.ndarray:
        """Successful members with `max_j |e_j(t1)| < tol`."""
        with np.errstate(invalid="ignore"):
            return self.successful & (np.max(self.final_error, axis=1) < self.tol)

    @property
    def converged_fraction(self) -> float:
        """Converged members over successful members."""
        return statistics.fraction_of_successful(self.converged, self.successful)

    @property
    def converged_fraction_ci95(self) -> tuple[float, float]:
        """The 95 % Wilson interval of `converged_fraction` (over successful members)."""
        return statistics.wilson_interval(int(np.sum(self.converged)), int(np.sum(self.successful)))

    @property
    def failed_fraction(self) -> float:
        return statistics.fraction_of_all(~self.successful)

    @property
    def failed_fraction_ci95(self) -> tuple[float, float]:
        """The 95 % Wilson interval of the failed fraction (over all members)."""
        return statistics.wilson_interval(self.n_failed, self.n)

    @property
    def convergence_fraction(self) -> np.ndarray:
        """Fraction of successful members within `tol` at each time of `ts`."""
        ok = int(np.sum(self.successful))
        return self.within_tol_count / ok if ok else np.full(self.ts.shape, np.nan)

    @property
    def convergence_fraction_ci95(self) -> np.ndarray:
        """`(T, 2)`: the 95 % Wilson interval of `convergence_fraction` at each time."""
        ok = int(np.sum(self.successful))
        return np.array([statistics.wilson_interval(int(count), ok) for count in self.within_tol_count])

    def final_abs_quantiles(self, qs=(0.5, 0.9, 0.99)) -> dict[str, dict[str, float]]:
        """`{state: {"p50": ..., ...}}`: quantiles of `|e_j(t1)|` over successful members."""
        final = self.final_error[self.successful]
        return {name: statistics.quantiles(final[:, j], qs) for j, name in enumerate(self.state_names)}

    def settling_time_quantiles(self, qs=(0.5, 0.9, 0.99)) -> dict[str, float]:
        """Quantiles of the settling time over successful members (`inf`: never settled)."""
        return statistics.quantiles(self.settling_time[self.successful], qs)

    @property
    def throughput(self) -> float:
        """Members simulated per second of this call's wall time (compile included)."""
        return self.computed / self.seconds if self.seconds > 0 else float("nan")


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
        if solving is not None and solving.lockstep:
            # Fixed steps leave lockstep nothing to share, and each member has its own path.
            raise ValueError("noise needs solving=fatjax.Independent() (or None): noisy members are solved one by one")
        solving = Independent(retry=None if solving is None else solving.retry)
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
        lockstep=solving.lockstep,
        noise=noise,
    )
    retry = None if solving.retry is None else dataclasses.replace(problem, options=solving.retry, lockstep=False)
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
        lanes=group if solving.lockstep else LANE_MULTIPLE,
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
        "lockstep": problem.lockstep,
        "lockstep_group": group if problem.lockstep else None,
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
        ok = done["result"][:m] == _SUCCESS
        final = statistics.final_error(done["final_state"][:m][ok], system.state_units)
        return stop.stop(int(np.sum(np.max(final, axis=1) < float(problem.tol))), int(ok.sum()), m)

    fallback = _SolveAlone(_study(dataclasses.replace(problem, lockstep=False), key)) if problem.lockstep else None
    computed, stopped = engine.run(
        "chunk", study, records, fallback=fallback, stop=None if isinstance(stop, FixedSize) else enough, looks=group
    )
    used = engine.n if stopped is None else stopped
    members = {name: value[:used] for name, value in records.members.items()}
    retried = np.zeros(used, dtype=bool)
    if retry is not None:
        retried = members["result"] != _SUCCESS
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
        within_tol_count=np.sum(within_tol & (members["result"] == _SUCCESS)[:, None], axis=0),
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
