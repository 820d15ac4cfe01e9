"""What the subcommands share: one-line usage errors, checked argument types (output paths
among them, checked before any work), the plant/controller options every study takes, the
device and process options, starting JAX, and JSON output.

Building the parser imports nothing heavy (no JAX, numpy or matplotlib): `fatjax --help`
and bad options answer at once. The names and defaults are the library's own
(`fatjax._defaults`, which imports nothing)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile

from .. import _defaults
from .._defaults import BASIS_NAMES, CONTROLLER_NAMES, ROBUST_NAMES, SOLVER_NAMES, SYSTEM_NAMES


class UsageError(Exception):
    """Bad command-line input: printed as one line on stderr, exit code 2."""

    def __init__(self, message: str, prog: str = "fatjax"):
        super().__init__(message)
        self.prog = prog


class ArgumentParser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message, self.prog)


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def nonnegative_float(text: str) -> float:
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def _integer(text: str, minimum: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
    return value


def nonnegative_int(text: str) -> int:
    return _integer(text, 0)


def positive_int(text: str) -> int:
    return _integer(text, 1)


# -- Output paths: checked while parsing, so a bad one stops the command before any work.


def _reason(error: OSError) -> str:
    return error.strerror or str(error)


def _nearest_existing(path: str) -> str:
    """`path` or its nearest ancestor that exists."""
    while not os.path.exists(path):
        parent = os.path.dirname(path)
        if parent == path:
            break
        path = parent
    return path


def _probe_folder(folder: str, text: str, verb: str) -> None:
    """Raise unless a new entry can be made in the existing folder `folder`."""
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".fatjax-probe-", dir=folder))
    except OSError as error:
        raise argparse.ArgumentTypeError(f"cannot {verb} {text!r} ({_reason(error)})") from None


def output_dir(text: str) -> str:
    """argparse type: a folder to write into. It may exist (a folder we may write into) or
    not (it is made later, with its parents, so its nearest existing ancestor must be a
    folder we may write into)."""
    if not text:
        raise argparse.ArgumentTypeError("expected a folder, got ''")
    path = os.path.abspath(os.path.expanduser(text))
    if os.path.exists(path):
        if not os.path.isdir(path):
            raise argparse.ArgumentTypeError(f"{text!r} is a file, not a folder")
        _probe_folder(path, text, "write into folder")
        return text
    existing = _nearest_existing(path)
    if not os.path.isdir(existing):
        raise argparse.ArgumentTypeError(f"cannot create folder {text!r}: {existing!r} is a file")
    _probe_folder(existing, text, "create folder")
    return text


def plot_formats() -> dict[str, str]:
    """The file formats matplotlib can save (suffix -> name), without importing pyplot."""
    from matplotlib.backend_bases import FigureCanvasBase

    return FigureCanvasBase.get_supported_filetypes()


def missing_modules(names) -> list[str]:
    """Those of the top-level modules `names` that are not installed (none is imported)."""
    import importlib.util

    return [name for name in names if importlib.util.find_spec(name) is None]


class output_file:
    """argparse type: a file to write. Not a folder; its folder must exist (it is not made:
    a missing one is more often a typo than a wish) and take new files. `plot=True` also
    checks that matplotlib can write the format its suffix names. `formats={"csv": (),
    "parquet": ("pandas", "pyarrow")}` allows only those suffixes, each needing the
    packages named (checked installed, not imported)."""

    def __init__(self, plot: bool = False, formats: dict[str, tuple[str, ...]] | None = None):
        self.plot = plot
        self.formats = formats

    def __call__(self, text: str) -> str:
        if not text:
            raise argparse.ArgumentTypeError("expected a file name, got ''")
        path = os.path.abspath(os.path.expanduser(text))
        if self.formats is not None:
            suffix = os.path.splitext(path)[1].lower().lstrip(".")
            known = ", ".join(f".{name}" for name in self.formats)
            if suffix not in self.formats:
                what = f"suffix .{suffix}" if suffix else "no suffix"
                raise argparse.ArgumentTypeError(f"{text!r} has {what}: use one of {known}")
            missing = missing_modules(self.formats[suffix])
            if missing:
                raise argparse.ArgumentTypeError(
                    f"writing .{suffix} files ({text!r}) needs {' and '.join(missing)}: "
                    f'pip install {" ".join(missing)} (or pip install "fatjax[tables]")'
                )
        if self.plot:
            suffix = os.path.splitext(path)[1].lower().lstrip(".")
            formats = plot_formats()
            if not suffix:
                raise argparse.ArgumentTypeError(f"{text!r} has no suffix to name its format (e.g. {text}.png)")
            if suffix not in formats:
                raise argparse.ArgumentTypeError(
                    f"matplotlib cannot write .{suffix} files ({text!r}); use one of {', '.join(sorted(formats))}"
                )
        if os.path.isdir(path):
            raise argparse.ArgumentTypeError(f"{text!r} is a folder, not a file")
        folder = os.path.dirname(path)
        existing = _nearest_existing(folder)
        if not os.path.isdir(existing):
            raise argparse.ArgumentTypeError(f"cannot write {text!r}: {existing!r} is a file")
        if existing != folder:
            raise argparse.ArgumentTypeError(f"cannot write {text!r}: folder {os.path.dirname(text)!r} does not exist")
        if os.path.exists(path):
            try:
                with open(path, "ab"):
                    pass
            except OSError as error:
                raise argparse.ArgumentTypeError(f"cannot write {text!r} ({_reason(error)})") from None
        else:
            _probe_folder(folder, text, "write")
        return text


# -- Plants and controllers.


def system_setup(name: str):
    """The setup builder of the named system (fatjax.zoo.SETUPS)."""
    from .. import zoo

    return zoo.SETUPS[name]


def add_setup_arguments(parser: argparse.ArgumentParser, *, x0: bool = True, controller: bool = True) -> None:
    """The options that pick a plant and a FAT controller (defaults: the paper's setups)."""
    parser.add_argument("system", choices=sorted(SYSTEM_NAMES), help="which plant")
    if controller:
        parser.add_argument(
            "--controller",
            choices=CONTROLLER_NAMES,
            default="fat",
            help="FAT or a baseline to compare with (default %(default)s)",
        )
    parser.add_argument(
        "--order", type=nonnegative_int, default=_defaults.ORDER, help="basis order N (default %(default)s)"
    )
    parser.add_argument(
        "--basis", choices=BASIS_NAMES, default="polynomial", help="basis family (default %(default)s, the paper's t^i)"
    )
    parser.add_argument("--t1", type=positive_float, default=_defaults.T1, help="final time in s (default %(default)s)")
    if x0:
        parser.add_argument(
            "--x0", type=finite_float, nargs="+", metavar="V", help="initial state (default: the paper's)"
        )
    parser.add_argument(
        "--delta", type=nonnegative_float, default=0.0, help="robust-term bound delta (default 0, the paper's)"
    )
    parser.add_argument("--robust", choices=ROBUST_NAMES, default="sign", help="robust term's shape")
    parser.add_argument(
        "--width", type=positive_float, default=_defaults.WIDTH, help="boundary-layer width for saturation/tanh"
    )
    parser.add_argument(
        "--radius", type=positive_float, help=f"ball radius R in m (rolling-ball only; default {_defaults.RADIUS})"
    )
    parser.add_argument(
        "--params", metavar="FILE", help="controller parameters to use (JSON written by fatjax tune --out)"
    )


def add_solve_arguments(parser, pcoeff: float = _defaults.PCOEFF, icoeff: float = _defaults.ICOEFF) -> None:
    """How each rollout is integrated: the method (unrolled), its tolerances and its step
    control (`pcoeff`, `icoeff`: the command's default, as its Python entry point's). A
    study records them in its configuration, so a resume refuses a changed method."""
    parser.add_argument(
        "--solver",
        choices=SOLVER_NAMES,
        default=_defaults.SOLVER,
        help="explicit Runge-Kutta method, its stages unrolled (default %(default)s)",
    )
    parser.add_argument(
        "--rtol", type=positive_float, default=_defaults.RTOL, help="relative tolerance (default %(default)s)"
    )
    parser.add_argument(
        "--atol", type=positive_float, default=_defaults.ATOL, help="absolute tolerance (default %(default)s)"
    )
    parser.add_argument(
        "--pcoeff",
        type=nonnegative_float,
        default=pcoeff,
        help="the step control's proportional coefficient (default %(default)s; 0 with --icoeff 1 is diffrax's "
        "integral controller, 0.4 with 0.3 a PI controller: fewer steps on a stiff loop)",
    )
    parser.add_argument(
        "--icoeff",
        type=positive_float,
        default=icoeff,
        help="the step control's integral coefficient (default %(default)s)",
    )


def solve_options(args, base):
    """`base` (a `fatjax.SolveOptions`) with the solver, tolerances and step control the
    options name."""
    from ..solvers import make_solver

    return base.replace(
        solver=make_solver(args.solver), rtol=args.rtol, atol=args.atol, pcoeff=args.pcoeff, icoeff=args.icoeff
    )


def setup_from_args(args):
    """Build the `(system, controller, x0, t1)` the options describe."""
    import numpy as np

    from .. import zoo
    from ..basis import make_basis
    from ..robust import make_robust

    options = dict(order=args.order, t1=args.t1, delta=args.delta, robust=make_robust(args.robust, args.width))
    if args.radius is not None:
        if args.system != "rolling-ball":
            raise UsageError("--radius applies only to rolling-ball")
        options["radius"] = args.radius
    # A state basis is sized by the plant: the setup's plant first, then its basis.
    plant = system_setup(args.system)(**options).system
    setup = system_setup(args.system)(**options, basis=make_basis(args.basis, args.order, args.t1, plant))
    x0 = getattr(args, "x0", None)
    if x0 is not None:
        m = setup.system.state_dim
        if len(x0) != m:
            names = ", ".join(setup.system.state_names)
            raise UsageError(f"--x0 takes {m} numbers for {args.system} ({names}), got {len(x0)}")
        setup = setup._replace(x0=np.asarray(x0, dtype=float))
    setup = setup._replace(controller=zoo.controller(getattr(args, "controller", "fat"), setup))
    if getattr(args, "params", None) is not None:
        from ..tune import load_params

        setup = setup._replace(controller=load_params(args.params, setup.controller, setup.system))
    return setup


# -- Devices, processes, and starting JAX.


class MachineError(Exception):
    """JAX could not start as asked (e.g. no coordinator): one line on stderr, exit code 1."""


def host_port(text: str) -> str:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT (e.g. 10.0.0.1:1234), got {text!r}")
    return text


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


def shares_processes(args) -> bool:
    """Whether the command joins a study of several processes (`jax.distributed`)."""
    return getattr(args, "distributed", False) or getattr(args, "coordinator", None) is not None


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
            print(f"fatjax: compilation cache off: cannot write {where!r} ({_reason(error)})", file=sys.stderr)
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


# -- Output.


def print_json(value) -> None:
    from ..export import jsonable  # here, not at the top: --help loads no numpy

    json.dump(jsonable(value), sys.stdout, indent=2)
    sys.stdout.write("\n")
