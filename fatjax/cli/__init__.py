"""The `fatjax` command. Each subcommand is a module here with `add_parser` and `run`; only
the chosen one is imported, so `fatjax --help` answers without loading JAX."""

from __future__ import annotations

import importlib
import os
import signal
import sys
import traceback
import warnings

from ._errors import ArgumentParser, MachineError, UsageError, internal_error_line, os_reason, raised_by_a_check
from ._machine import check_machine_arguments, shares_processes
from ._startup import before_imports, start_jax

# name -> one-line summary for `fatjax --help` (each module's parser has its own help).
COMMANDS = {
    "paper": "reproduce the paper's Figs. 2 and 4 and check its claims",
    "simulate": "simulate one closed loop",
    "check": "Lie-bracket accessibility rank of a plant at a state",
    "compare": "FAT against the baselines on one batch of initial states",
    "montecarlo": "a Monte-Carlo stability study over many initial conditions",
    "tune": "tune a controller's gains by gradient descent on a closed-loop cost",
    "worst-case": "search the default box for the initial state with the largest final error",
    "rare": "the probability of a rare failure, far below what a study can see",
}
STUDIES = ("montecarlo", "compare", "worst-case", "rare")  # commands whose --out DIR keeps finished chunks and resumes


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C raises KeyboardInterrupt, so that both stop the same way
    (what is finished stays on disk; `except Exception` does not swallow either)."""


def _terminate(signum, frame):
    raise Terminated()


def _command(argv: list[str]) -> str | None:
    """The subcommand named on the command line (the first word that is one)."""
    return next((word for word in argv if word in COMMANDS), None)


def _parser(command: str | None) -> tuple[ArgumentParser, object]:
    parser = ArgumentParser(
        prog="fatjax", description="Simulate, study and tune the FAT controller for nonholonomic robots."
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=ArgumentParser)
    module = None
    for name, summary in COMMANDS.items():
        if name == command:
            module = importlib.import_module(f".{name.replace('-', '_')}", __name__)  # worst-case: worst_case
            module.add_parser(subparsers)
        else:
            subparsers.add_parser(name, help=summary, add_help=False)
    return parser, module


def _what_was_kept(args, *, failed: bool = False) -> str:
    """What a command stopped before its end leaves (`failed`: by an error, where a study
    without --out has nothing to say)."""
    out, checkpoint = getattr(args, "out", None), getattr(args, "checkpoint", None)
    if args.command in STUDIES:
        if out:
            return f"finished chunks are in {out}: run the same command again to resume"
        return "" if failed else "nothing was kept (with --out DIR a study keeps its finished chunks and resumes)"
    if checkpoint:
        again = "again" if getattr(args, "resume", False) else "with --resume"
        return f"the best parameters so far are in {checkpoint}: run the same command {again} to go on from there"
    return ""


def main(argv=None) -> int:
    """Run `fatjax ARGS`; returns the exit code. From the command line (`argv=None`) it owns
    the process: one JAX CPU device per core and the persistent compilation cache, and it
    ends the process itself. Called with `argv` from Python, it leaves those as they are
    (it still turns on float64)."""
    owns_process = argv is None
    code, args = _run(sys.argv[1:] if owns_process else list(argv), owns_process)
    if owns_process and not shares_processes(args):
        # The interpreter's teardown (JAX's client, its thread pools, every object) is a
        # noticeable part of a short command's wait, and nothing a finished command wrote
        # depends on it; a study of several processes keeps it, as jax.distributed shuts
        # down there.
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)
    return code


def _run(argv: list[str], owns_process: bool):
    """`(exit code, parsed arguments or None)` of `fatjax ARGV`: 0 done; 2 the user's
    arguments are wrong (one line); 1 the machine failed (one line) or fatjax has a bug (its
    traceback); 130 and 143 interrupted and terminated (`_errors` says how the user's errors are told
    apart from bugs)."""
    if owns_process:
        before_imports()
        # A warning (e.g. a damaged chunk file computed again) is one line, like an error.
        warnings.formatwarning = lambda message, category, *_, **__: f"fatjax: warning: {message}\n"
    previous = None
    args = None
    try:
        previous = signal.signal(signal.SIGTERM, _terminate)
    except ValueError:  # not the main thread: no handler
        pass
    try:
        parser, module = _parser(_command(argv))
        args = parser.parse_args(argv)
        check_machine_arguments(args)
        start_jax(args, defaults=owns_process)
        return module.run(args) or 0, args
    except UsageError as error:
        print(f"{error.prog or _prog(args)}: error: {error}", file=sys.stderr)
        return 2, args
    except (ValueError, TypeError) as error:
        if not raised_by_a_check(error):
            return _internal_error(error, args), args
        print(f"{_prog(args)}: error: {error}", file=sys.stderr)
        return 2, args
    except MachineError as error:
        print(f"{_prog(args)}: error: {error}", file=sys.stderr)
        return 1, args
    except OSError as error:  # the machine, not the input: a full disk, a folder gone, ...
        print(f"{_prog(args)}: error: {_os_error(error, args)}", file=sys.stderr)
        return 1, args
    except KeyboardInterrupt as stop:
        terminated = isinstance(stop, Terminated)
        kept = "" if args is None else _what_was_kept(args)
        print(f"fatjax: {'terminated' if terminated else 'interrupted'}{'; ' + kept if kept else ''}", file=sys.stderr)
        return (143 if terminated else 130), args
    except Exception as error:  # noqa: BLE001 - every other error is a bug: its traceback, and a line
        return _internal_error(error, args), args
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _prog(args) -> str:
    return "fatjax" if args is None else f"fatjax {args.command}"


def _os_error(error: OSError, args) -> str:
    """What failed, and what of the work is kept (a study's folder resumes)."""
    where = f" ({error.filename})" if error.filename else ""
    kept = "" if args is None else _what_was_kept(args, failed=True)
    return f"{os_reason(error)}{where}" + (f"; {kept}" if kept else "")


def _internal_error(error: BaseException, args) -> int:
    traceback.print_exception(error, file=sys.stderr)
    print(f"{_prog(args)}: {internal_error_line(error)}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
