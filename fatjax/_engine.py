"""The engine under every chunked study (`montecarlo`, `compare`, sequential studies, the
worst-case search's batches).

A study is a *member function* `members(problem, key, indices) -> records`: from the
study's key and the members' global indices, a dict of per-member arrays (leading axis
the members), already reduced on device to what the study keeps. Member `i` draws
everything random from `fold_in(key, i)`, so what it computes depends on `i` alone.
Every statistic is computed on host from the per-member records, so that any prefix
of members (a sequential study) or any subset has its exact statistics. The engine
owns everything else, once:

- fixed-shape chunks (the last padded with copies of its own first member, masked out),
  one compiled program per study whatever `n`, kept for a second study of the same shape
  (and, traced, for the next process: `_programs`);
- a `Mesh` of the local devices (`shard_map`: each device runs its own share), and with
  `jax.distributed`, chunk `k` on process `k % process_count`;
- the study folder (`fatjax._store.Store`): `config.json` and one `.npz` per finished
  chunk, written atomically; resume; a chunk from another configuration refused; a
  damaged chunk reported and computed again (chunks are derived data);
- the dispatch pipeline (the next chunk launched before the last is fetched), the
  progress bar, and a stopping rule checked at fixed looks (sequential studies).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from collections.abc import Callable
from typing import Any, Protocol

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import _programs
from ._store import Store, StudyFolderWarning

__all__ = ["Engine", "Fallback", "Records", "Study", "StudyFolderWarning", "fingerprint"]

_AXIS = "batch"
# Lanes per device come in multiples of this. With whole SIMD vectors, no member lands in
# a vector loop's scalar remainder, whose rounding can differ in the last bit: then each
# member's numbers are bitwise the same whatever the chunk size or device count (checked
# by the tests on CPU, on the unicycle), not merely close. Not across one device and
# several for every plant: XLA compiles a program for a mesh of several devices apart,
# and for a plant solved through the generic pseudoinverse (the Brockett integrator) its
# last bits can differ from the one-device program's, which the step-size control then
# carries to the tolerance; every count of several devices gives the same numbers.
LANE_MULTIPLE = 8


def fingerprint(tree) -> str:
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


def chunk_length(size: int, devices: int, lanes: int = LANE_MULTIPLE) -> int:
    """`size` rounded up to whole multiples of `lanes` on each of `devices`."""
    per_device = -(-size // devices)
    return devices * -(-per_device // lanes) * lanes


@dataclasses.dataclass
class Records:
    """A study's per-member arrays (row `i` is member `i`) and which members are done."""

    members: dict[str, np.ndarray]
    done: np.ndarray

    def put(self, chunk: dict) -> None:
        indices = chunk["indices"]
        for name, values in self.members.items():
            values[indices] = chunk[name]
        self.done[indices] = True

    def copy(self) -> Records:
        return Records(members={name: value.copy() for name, value in self.members.items()}, done=self.done.copy())

    def prefix(self) -> int:
        """How many leading members are done."""
        undone = np.flatnonzero(~self.done)
        return int(undone[0]) if undone.size else int(self.done.size)


def _chunks(todo: np.ndarray, chunk: int, lanes: int):
    """`(indices, valid)` of fixed length `chunk`. The padding of the last repeats, in
    each block of `lanes`, that block's first member (or the chunk's, for a block of
    padding only): a copy never changes what its block computes, even when a block's
    members are solved together (lockstep groups)."""
    for start in range(0, todo.size, chunk):
        part = todo[start : start + chunk]
        indices = np.full(chunk, part[0], dtype=np.int64)
        indices[: part.size] = part
        for first in range(part.size - part.size % lanes, part.size, lanes):
            indices[part.size : first + lanes] = part[first]
        valid = np.zeros(chunk, dtype=bool)
        valid[: part.size] = True
        yield indices, valid


@dataclasses.dataclass(frozen=True)
class Study:
    """What the engine runs: a member function `members(problem, key, indices) -> {name:
    per-member array}`, the problem it reads (a pytree: its arrays go to the devices, the
    rest is static) and the study's root key."""

    members: Callable
    problem: Any
    key: Any
    # True: each device runs its share as a program of its own (`shard_map`), so that a
    # device's while loops end when its own members are done. False: one program that the
    # compiler partitions over the devices, which then step together. Implicit solvers
    # need False: under `shard_map` (jax 0.10) lineax's structure check compares a
    # vector with an operator whose structure carries the manual mesh, and fails.
    split_by_device: bool = True


class Fallback(Protocol):
    """A chunk that comes back `needed(arrays)` (e.g. a lockstep group whose solve failed)
    is run again as `study`, compiled only when first needed."""

    study: Study

    def needed(self, arrays: dict) -> bool: ...


# Chunk programs, traced and compiled, so that a second study of the same structure (a
# benchmark repeat, a retry) does not trace or compile again. Keyed by everything that
# shapes the program.
_COMPILED: dict = {}


@dataclasses.dataclass
class _Program:
    """A chunk program: its output shapes, and its trace until it is compiled."""

    out_info: dict
    traced: Any  # `jax.jit(...).trace(...)`; None once compiled
    trace_seconds: float
    compiled: Any = None


class Engine:
    """Runs a study's member function over `n` members in chunks (see the module
    docstring). `config` is the study's configuration as plain data: its hash names the
    study in `execution.out` and in every chunk file. `per_device` members go to each
    device in a chunk, in blocks of `lanes`."""

    def __init__(
        self, n: int, *, config: dict, execution, per_device: int, label: str = "study", lanes: int = LANE_MULTIPLE
    ):
        devices = list(jax.local_devices() if execution.devices is None else execution.devices)
        if jax.process_count() > 1 and execution.out is None:
            raise ValueError("a multi-process (jax.distributed) study needs out=DIR on a folder every process shares")
        self.n, self.devices, self.progress, self.label = n, devices, execution.progress, label
        # A study smaller than a chunk runs in one chunk of its own size, not padded to a chunk.
        self.lanes = lanes
        self.chunk = chunk_length(min(per_device * len(devices), n), len(devices), lanes)
        self.mesh = Mesh(np.asarray(devices), (_AXIS,))
        self.config = config
        self.config_hash = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()
        out = execution.out
        self.store = None if out is None else Store(os.fspath(out), config, self.config_hash)
        self.compile_seconds = 0.0  # spent compiling this engine's programs (none when cached)

    def records(self, study: Study) -> Records:
        """Empty records of the shapes `study`'s members produce (nan, -1 for integers)."""
        fill = lambda dtype: False if dtype.kind == "b" else -1 if dtype.kind in "iu" else np.nan
        return Records(
            members={
                name: np.full((self.n, *shape), fill(dtype), dtype)
                for name, (shape, dtype) in self._shapes(study).items()
            },
            done=np.zeros(self.n, dtype=bool),
        )

    def _shapes(self, study: Study) -> dict[str, tuple[tuple, np.dtype]]:
        """Per-member shape and dtype of each array the members return, read off the traced
        chunk program (tracing a diffrax solve is costly, docs/benchmarks.md: the study
        traces it once, for its shapes and, if any member is left to run, its compile)."""
        shapes = self._program(study, self.chunk).out_info
        return {name: (s.shape[1:], np.dtype(s.dtype)) for name, s in shapes.items()}

    def load(self, stage: str, study: Study, records: Records) -> None:
        """Put the chunks of `stage` found in the study folder into `records`."""
        if self.store is None:
            return
        for chunk in self.store.load(stage, self._shapes(study), self.n):
            # With several processes a process reads back its own chunks too.
            if not records.done[chunk["indices"]].all():
                records.put(chunk)

    def _program(self, study: Study, chunk: int) -> _Program:
        """The chunk program of `study`: traced here (or read back from the programs kept
        across processes, see `_programs`), compiled when first run."""
        mesh, members = self.mesh, study.members
        dynamic, static = eqx.partition(study.problem, eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(dynamic)
        signature = (
            (members, static, treedef, tuple((x.shape, x.dtype) for x in leaves)),
            (study.key.dtype, chunk, mesh, study.split_by_device),
        )
        if signature in _COMPILED:
            return _COMPILED[signature]

        # Flat array leaves in, a dict of arrays out: what an exported program can take.
        def run(leaves, key, indices):
            return members(eqx.combine(jax.tree_util.tree_unflatten(treedef, leaves), static), key, indices)

        if study.split_by_device:
            run = jax.shard_map(
                run,
                mesh=mesh,
                in_specs=(PartitionSpec(), PartitionSpec(), PartitionSpec(_AXIS)),
                out_specs=PartitionSpec(_AXIS),
                # diffrax's while loops mix per-lane and shared values; the program is
                # correct as written, the replication checker just cannot see it.
                check_vma=False,
            )
        replicated, batched = NamedSharding(mesh, PartitionSpec()), NamedSharding(mesh, PartitionSpec(_AXIS))
        start = time.perf_counter()
        index = jax.ShapeDtypeStruct((chunk,), jnp.result_type(int))
        shardings = dict(in_shardings=(replicated, replicated, batched), out_shardings=batched)
        name = _programs.key(members, study.problem, study.key, chunk, self.devices, study.split_by_device)
        stored = _programs.load(name)
        if stored is None:
            stored = _programs.save(name, jax.jit(run, **shardings), leaves, study.key, index)
        traced = jax.jit(stored.call if stored else run, **shardings).trace(leaves, study.key, index)
        _COMPILED[signature] = _Program(traced.out_info, traced, time.perf_counter() - start)
        return _COMPILED[signature]

    def _launcher(self, study: Study, chunk: int):
        """`launch(indices) -> arrays` (asynchronous) running a chunk of `study`; the time
        spent tracing and compiling its program, if it was not yet, goes to `compile_seconds`."""
        program = self._program(study, chunk)
        if program.compiled is None:
            start = time.perf_counter()
            program.compiled, program.traced = program.traced.lower().compile(), None
            self.compile_seconds += program.trace_seconds + time.perf_counter() - start
        compiled = program.compiled
        replicated = NamedSharding(self.mesh, PartitionSpec())
        batched = NamedSharding(self.mesh, PartitionSpec(_AXIS))
        leaves = jax.tree_util.tree_leaves(eqx.filter(study.problem, eqx.is_array))
        leaves, key = jax.device_put((leaves, study.key), replicated)
        index_dtype = jnp.result_type(int)
        return lambda indices: compiled(leaves, key, jax.device_put(indices.astype(index_dtype), batched))

    def run(
        self,
        stage: str,
        study: Study,
        records: Records,
        *,
        fallback: Fallback | None = None,
        stop: Callable[[Records, int], bool] | None = None,
        looks: int | None = None,
        shrink: bool = False,
    ) -> tuple[int, int | None]:
        """Run every member of `records` not yet done, chunk by chunk, saving each chunk as
        it finishes. Returns `(computed, stopped_at)`.

        - `fallback`: a finished chunk it says is `needed` is run again as its `study`.
        - `stop(records, m)`: checked on the first `m` members at every `m` multiple of
          `looks` (and at `n`), in order; the first `m` it accepts ends the stage, and
          is returned as `stopped_at`. Members past it may have run; they are not used.
        - `shrink=True`: fewer members left than a chunk run in a chunk of their size (a
          program of its own: worth it for a few retried members, not for a resume).
        """
        todo = np.flatnonzero(~records.done)
        stopped = self._stopped(records, stop, looks, 0)
        if todo.size == 0 or stopped is not None:
            return 0, stopped
        processes, me = jax.process_count(), jax.process_index()
        if stop is not None and processes > 1:
            raise ValueError("a sequential study (a stopping rule) runs in one process")
        chunk = min(self.chunk, chunk_length(todo.size, len(self.devices), self.lanes)) if shrink else self.chunk
        launch = self._launcher(study, chunk)
        self._barrier(f"{stage}-start")  # every process has read the folder before any writes to it
        mine = [part for number, part in enumerate(_chunks(todo, chunk, self.lanes)) if number % processes == me]
        bar = _progress(total=int(sum(v.sum() for _, v in mine)), desc=f"{self.label} {stage}", enabled=self.progress)
        again = None  # the fallback's launcher, made when first needed
        computed, checked = 0, 0

        def finish(launched, indices, valid):
            nonlocal again, computed
            arrays = {name: np.asarray(value)[valid] for name, value in launched.items()}
            if fallback is not None and fallback.needed(arrays):
                again = again or self._launcher(fallback.study, chunk)
                arrays = {name: np.asarray(value)[valid] for name, value in again(indices).items()}
            arrays["indices"] = indices[valid]
            records.put(arrays)
            if self.store is not None:
                self.store.save(stage, int(indices[0]), arrays)
            computed += int(valid.sum())
            bar.update(int(valid.sum()))

        try:
            pending = None
            for indices, valid in mine:
                # Dispatch the next chunk before fetching the last, so the host's work
                # (copies, file writes) overlaps the device's.
                launched = launch(indices)
                if pending is not None:
                    finish(*pending)
                    stopped, checked = self._stopped(records, stop, looks, checked), records.prefix()
                    if stopped is not None:
                        break
                pending = (launched, indices, valid)
            else:
                if pending is not None:
                    finish(*pending)
                    stopped = self._stopped(records, stop, looks, checked)
        finally:
            bar.close()
        if processes > 1:
            self._barrier(f"{stage}-end")
            self.load(stage, study, records)
        return computed, stopped

    def _barrier(self, name: str) -> None:
        """All processes of a `jax.distributed` study meet here (nothing with one)."""
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices(f"fatjax-{self.label}-{name}")

    def _stopped(self, records: Records, stop, looks, checked: int) -> int | None:
        """The first look `m` in `(checked, prefix]` that `stop` accepts, or None."""
        if stop is None:
            return None
        prefix = records.prefix()
        looks = looks or self.chunk
        points = list(range(looks * (checked // looks + 1), prefix + 1, looks))
        if prefix == self.n and (not points or points[-1] != self.n) and self.n > checked:
            points.append(self.n)
        for m in points:
            if stop(records, m):
                return m
        return None


class _NoProgress:
    def update(self, count):
        pass

    def close(self):
        pass


def _progress(total: int, desc: str, enabled: bool):
    """A tqdm bar on stderr (imported only when shown)."""
    if not enabled:
        return _NoProgress()
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="member", file=sys.stderr, dynamic_ncols=True)
