"""The numba baseline's Runge-Kutta steps, written out from diffrax's tableaus as numba
source: each step stage by stage with its coefficients as literals, as one writes a method by
hand. The coefficients are data (benchmarks/tableaus.json, which `python
benchmarks/_tableaus.py` writes from diffrax and tests/test_benchmarks.py checks), so that the
numba process imports neither diffrax nor JAX; `source()` turns them into the module that
numba_baseline.py compiles and caches. Imports diffrax only to write the data.
"""

from __future__ import annotations

import json
import os

SYSTEMS = ("unicycle", "rolling-ball")
METHODS = ("tsit5", "dopri8")
FIELDS = {"unicycle": "_unicycle_field", "rolling-ball": "_ball_field"}  # numba_baseline's closed loops
SHORT = {"unicycle": "unicycle", "rolling-ball": "ball"}
OUT = "finals, errors, steps, accepted, success"  # what each member's loop writes
DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "tableaus.json")


def kind_name(method: str, system: str) -> str:
    """How the generated functions name `method` on `system` (`_solve_{kind}`)."""
    return f"{method}_{SHORT[system]}"


def from_diffrax(name: str) -> dict:
    """`a` (square, zero first row), `c` (with the first stage's 0), `b_error` and the error
    order of a diffrax method whose last stage is taken at the solution."""
    import diffrax
    import numpy as np

    method = {"tsit5": diffrax.Tsit5, "dopri8": diffrax.Dopri8}[name]()
    tableau = method.tableau
    stages = len(tableau.c) + 1
    a = np.zeros((stages, stages))
    for i, row in enumerate(tableau.a_lower):
        a[i + 1, : len(row)] = row
    # First same as last: the last stage is the field at the solution, which the next step reuses.
    assert tableau.fsal and np.array_equal(a[-1, :-1], np.asarray(tableau.b_sol)[:-1]), name
    b_error, order = [float(b) for b in tableau.b_error], float(method.error_order(None))
    return {"a": a.tolist(), "c": [0.0, *map(float, tableau.c)], "b_error": b_error, "error_order": order}


def load() -> dict:
    with open(DATA) as file:
        return json.load(file)


def _step(name: str, tableau: dict, system: str) -> str:
    """One step on a closed loop: stages (each `f dt`) into `k`, the candidate into `stage`, its field into `f_new`."""
    a, c, field = tableau["a"], tableau["c"], FIELDS[system]
    stages = len(a)
    lines = [
        '@numba.njit(inline="always", **_JIT)',
        f"def _{kind_name(name, system)}_step(t, dt, y, f, k, stage, f_new):",
        "    for i in range(y.shape[0]):",
        "        k[0, i] = f[i] * dt",
    ]
    for s in range(1, stages):
        terms = " + ".join(f"{a[s][j]!r} * k[{j}, i]" for j in range(s) if a[s][j] != 0.0)
        if s > 1:
            lines += ["    for i in range(y.shape[0]):", f"        k[{s - 1}, i] *= dt"]
        lines.append(f"        stage[i] = y[i] + ({terms})")
        lines.append(f"    {field}(t + {c[s]!r} * dt, stage, {'f_new' if s == stages - 1 else f'k[{s}]'})")
    lines += ["    for i in range(y.shape[0]):", f"        k[{stages - 1}, i] = f_new[i] * dt"]
    return "\n".join(lines)


def _error(name: str, tableau: dict) -> str:
    terms = " + ".join(f"{b!r} * k[{j}, i]" for j, b in enumerate(tableau["b_error"]) if b != 0.0)
    return f'@numba.njit(inline="always", **_JIT)\ndef _{name}_error(k, i):\n    return {terms}'


def _entry(name: str, system: str) -> str:
    """The parallel loop over members of one method on one closed loop: a program of its own,
    as if written alone, which numba caches on disk."""
    kind = kind_name(name, system)
    return (
        "@numba.njit(parallel=True, **_JIT)\n"
        f"def _solve_{kind}(stages, control, angles, x0s, t1, t1_floor, rtol, atol, max_steps, {OUT}):\n"
        "    for member in numba.prange(x0s.shape[0]):\n"
        "        y = np.empty(x0s.shape[1] * 4)\n"
        f"        n, taken, reached = _solve_member({FIELDS[system]}, _{kind}_step, _{name}_error, stages, control,\n"
        "                                          x0s[member], t1, t1_floor, rtol, atol, max_steps, y)\n"
        f"        _record(member, y, n, taken, reached, angles, {OUT})"
    )


def source(tableaus: dict) -> str:
    """The generated module: every method's error estimate, its step on each closed loop, and
    each pair's loop over members. It reads `numba`, `np`, `_JIT`, the fields, `_solve_member`
    and `_record` from the globals numba_baseline gives it."""
    parts = [_error(name, tableaus[name]) for name in METHODS]
    parts += [_step(name, tableaus[name], system) for name in METHODS for system in SYSTEMS]
    parts += [_entry(name, system) for name in METHODS for system in SYSTEMS]
    return "\n\n\n".join(parts) + "\n"


if __name__ == "__main__":
    with open(DATA, "w") as file:  # a method a line
        file.write("{\n" + ",\n".join(f"{json.dumps(n)}: {json.dumps(from_diffrax(n))}" for n in METHODS) + "\n}\n")
