"""The options that say where a study runs: the float type, the CPU devices, and the
`jax.distributed` processes of a study that several machines share, with their
combinations checked before JAX starts."""

from __future__ import annotations

import argparse

from ._errors import UsageError
from ._types import host_port, nonnegative_int, positive_int


def add_machine_arguments(parser: argparse.ArgumentParser, *, processes: bool = True) -> None:
    """`--cpu-devices`, and (for the studies) the `jax.distributed` options."""
    from ..devices import cpu_cores

    group = parser.add_argument_group("devices and processes")
    group.add_argument(
        "--dtype",
        choices=("float32", "float64"),
        help="floating point of the whole run (default: float64 on a CPU, float32 on an accelerator, "
        "where float64 is many times slower)",
    )
    group.add_argument(
        "--cpu-devices",
        type=positive_int,
        metavar="K",
        help=f"split the host CPU into K JAX devices (default: one per core this process may use, here {cpu_cores()})",
    )
    if not processes:
        return
    group.add_argument(
        "--coordinator",
        type=host_port,
        metavar="HOST:PORT",
        help="several processes (machines): process 0's address, passed to jax.distributed.initialize; "
        "with --num-processes and --process-id, and --out on a folder every process shares",
    )
    group.add_argument("--num-processes", type=positive_int, metavar="P", help="how many processes run the study")
    group.add_argument("--process-id", type=nonnegative_int, metavar="I", help="this process's number, 0 to P-1")
    group.add_argument(
        "--distributed",
        action="store_true",
        help="jax.distributed.initialize() with what it detects (SLURM, Open MPI, ...); "
        "--coordinator, --num-processes, --process-id override what it finds",
    )


def check_machine_arguments(args) -> None:
    """The `jax.distributed` options' combinations, checked before JAX starts."""
    if not hasattr(args, "coordinator"):
        return
    given = [name for name in ("coordinator", "num_processes", "process_id") if getattr(args, name) is not None]
    if given and len(given) < 3 and not args.distributed:
        missing = [f"--{name.replace('_', '-')}" for name in ("coordinator", "num_processes", "process_id")]
        raise UsageError(f"{', '.join(missing)} go together: give all three (or --distributed to detect them)")
    if args.num_processes is not None and args.process_id is not None and args.process_id >= args.num_processes:
        raise UsageError(f"--process-id must be below --num-processes ({args.num_processes}), got {args.process_id}")
    if (args.num_processes or 1) > 1 and getattr(args, "out", "") is None:
        raise UsageError(
            f"--out DIR is needed with --num-processes {args.num_processes}: "
            "every process writes its chunks to, and reads the others' from, a folder they all share"
        )


def shares_processes(args) -> bool:
    """Whether the command joins a study of several processes (`jax.distributed`)."""
    return getattr(args, "distributed", False) or getattr(args, "coordinator", None) is not None
