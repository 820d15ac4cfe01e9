"""Starting JAX for a command, before anything touches it: the CPU devices, the persistent
compilation cache, `jax.distributed`, and the float type."""

from __future__ import annotations

import os
import sys
import tempfile

from ._errors import MachineError, UsageError, os_reason
from ._machine import shares_processes


def _cache_folder() -> tuple[str | None, bool]:
    """Where JAX's persistent compilation cache goes (None: off), and whether the user said so."""
    where = os.environ.get("FATJAX_CACHE_DIR")
    if where is not None:
        return (None if where.strip().lower() in ("", "off") else os.path.expanduser(where)), True
    base = os.environ.get("XDG_CACHE_HOME")
    if not base or not os.path.isabs(base):
        base = os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "fatjax", "jax"), False


def before_imports() -> None:
    """What must happen before equinox is imported, in a process the CLI owns. JAX's
    persistent cache skips every program with a host callback, and equinox's runtime checks
    (`eqx.error_if`, inside every diffrax solve) are host callbacks unless EQX_ON_ERROR=nan,
    which turns a failed check into NaNs. The CLI never asks for raising checks (every
    rollout reports its failure as a result code), so with the cache on it picks `nan`
    (unless EQX_ON_ERROR is set already); FATJAX_CACHE_DIR=off keeps equinox's default."""
    if _cache_folder()[0] is not None:
        os.environ.setdefault("EQX_ON_ERROR", "nan")


def use_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache (FATJAX_CACHE_DIR, default
    $XDG_CACHE_HOME/fatjax/jax or ~/.cache/fatjax/jax; FATJAX_CACHE_DIR=off or empty:
    none). A folder that cannot be made or written leaves the cache off. Returns the folder."""
    import jax

    where, asked = _cache_folder()
    if where is None:
        return None
    if not asked and jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir  # the user's own JAX_COMPILATION_CACHE_DIR
    try:
        os.makedirs(where, exist_ok=True)
        with tempfile.TemporaryFile(dir=where):
            pass
    except OSError as error:
        if asked:
            print(f"fatjax: compilation cache off: cannot write {where!r} ({os_reason(error)})", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", where)
    # Every compiled study program takes longer than this; eager one-op programs do not.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return where


def _cpu_devices_set_elsewhere() -> bool:
    flags = os.environ.get("XLA_FLAGS", "")
    return "xla_force_host_platform_device_count" in flags or "JAX_NUM_CPU_DEVICES" in os.environ


def _keep_stdout_for_us() -> None:
    """Send what C libraries write to file descriptor 1 (gloo's "[Gloo] Rank 0 is connected
    ..." lines) to stderr, keeping stdout (sys.stdout) for fatjax's own output (--json)."""
    sys.stdout.flush()
    ours = os.dup(1)
    os.dup2(2, 1)
    sys.stdout = os.fdopen(ours, "w", buffering=1)


def start_jax(args, *, defaults: bool = True) -> None:
    """Configure JAX for the command, before anything touches it: CPU devices, the
    compilation cache, `jax.distributed` when asked, and the float type (--dtype; float64
    on a CPU, float32 on an accelerator). With `defaults` (the command owns the process),
    one CPU device per core (one in all for a command that runs one device's program)
    unless --cpu-devices or XLA_FLAGS say otherwise, and the persistent compilation cache."""
    import jax

    from ..devices import backend_started, cpu_cores, use_cpu_cores

    k = getattr(args, "cpu_devices", None)
    if k is not None:
        try:
            use_cpu_cores(k)
        except RuntimeError:
            have = len(jax.devices("cpu"))
            raise UsageError(f"--cpu-devices {k}: JAX already runs with {have} CPU device(s) in this process") from None
    elif defaults and not _cpu_devices_set_elsewhere() and not backend_started():
        # A command whose work is one device's program (`tune` with one start) gets one
        # device: a second would sit idle. It says so with a `devices(args)` default.
        devices = getattr(args, "devices", None)
        use_cpu_cores((devices(args) if devices else None) or cpu_cores())
    if defaults:
        use_compilation_cache()
    if shares_processes(args):
        if defaults:
            _keep_stdout_for_us()
        try:
            jax.distributed.initialize(
                coordinator_address=args.coordinator, num_processes=args.num_processes, process_id=args.process_id
            )
        except Exception as error:  # noqa: BLE001 - any failure to connect is one line, not a traceback
            text = " ".join(str(error).split())
            raise MachineError(f"jax.distributed.initialize failed: {text[:300]}") from None
    # The CLI is an application, so it may choose the float type for the whole process
    # (asking for the backend starts it: after the device count and distributed set-up).
    dtype = getattr(args, "dtype", None)
    jax.config.update("jax_enable_x64", dtype == "float64" or (dtype is None and jax.default_backend() == "cpu"))
