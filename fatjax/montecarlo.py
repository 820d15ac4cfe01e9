"""Monte-Carlo stability studies: the closed loop (eqs. 1, 11, 18) from many sampled
initial states, plants and disturbances.

How a study runs:
- Members are numbered `0..n-1`. Member `i` draws everything random from its own key
  `fold_in(key, i)`, so what it computes depends on `i` alone: statistics are identical
  whatever the chunk size, device count or order of running.
- Members run in chunks of one fixed shape (the last is padded with copies of its own
  first member, which never lengthens its slowest lane), `vmap`ped and split over a
  `Mesh` of the local devices with `shard_map`: one compile per study, whatever `n`.
  Each device runs its own while loop, so its lanes wait only for their own slowest.
- Each chunk is reduced on device to a few numbers per member (final state, result code,
  steps, settling time, peaks) and a count per save time; no trajectory leaves the
  device, so memory is bounded by the chunk.
- With `out=DIR`, each finished chunk is written atomically as `.npz` (no pickle) with its
  global indices and a hash of the study's configuration; a second run with the same
  configuration loads what is there and runs only the rest.
- A failed member (solver result code not 0, or a non-finite state) is counted and listed
  and kept out of every statistic; `retry_solver`/`retry_max_steps` re-run only those.
"""

from __future__ import annotations

import dataclasses
import functools
import glob
import hashlib
import json
import os
import sys
import time
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from ._checks import check_int, check_positive
from .controller import AbstractController
from .samplers import AbstractPerturbation, AbstractSampler, Box
from .simulate import default_solver, result_name, simulate, simulate_batch
from .systems import AbstractSystem, wrap_angles

__all__ = ["MEMBER_FIELDS", "MonteCarloResult", "montecarlo"]

# What is kept of each member, in every chunk file and in `MonteCarloResult`.
MEMBER_FIELDS = ("x0", "final_state", "result", "num_steps", "settling_time", "peak_input", "peak_dhat")
_FORMAT = 2  # chunk-file version, part of the configuration hash (2: angles wrapped in `tol` tests)
_AXIS = "batch"
# Lanes per device come in multiples of this. With whole SIMD vectors, no member lands in
# a vector loop's scalar remainder, whose rounding can differ in the last bit: then each
# member's numbers are bitwise the same whatever the chunk size or device count (checked
# by the tests on CPU), not merely close.
_LANE_MULTIPLE = 8


class _Problem(eqx.Module):
    """Everything one member's rollout depends on, apart from its key and index."""

    system: AbstractSystem
    controller: AbstractController
    sampler: AbstractSampler
    perturbations: tuple
    t1: Any
    ts: Any
    tol: Any
    solver: diffrax.AbstractSolver
    dt0: Any
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    lockstep: bool = eqx.field(static=True)


def _draw(problem: _Problem, key, index):
    """Member `index`'s initial state and (perturbed) plant, from its own key."""
    x_key, plant_key = jax.random.split(jax.random.fold_in(key, index))
    x0 = problem.sampler(x_key, index)
    system = problem.system
    for number, perturbation in enumerate(problem.perturbations):
        system = perturbation(jax.random.fold_in(plant_key, number), system)
    return x0, system


def _solver_options(problem: _Problem) -> dict:
    return dict(
        ts=problem.ts,
        solver=problem.solver,
        rtol=problem.rtol,
        atol=problem.atol,
        dt0=problem.dt0,
        max_steps=problem.max_steps,
    )


def _reduce(problem: _Problem, x0, rollout):
    """One member's trajectory reduced to the kept numbers, and where it is within `tol`."""
    xs = rollout.xs
    peak_input = jnp.max(jnp.abs(rollout.us))
    peak_dhat = functools.reduce(
        # Stateless controllers (the baselines) carry an empty state: nothing to take a peak of.
        jnp.maximum,
        [jnp.max(jnp.abs(leaf)) for leaf in jax.tree_util.tree_leaves(rollout.dhat) if leaf.size],
        jnp.zeros((), xs.dtype),
    )
    ok = (rollout.result == 0) & jnp.all(jnp.isfinite(xs)) & jnp.isfinite(peak_input)
    inside = jnp.max(jnp.abs(problem.system.error(xs)), axis=-1) < problem.tol
    # `held[k]`: inside at every save time from k to the end; settled from the first such k.
    held = jax.lax.cummin(inside.astype(jnp.int32), axis=0, reverse=True) == 1
    settling_time = jnp.where(held[-1], problem.ts[jnp.argmax(held)], jnp.inf)
    member = dict(
        x0=x0,
        final_state=xs[-1],
        result=rollout.result,
        num_steps=rollout.num_steps,
        settling_time=settling_time,
        peak_input=peak_input,
        peak_dhat=peak_dhat,
    )
    return member, inside & ok


def _member(problem: _Problem, key, index):
    """One member on its own: draw, simulate, reduce."""
    x0, system = _draw(problem, key, index)
    return _reduce(problem, x0, simulate(system, problem.controller, x0, problem.t1, **_solver_options(problem)))


def _members(problem: _Problem, key, indices):
    """The members `indices`, each solved on its own (`vmap`), or all in lockstep."""
    if not problem.lockstep:
        return jax.vmap(_member, in_axes=(None, None, 0))(problem, key, indices)
    x0s, systems = eqx.filter_vmap(_draw, in_axes=(None, None, 0), out_axes=eqx.if_array(0))(problem, key, indices)
    rollouts = simulate_batch(
        systems, problem.controller, x0s, problem.t1, batch_system=True, **_solver_options(problem)
    )
    return jax.vmap(_reduce, in_axes=(None, 0, 0))(problem, x0s, rollouts)


def _chunk(problem: _Problem, key, indices, valid):
    """One device's share of a chunk: per-member records and the count, per save time, of
    successful members within `tol` (summed over the devices)."""
    members, inside = _members(problem, key, indices)
    counts = jnp.sum(inside & valid[:, None], axis=0)
    return members, jax.lax.psum(counts, _AXIS)


# Compiled chunk programs, so that a second study of the same structure (a benchmark
# repeat, a retry) does not compile again. Keyed by everything that shapes the program.
_COMPILED: dict = {}


def _compiled(problem: _Problem, key, chunk: int, mesh: Mesh):
    """`(run, compile_seconds)`, `run(dynamic, key, indices, valid)` running one chunk."""
    dynamic, static = eqx.partition(problem, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(dynamic)
    signature = (static, treedef, tuple((leaf.shape, leaf.dtype) for leaf in leaves), key.dtype, chunk, mesh)
    if signature in _COMPILED:
        return _COMPILED[signature], 0.0

    def run(dynamic, key, indices, valid):
        sharded = jax.shard_map(
            lambda d, k, i, v: _chunk(eqx.combine(d, static), k, i, v),
            mesh=mesh,
            in_specs=(PartitionSpec(), PartitionSpec(), PartitionSpec(_AXIS), PartitionSpec(_AXIS)),
            out_specs=(PartitionSpec(_AXIS), PartitionSpec()),
            # diffrax's while loops mix per-lane and shared values; the program is
            # correct as written, the replication checker just cannot see it.
            check_vma=False,
        )
        return sharded(dynamic, key, indices, valid)

    replicated, batched = NamedSharding(mesh, PartitionSpec()), NamedSharding(mesh, PartitionSpec(_AXIS))
    start = time.perf_counter()
    index_dtype = jnp.result_type(int)
    compiled = (
        jax.jit(run, in_shardings=(replicated, replicated, batched, batched))
        .lower(dynamic, key, jax.ShapeDtypeStruct((chunk,), index_dtype), jax.ShapeDtypeStruct((chunk,), jnp.bool_))
        .compile()
    )
    _COMPILED[signature] = compiled
    return compiled, time.perf_counter() - start


def _successful(final_state, result, peak_input) -> np.ndarray:
    """Members whose solve succeeded and stayed finite: the only ones statistics count."""
    return (result == 0) & np.all(np.isfinite(final_state), axis=1) & np.isfinite(peak_input)


def _quantiles(values: np.ndarray, qs) -> dict[str, float]:
    """Sample quantiles without interpolation (`inverted_cdf`), so that `inf` (never
    settled) is a value like any other; `nan` where there are no values."""
    if values.size == 0:
        return {f"p{100 * q:g}": float("nan") for q in qs}
    return {f"p{100 * q:g}": float(np.quantile(values, q, method="inverted_cdf")) for q in qs}


class MonteCarloResult(eqx.Module):
    """What a Monte-Carlo study keeps: per-member records (numpy arrays, member `i` at row
    `i`) and the per-time counts its convergence curve comes from.

    A member is *failed* when its solve did not succeed or a state went non-finite; failed
    members are excluded from every statistic (and listed in `failed_indices`). A member
    has *converged* when `max_j |x_j(t1)| < tol`, with `x` its error to the goal
    (`final_error`: angles wrapped, as in `AbstractSystem.error`). Fractions are over
    successful members.
    """

    x0: np.ndarray  # (n, m)
    final_state: np.ndarray  # (n, m)
    result: np.ndarray  # (n,) diffrax result codes, 0 = success
    num_steps: np.ndarray  # (n,)
    settling_time: np.ndarray  # (n,) first save time after which max_j |x_j| < tol to t1; inf if never
    peak_input: np.ndarray  # (n,) max over the save grid of max_j |u_j|
    peak_dhat: np.ndarray  # (n,) max over the save grid of the largest |dhat| entry
    retried: np.ndarray  # (n,) re-run with the retry solver/steps
    ts: np.ndarray  # (T,) the save grid
    within_tol_count: np.ndarray  # (T,) successful members with max_j |x_j(t)| < tol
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

    @property
    def n(self) -> int:
        return int(self.result.shape[0])

    @property
    def successful(self) -> np.ndarray:
        return _successful(self.final_state, self.result, self.peak_input)

    @property
    def failed_indices(self) -> np.ndarray:
        return np.flatnonzero(~self.successful)

    @property
    def n_failed(self) -> int:
        return int(np.sum(~self.successful))

    @property
    def converged(self) -> np.ndarray:
        """Successful members with `max_j |x_j(t1)| < tol` (of `final_error`)."""
        with np.errstate(invalid="ignore"):
            return self.successful & (np.max(self.final_error, axis=1) < self.tol)

    @property
    def final_error(self) -> np.ndarray:
        """`|x_j(t1)|` per member and state, with angles (`rad` states) wrapped into
        `[-pi, pi)`: the error to the goal that `converged` and the quantiles measure."""
        return np.abs(np.asarray(wrap_angles(self.final_state, self.state_units)))

    @property
    def converged_fraction(self) -> float:
        ok = int(np.sum(self.successful))
        return float(np.sum(self.converged) / ok) if ok else float("nan")

    @property
    def convergence_fraction(self) -> np.ndarray:
        """Fraction of successful members within `tol` at each time of `ts`."""
        ok = int(np.sum(self.successful))
        return self.within_tol_count / ok if ok else np.full(self.ts.shape, np.nan)

    def final_abs_quantiles(self, qs=(0.5, 0.9, 0.99)) -> dict[str, dict[str, float]]:
        """`{state: {"p50": ..., ...}}`: quantiles of `|x_j(t1)|` over successful members."""
        final = self.final_error[self.successful]
        return {name: _quantiles(final[:, j], qs) for j, name in enumerate(self.state_names)}

    def settling_time_quantiles(self, qs=(0.5, 0.9, 0.99)) -> dict[str, float]:
        """Quantiles of the settling time over successful members (`inf`: never settled)."""
        return _quantiles(self.settling_time[self.successful], qs)

    @property
    def throughput(self) -> float:
        """Members simulated per second of this call's wall time (compile included)."""
        return self.computed / self.seconds if self.seconds > 0 else float("nan")

    def summary(self) -> dict:
        """The study's facts as plain numbers (what `fatjax montecarlo --json` prints)."""
        codes, counts = np.unique(self.result[~self.successful], return_counts=True)
        return {
            "n": self.n,
            "n_failed": self.n_failed,
            "failed_indices": self.failed_indices.tolist(),
            "failures": {result_name(code): int(count) for code, count in zip(codes, counts)},
            "n_retried": int(np.sum(self.retried)),
            "n_converged": int(np.sum(self.converged)),
            "converged_fraction": self.converged_fraction,
            "tol": self.tol,
            "t1": self.t1,
            "state_names": list(self.state_names),
            "final_abs_quantiles": self.final_abs_quantiles(),
            "settling_time_quantiles": self.settling_time_quantiles(),
            "settled_fraction": float(np.mean(np.isfinite(self.settling_time[self.successful])))
            if self.n > self.n_failed
            else float("nan"),
            "num_steps_quantiles": _quantiles(self.num_steps[self.successful].astype(float), (0.5, 0.99, 1.0)),
            "peak_input_quantiles": _quantiles(self.peak_input[self.successful], (0.5, 0.99, 1.0)),
            "devices": self.devices,
            "chunk_size": self.chunk_size,
            "computed": self.computed,
            "seconds": self.seconds,
            "compile_seconds": self.compile_seconds,
            "throughput_traj_per_s": self.throughput,
            "config_hash": self.config_hash,
        }


def _fingerprint(tree) -> str:
    """A stable hash of a pytree's structure and values (arrays by their bytes, functions
    by name), so that a configuration is compared as data, never by object identity."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    digest = hashlib.sha256(str(treedef).encode())
    for leaf in leaves:
        if isinstance(leaf, jax.Array) and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        if isinstance(leaf, (jax.Array, np.ndarray, np.generic, float, int, bool)):
            array = np.asarray(leaf)
            digest.update(f"{array.dtype}{array.shape}".encode())
            digest.update(np.ascontiguousarray(array).tobytes())
        elif callable(leaf):
            digest.update(f"{getattr(leaf, '__module__', '')}.{getattr(leaf, '__qualname__', repr(leaf))}".encode())
        else:
            digest.update(repr(leaf).encode())
    return digest.hexdigest()


class _Store:
    """A study's folder: `config.json` and one `.npz` file per finished chunk, each written
    to a temporary name and renamed, so that a killed run leaves only whole files."""

    def __init__(self, folder: str, config: dict, config_hash: str):
        self.folder, self.config_hash = folder, config_hash
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, "config.json")
        if os.path.exists(path):
            with open(path) as file:
                stored = json.load(file)
            if stored.get("config_hash") != config_hash:
                raise ValueError(
                    f"out={folder!r} holds a Monte-Carlo study with a different configuration "
                    f"(hash {stored.get('config_hash', '?')[:12]}, this one {config_hash[:12]}); "
                    "use a new folder to start a new study, or the same settings to resume that one"
                )
        else:
            self._write(
                path,
                lambda file: file.write(json.dumps({"config_hash": config_hash, "config": config}, indent=2).encode()),
            )

    @staticmethod
    def _write(path: str, writer) -> None:
        temporary = f"{path}.{os.getpid()}.tmp"
        with open(temporary, "wb") as file:
            writer(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)

    def save(self, stage: str, first: int, arrays: dict) -> None:
        path = os.path.join(self.folder, f"{stage}-{first:010d}.npz")
        self._write(path, lambda file: np.savez(file, config_hash=np.asarray(self.config_hash), **arrays))

    def load(self, stage: str) -> list[dict]:
        chunks = []
        for path in sorted(glob.glob(os.path.join(self.folder, f"{stage}-*.npz"))):
            with np.load(path, allow_pickle=False) as data:
                if str(data["config_hash"]) != self.config_hash:
                    raise ValueError(f"{path} belongs to a different study (configuration hash mismatch)")
                chunks.append({name: data[name] for name in data.files if name != "config_hash"})
        return chunks


@dataclasses.dataclass
class _Records:
    """The per-member arrays being filled, and the per-time counts being summed."""

    members: dict
    counts: np.ndarray
    done: np.ndarray

    def put(self, chunk: dict) -> None:
        indices = chunk["indices"]
        for name in MEMBER_FIELDS:
            self.members[name][indices] = chunk[name]
        self.counts += chunk["within_tol_count"]
        self.done[indices] = True


def _chunks(todo: np.ndarray, chunk: int):
    """`(indices, valid)` of fixed length `chunk`, padded with the chunk's first member."""
    for start in range(0, todo.size, chunk):
        part = todo[start : start + chunk]
        indices = np.full(chunk, part[0], dtype=np.int64)
        indices[: part.size] = part
        valid = np.zeros(chunk, dtype=bool)
        valid[: part.size] = True
        yield indices, valid


def _run_stage(stage, problem, key, todo, records, store, chunk, mesh, quiet):
    """Run the members `todo` chunk by chunk, saving each chunk as it finishes; returns the
    compile time. With several processes (`jax.distributed`), chunk `k` runs on process
    `k % process_count` and the others' chunks are read back from `out` afterwards."""
    if todo.size == 0:
        return 0.0
    compiled, compile_seconds = _compiled(problem, key, chunk, mesh)
    replicated, batched = NamedSharding(mesh, PartitionSpec()), NamedSharding(mesh, PartitionSpec(_AXIS))
    dynamic, key = jax.device_put((eqx.filter(problem, eqx.is_array), key), replicated)
    processes, me = jax.process_count(), jax.process_index()
    if processes > 1:
        # Every process has read `out` before any writes to it, so all split the same `todo`.
        multihost_utils.sync_global_devices(f"fatjax-montecarlo-{stage}-start")
    mine = [
        (indices, valid) for number, (indices, valid) in enumerate(_chunks(todo, chunk)) if number % processes == me
    ]
    index_dtype = jnp.result_type(int)
    with tqdm(
        total=int(sum(v.sum() for _, v in mine)),
        desc=f"montecarlo {stage}",
        unit="member",
        file=sys.stderr,
        disable=quiet,
        dynamic_ncols=True,
    ) as bar:

        def launch(program, arrays, indices, valid):
            return program(
                arrays, key, jax.device_put(indices.astype(index_dtype), batched), jax.device_put(valid, batched)
            )

        def finish(pending):
            nonlocal compile_seconds
            (members, counts), indices, valid = pending
            if problem.lockstep and np.any(np.asarray(members["result"])[valid] != 0):
                # A lockstep batch shares one result code: solve a failed chunk's members
                # again one by one, so that each failure is its own, as without lockstep.
                # (Compiled only when a chunk first fails.)
                alone = dataclasses.replace(problem, lockstep=False)
                one_by_one, seconds = _compiled(alone, key, chunk, mesh)
                compile_seconds += seconds
                members, counts = launch(
                    one_by_one, jax.device_put(eqx.filter(alone, eqx.is_array), replicated), indices, valid
                )
            arrays = {name: np.asarray(value)[valid] for name, value in members.items()}
            arrays |= {"indices": indices[valid], "within_tol_count": np.asarray(counts)}
            records.put(arrays)
            if store is not None:
                store.save(stage, int(indices[0]), arrays)
            bar.update(int(valid.sum()))

        pending = None
        for indices, valid in mine:
            # Dispatch the next chunk before fetching the last, so the host's work
            # (copies, file writes) overlaps the device's.
            launched = launch(compiled, dynamic, indices, valid)
            if pending is not None:
                finish(pending)
            pending = (launched, indices, valid)
        if pending is not None:
            finish(pending)
    if processes > 1:
        multihost_utils.sync_global_devices(f"fatjax-montecarlo-{stage}-end")
        for saved in store.load(stage):
            if not records.done[saved["indices"]].all():
                records.put(saved)
    return compile_seconds


def montecarlo(
    system: AbstractSystem,
    controller: AbstractController,
    sampler: AbstractSampler | None = None,
    n: int | None = None,
    *,
    key,
    t1,
    chunk_size: int = 512,
    tol: float = 1e-2,
    n_points: int = 101,
    perturbations=(),
    out: str | os.PathLike | None = None,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    dt0=None,
    max_steps: int = 20_000,
    retry_solver: diffrax.AbstractSolver | None = None,
    retry_max_steps: int | None = None,
    devices=None,
    lockstep: bool = False,
    quiet: bool = False,
) -> MonteCarloResult:
    """Simulate the closed loop of `system` under `controller` for `n` members.

    - `sampler` gives each member's `x0` (default `Box.default(system)`: uniform on the
      plant's default box); `n` defaults to the sampler's size (a `Grid`'s cells, the rows
      of `InitialStates`). `perturbations` (`RandomBias`, `RandomSinusoid`,
      `ScaleParameter`, ...) change each member's plant.
    - `key` is the study's root key; member `i` uses `fold_in(key, i)`.
    - Trajectories are saved at `n_points` evenly spaced times over `[0, t1]` (the grid of
      the settling time, the peaks and the convergence curve) and reduced on device.
    - `chunk_size` members run at once (rounded up to a multiple of 8 per device);
      `devices` defaults to `jax.local_devices()`.
    - `solver` (default `default_solver()`, Tsit5), `rtol`, `atol`, `dt0`, `max_steps` as in `simulate`;
      `max_steps` is lower than `simulate`'s because under `vmap` a chunk runs as long as
      its slowest member. `retry_solver` / `retry_max_steps`, when either is given, re-run
      the failed members only (e.g. `diffrax.Kvaerno5()`, more steps).
    - `out=DIR` writes every finished chunk to `DIR` and resumes a study found there;
      a different configuration in `DIR` raises `ValueError`.
    - `lockstep=True` solves each device's share of a chunk as one ODE with one step
      size (`simulate_batch`): on a CPU about 2-3x the throughput, at the price that a
      member's numbers depend, within the tolerance, on its chunk-mates (so on the chunk
      size and device count); without it they are bitwise independent of both.
    - `quiet=True` hides the progress bar (stderr).
    """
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
    check_positive("t1", t1)
    check_positive("tol", tol)
    check_int("chunk_size", chunk_size, minimum=1)
    check_int("n_points", n_points, minimum=2)
    check_int("max_steps", max_steps, minimum=1)
    if retry_max_steps is not None:
        check_int("retry_max_steps", retry_max_steps, minimum=1)
    for name, value in (("solver", solver), ("retry_solver", retry_solver)):
        if value is not None and not isinstance(value, diffrax.AbstractSolver):
            raise TypeError(f"{name} must be a diffrax solver (e.g. diffrax.Kvaerno5()), got {value!r}")
    key = _as_key(key)
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices must name at least one device")
    # A study smaller than a chunk runs in one chunk of its own size, not padded to chunk_size.
    chunk = _chunk_length(min(chunk_size, n), len(devices))
    mesh = Mesh(np.asarray(devices), (_AXIS,))
    if jax.process_count() > 1 and out is None:
        raise ValueError("a multi-process (jax.distributed) study needs out=DIR on a folder every process shares")

    start = time.perf_counter()
    dtype = jnp.result_type(float)
    t1 = float(t1)
    ts = np.linspace(0.0, t1, n_points)
    solver = default_solver() if solver is None else solver
    problem = _Problem(
        system=system,
        controller=controller,
        sampler=sampler,
        perturbations=perturbations,
        t1=jnp.asarray(t1, dtype),
        ts=jnp.asarray(ts, dtype),
        tol=jnp.asarray(tol, dtype),
        solver=solver,
        dt0=None if dt0 is None else jnp.asarray(dt0, dtype),
        rtol=float(rtol),
        atol=float(atol),
        max_steps=max_steps,
        lockstep=lockstep,
    )
    retrying = retry_solver is not None or retry_max_steps is not None
    retry_problem = (
        dataclasses.replace(
            problem,
            solver=solver if retry_solver is None else retry_solver,
            max_steps=max_steps if retry_max_steps is None else retry_max_steps,
        )
        if retrying
        else None
    )
    config = {
        "format": _FORMAT,
        "n": n,
        "t1": t1,
        "tol": float(tol),
        "n_points": n_points,
        "rtol": float(rtol),
        "atol": float(atol),
        "max_steps": max_steps,
        "lockstep": lockstep,
        "dtype": str(np.dtype(dtype)),
        "solver": type(solver).__name__,
        "retry": {"solver": type(retry_problem.solver).__name__, "max_steps": retry_problem.max_steps}
        if retrying
        else None,
        "state_names": list(system.state_names),
        "problem": _fingerprint((problem, retry_problem)),
        "key": _fingerprint(key),
    }
    config_hash = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()
    store = None if out is None else _Store(os.fspath(out), config, config_hash)

    m = system.state_dim
    records = _Records(
        members={
            "x0": np.full((n, m), np.nan),
            "final_state": np.full((n, m), np.nan),
            "result": np.full(n, -1, dtype=np.int64),
            "num_steps": np.zeros(n, dtype=np.int64),
            "settling_time": np.full(n, np.nan),
            "peak_input": np.full(n, np.nan),
            "peak_dhat": np.full(n, np.nan),
        },
        counts=np.zeros(n_points, dtype=np.int64),
        done=np.zeros(n, dtype=bool),
    )
    for saved in [] if store is None else store.load("chunk"):
        records.put(saved)
    todo = np.flatnonzero(~records.done)
    compile_seconds = _run_stage("chunk", problem, key, todo, records, store, chunk, mesh, quiet)
    computed = todo.size
    retried = np.zeros(n, dtype=bool)
    if retrying:
        members = records.members
        retried = ~_successful(members["final_state"], members["result"], members["peak_input"])
        # A fresh set of records for the retried members: their new values replace the
        # old ones, and only the new successes add to the counts.
        again = _Records(
            members={name: value.copy() for name, value in records.members.items()},
            counts=np.zeros_like(records.counts),
            done=~retried,
        )
        for saved in [] if store is None else store.load("retry"):
            again.put(saved)
        todo = np.flatnonzero(~again.done)
        retry_chunk = min(chunk, _chunk_length(max(todo.size, 1), len(devices)))
        compile_seconds += _run_stage("retry", retry_problem, key, todo, again, store, retry_chunk, mesh, quiet)
        computed += todo.size
        records = _Records(members=again.members, counts=records.counts + again.counts, done=records.done)

    return MonteCarloResult(
        **records.members,
        retried=retried,
        ts=ts,
        within_tol_count=records.counts,
        state_names=tuple(system.state_names),
        state_units=tuple(system.state_units),
        tol=float(tol),
        t1=t1,
        devices=len(devices),
        chunk_size=chunk,
        seconds=time.perf_counter() - start,
        compile_seconds=compile_seconds,
        computed=int(computed),
        config=config,
        config_hash=config_hash,
    )


def _chunk_length(size: int, devices: int) -> int:
    """`size` rounded up to whole `_LANE_MULTIPLE`s of lanes on each of `devices`."""
    per_device = -(-size // devices)
    return devices * -(-per_device // _LANE_MULTIPLE) * _LANE_MULTIPLE


def _as_key(key):
    """A typed PRNG key from either a typed key or a raw `uint32[2]` one."""
    if isinstance(key, (int, np.integer)):
        raise TypeError("key must be a JAX PRNG key (jax.random.key(seed)), not an integer seed")
    key = jnp.asarray(key)
    if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(key)
    if key.shape != ():
        raise ValueError(f"key must be a single PRNG key, got a batch of shape {key.shape}")
    return key
