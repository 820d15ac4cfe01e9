"""How many CPU devices JAX makes of this machine.

JAX's CPU backend is one device unless told otherwise, and it can be told only before it
starts (the first array, `jax.devices()`, or the first compiled call). `fatjax.montecarlo`
splits every chunk over the devices it is given, so one device per core is what uses a
multi-core CPU; its numbers do not depend on the device count.
"""

from __future__ import annotations

import os

__all__ = ["backend_started", "cpu_cores", "use_cpu_cores"]


def cpu_cores() -> int:
    """The cores this process may run on (its CPU affinity, which a batch scheduler or
    `taskset` may make smaller than the machine's count)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


def backend_started() -> bool:
    """Whether JAX's backend has started (after which the CPU device count is fixed).
    jax 0.10 has no public query for this; `use_cpu_cores` relies on the public contract
    instead (`jax.config.update("jax_num_cpu_devices", ...)` raises once it has)."""
    try:
        from jax._src import xla_bridge

        return xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):
        return False


# What XLA's CPU client reads, when the backend starts, for the size of the thread pool
# that one device splits a large-looking kernel over (else: every core).
_POOL_SIZE_VARIABLE = "NPROC"


def use_cpu_cores(k: int | None = None) -> int:
    """Make JAX's CPU backend `k` devices (default: one per core this process may use,
    `cpu_cores()`) and its thread pool one thread; returns `k`.

    Call it first thing, before any JAX computation:

        import fatjax
        fatjax.use_cpu_cores()

    Why one thread: with one device, XLA splits every kernel it judges large (by the
    arrays it touches, e.g. one row read from a step store) over a pool of threads as
    wide as the machine, and for the small kernels of these closed loops the hand-off
    costs more than the split gains: a tuning gradient and a one-device Monte-Carlo study
    are both faster on one thread (the benchmarks page has the measurement,
    docs/benchmarks.md). With several devices XLA splits kernels whatever the pool (it
    does not take its thread count from the pool then), so the pool's width does not
    matter there. The pool is
    sized through the environment variable `NPROC`, which XLA reads when the backend
    starts; an `NPROC` already set is left as it is.

    Once JAX's backend has started, the count is fixed for the life of the process: calling
    this then raises `RuntimeError`, unless the CPU already has `k` devices."""
    if k is None:
        k = cpu_cores()
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"k must be a positive integer (CPU devices), got {k!r}")
    import jax

    if not backend_started():
        os.environ.setdefault(_POOL_SIZE_VARIABLE, "1")
    try:
        jax.config.update("jax_num_cpu_devices", k)
    except RuntimeError:
        have = len(jax.devices("cpu"))
        if have == k:
            return k
        raise RuntimeError(
            f"fatjax.use_cpu_cores({k}): JAX's backend has already started with {have} CPU device(s), and the "
            "count cannot change in a running process. Call fatjax.use_cpu_cores() right after `import fatjax`, "
            "before any JAX computation (in a notebook: restart the kernel and call it in the first cell), "
            f"or set XLA_FLAGS=--xla_force_host_platform_device_count={k} before Python starts."
        ) from None
    return k
