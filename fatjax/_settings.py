"""How a study runs, as objects: where (`Execution`), how its members are solved
(`Lockstep`, `Independent`), and when it stops (`FixedSize`, `UntilInterval`).

They are passed the way diffrax passes `SaveAt` and its adjoints: one object per concern,
so that a study's signature names each concern once and a new choice is a new class, not
a new keyword. `montecarlo`, `compare`, `worst_case` (an `Execution`) and the command line
take them.
"""

from __future__ import annotations

import abc
import dataclasses
import os
from collections.abc import Sequence

import equinox as eqx
import jax

from . import _defaults, statistics
from ._checks import check_int
from ._engine import LANE_MULTIPLE
from ._options import SolveOptions
from ._simulate import MEMBERS, simulate_batch, simulate_member

__all__ = [
    "AbstractSolving",
    "AbstractStoppingRule",
    "Execution",
    "FixedSize",
    "Independent",
    "Lockstep",
    "UntilInterval",
]


@dataclasses.dataclass(frozen=True)
class Execution:
    """Where and how a study's chunks run; none of it changes a result.

    - `chunk_size`: members per device per compiled step (rounded up to a multiple of 8;
      in lockstep, the group solved together: part of the study's configuration then).
      None: 256 on a CPU, where a group that small keeps its arrays in a core's cache,
      and 1,024 on an accelerator (`members_per_device`).
    - `devices`: the devices a chunk is split over (default `jax.local_devices()`).
    - `out`: a folder each finished chunk is written to, and a study found there resumed
      (a different configuration there is refused; a damaged chunk computed again).
    - `progress`: a progress bar on stderr.
    """

    chunk_size: int | None = None
    devices: Sequence | None = None
    out: str | os.PathLike | None = None
    progress: bool = True

    def __post_init__(self):
        if self.chunk_size is not None:
            check_int("chunk_size", self.chunk_size, minimum=1)
        if not isinstance(self.progress, bool):
            raise TypeError(f"progress must be True or False, got {self.progress!r}")
        if self.devices is not None and not list(self.devices):
            raise ValueError("devices must name at least one device")

    def members_per_device(self) -> int:
        """`chunk_size`, or for None the default of the devices' platform."""
        if self.chunk_size is not None:
            return self.chunk_size
        devices = jax.local_devices() if self.devices is None else list(self.devices)
        cpu = devices[0].platform == "cpu"
        return _defaults.CPU_CHUNK_SIZE if cpu else _defaults.ACCELERATOR_CHUNK_SIZE


@dataclasses.dataclass(frozen=True)
class AbstractSolving(abc.ABC):
    """How a study's members are solved: how a device's share of a chunk is solved, what
    the engine must keep together when it pads a chunk, what a share whose solve failed
    is solved again with, and whether members with process noise fit. A new way is one
    class with these methods, as a diffrax solver is one class with its `step`.

    `retry`: `SolveOptions` that the members whose solve failed are solved again with
    (e.g. `SolveOptions(diffrax.Kvaerno5(), max_steps=200_000)`), or None."""

    retry: SolveOptions | None = None

    def __post_init__(self):
        if self.retry is not None and not isinstance(self.retry, SolveOptions):
            raise TypeError(f"retry must be a fatjax.SolveOptions, got {self.retry!r}")

    @abc.abstractmethod
    def solve_share(self, draw, reduce, controller, indices, *, t1, ts, options, noise):
        """The records of one device's share of a chunk, the members `indices`.
        `draw(index) -> (x0, system, key)` gives a member's initial state, plant and
        noise key (None without `noise`); `reduce(x0, rollout) -> {name: array}` what is
        kept of its rollout, saved at `ts` over `[0, t1]` and solved with `options`."""

    @abc.abstractmethod
    def lanes(self, group: int) -> int:
        """Members that the engine keeps together in a chunk (its padding repeats a
        block's own first member, so a copy never changes what its block computes), for
        shares of `group` members."""

    def fallback(self) -> AbstractSolving | None:
        """How a share is solved again when a member of it failed (None: it is not)."""
        return None

    @abc.abstractmethod
    def with_noise(self) -> AbstractSolving:
        """This way for members with process noise, or `ValueError` if it has none."""

    @abc.abstractmethod
    def describe(self, group: int) -> dict:
        """What it contributes to a study's configuration (the study folder's hash), for
        shares of `group` members."""


@dataclasses.dataclass(frozen=True)
class Lockstep(AbstractSolving):
    """Each device's share of a chunk solved as one ODE with one step size, every member's
    own error controlled (`fatjax.simulate_batch`): the solver's bookkeeping is paid once
    a step for the group (faster on a CPU). A member's numbers then depend, within the
    tolerance, on its group-mates, so on `Execution.chunk_size`, but not on the device or
    process count. A group whose solve fails is solved again member by member, so that
    every failure is its own."""

    def solve_share(self, draw, reduce, controller, indices, *, t1, ts, options, noise):
        x0s, systems, _ = eqx.filter_vmap(draw, out_axes=eqx.if_array(0))(indices)
        rollouts = simulate_batch(systems, controller, x0s, t1, batch_system=True, ts=ts, options=options)
        return jax.vmap(reduce)(x0s, rollouts)

    def lanes(self, group):
        # The share is exactly one group: padding it with its own members' copies would
        # change the group's one step size.
        return group

    def fallback(self):
        return Independent()

    def with_noise(self):
        # Fixed steps leave lockstep nothing to share, and each member has its own path.
        raise ValueError("noise needs solving=fatjax.Independent() (or None): noisy members are solved one by one")

    def describe(self, group):
        return {"lockstep": True, "lockstep_group": group}


@dataclasses.dataclass(frozen=True)
class Independent(AbstractSolving):
    """Each member solved on its own (`vmap` of `fatjax.simulate`): bitwise independent of
    the chunk size and the device count (one device against several: `fatjax._engine`'s
    `LANE_MULTIPLE` says where not)."""

    def solve_share(self, draw, reduce, controller, indices, *, t1, ts, options, noise):
        def member(index):
            x0, system, key = draw(index)
            rollout = simulate_member(
                system,
                controller,
                x0,
                t1,
                t0=0.0,
                ts=ts,
                n_points=ts.shape[0],
                options=options,
                throw=False,
                noise=noise,
                key=key,
                members=MEMBERS,
            )
            return reduce(x0, rollout)

        return jax.vmap(member, axis_name=MEMBERS)(indices)

    def lanes(self, group):
        return LANE_MULTIPLE

    def with_noise(self):
        return self

    def describe(self, group):
        return {"lockstep": False, "lockstep_group": None}


class AbstractStoppingRule(abc.ABC):
    """When a study has enough members: asked at every look (each `chunk_size` members)
    with the counts of its first `members` members, in order: how many converged, how
    many were solved successfully. Member `i` depends on the key and `i` alone, so a study
    stopped at `m` members is the fixed-size study of `m`."""

    @abc.abstractmethod
    def stop(self, converged: int, successful: int, members: int) -> bool:
        """Whether the study may stop with these counts."""


@dataclasses.dataclass(frozen=True)
class FixedSize(AbstractStoppingRule):
    """Run all `n` members (the default)."""

    def stop(self, converged, successful, members):
        return False


@dataclasses.dataclass(frozen=True)
class UntilInterval(AbstractStoppingRule):
    """A sequential study: stop once the 95 % Wilson interval of the converged fraction
    (over the successful members) has half-width at most `half_width`; `n` is the cap."""

    half_width: float

    def __post_init__(self):
        if not (isinstance(self.half_width, (int, float)) and 0 < self.half_width < 0.5):
            raise ValueError(
                f"half_width (the 95 % interval's half-width to stop at) must lie in (0, 0.5), got {self.half_width!r}"
            )

    def stop(self, converged, successful, members):
        low, high = statistics.wilson_interval(converged, successful)
        return (high - low) / 2 <= self.half_width
