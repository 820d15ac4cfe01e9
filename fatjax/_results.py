"""`RESULTS`: how a rollout ended, as a typed enumeration (diffrax's, plus one code).

diffrax reports how a solve ended (`successful`, `max_steps_reached`, ...). A closed loop
can also "succeed" as a solve while a state or input went to NaN or inf, which no
statistic may count: `RESULTS.non_finite` names that. Codes are diffrax's codes (the
subclass keeps its parent's numbering), so a code stored in a study folder means the
same thing whichever enumeration wrote it.
"""

from __future__ import annotations

import diffrax
import numpy as np

__all__ = ["RESULTS", "is_successful", "result_code", "result_name"]


class RESULTS(diffrax.RESULTS):  # pyright: ignore[reportGeneralTypeIssues]
    non_finite = (
        "A state, input or controller state became NaN or inf although the solver "
        "reported success. Try a smaller tolerance, a shorter t1 or smaller gains."
    )


# Code -> name, read once from the enumeration (equinox keeps no public table of names).
_NAMES = {int(item._value): name for name, item in RESULTS._name_to_item.items()}


def result_code(result) -> np.ndarray:
    """The integer code(s) of a `RESULTS` item (batched or not) or of an array of codes."""
    # An enumeration item keeps its code in `_value`; equinox has no public accessor.
    return np.asarray(getattr(result, "_value", result))


def result_name(result) -> str:
    """The name of one outcome (`"successful"`, `"max_steps_reached"`, `"non_finite"`,
    ...), from a `RESULTS` item or its integer code."""
    code = int(result_code(result))
    return _NAMES.get(code, f"unknown({code})")


def is_successful(result) -> np.ndarray:
    """Whether each outcome is `RESULTS.successful`, from `RESULTS` items or the integer
    codes a study keeps: on host, what `Rollout.successful` says on device."""
    return result_code(result) == _SUCCESSFUL


_SUCCESSFUL = int(result_code(RESULTS.successful))
