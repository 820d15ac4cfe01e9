"""How a command fails: which errors are the user's (one line on stderr, exit code 2) and
which are not (the machine's: one line, exit code 1; fatjax's own bugs: the traceback and a
request to report it, exit code 1).

The user's errors are the parser's (`UsageError`, argparse through `ArgumentParser`) and
the library's checks of the values it was given. Those are told apart from a bug by where
they come from, not by their type: fatjax checks its arguments with `raise ValueError(...)`
or `raise TypeError(...)` statements of its own (`fatjax._checks` and at each call, eagerly,
before anything compiles), while a bug surfaces as an error that Python, NumPy or JAX raises
inside fatjax (a shape that does not broadcast, a call with the wrong arguments), which no
`raise` statement of fatjax's wrote. So a `ValueError`/`TypeError` is the user's exactly
when the innermost frame of its traceback is a `raise` statement in a fatjax module.

Building the parser imports nothing heavy: this module imports only the standard library."""

from __future__ import annotations

import argparse
import dis
import functools


class UsageError(Exception):
    """Bad command-line input: printed as one line on stderr, exit code 2, after `prog`
    (default: the command's)."""

    def __init__(self, message: str, prog: str | None = None):
        super().__init__(message)
        self.prog = prog


class ArgumentParser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message, self.prog)


class MachineError(Exception):
    """JAX could not start as asked (e.g. no coordinator): one line on stderr, exit code 1."""


def raised_by_a_check(error: BaseException) -> bool:
    """Whether `error` comes from one of fatjax's own checks: a `raise` statement in a
    fatjax module is the innermost frame of its traceback (see the module docstring)."""
    tb = error.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    module = tb.tb_frame.f_globals.get("__name__", "")
    if module != "fatjax" and not module.startswith("fatjax."):
        return False
    return _opnames(tb.tb_frame.f_code).get(tb.tb_lasti) == "RAISE_VARARGS"


@functools.lru_cache(maxsize=256)
def _opnames(code) -> dict[int, str]:
    return {instruction.offset: instruction.opname for instruction in dis.get_instructions(code)}


def os_reason(error: OSError) -> str:
    """What an `OSError` says went wrong, without its errno."""
    return error.strerror or str(error)


def internal_error_line(error: BaseException) -> str:
    """The line after an internal error's traceback."""
    return (
        f"internal error: {type(error).__name__}: {error}. This is a bug in fatjax, not in the command: "
        "please report it with the command line and the traceback above"
    )
