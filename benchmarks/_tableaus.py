"""The stages of benchmarks/numba_baseline.py's Runge-Kutta steps, written out from
diffrax's tableaus as numba source: each step stage by stage with its coefficients as
literals, as one writes a method by hand. numba_baseline.py holds the generated block
(between the markers), so that it runs without importing diffrax and numba caches it on
disk; `python benchmarks/numba_baseline.py --write-steps` rewrites it, and
tests/test_benchmarks.py checks that it is current. Needs diffrax and numpy, not numba.
"""

from __future__ import annotations

import ast

import numpy as np

SYSTEMS = ("unicycle", "rolling-ball")
METHODS = ("tsit5", "dopri8")
FIELDS = {"unicycle": "_unicycle_field", "rolling-ball": "_ball_field"}  # numba_baseline's closed loops
SHORT = {"unicycle": "unicycle", "rolling-ball": "ball"}  # in the generated functions' names
KINDS = tuple((name, system) for name in METHODS for system in SYSTEMS)  # the generated steps
BEGIN, END = "# BEGIN " + "GENERATED STEPS\n", "# END " + "GENERATED STEPS"  # the block's markers


def kind_name(method_name: str, system: str) -> str:
    """`method_name` on `system` as the generated functions name it (`_{kind}_step`, `_solve_{kind}`)."""
    return f"{method_name}_{SHORT[system]}"


def _method(name: str):
    import diffrax

    return {"tsit5": diffrax.Tsit5, "dopri8": diffrax.Dopri8}[name]()


def _tableau(method):
    """`(a, c, b_error, error order)` of a diffrax method, `a` square with a zero first
    row, `c` with the first stage's 0: what the generated steps are written from."""
    tableau = method.tableau
    stages = len(tableau.c) + 1
    a = np.zeros((stages, stages))
    for i, row in enumerate(tableau.a_lower):
        a[i + 1, : len(row)] = row
    # The last row of a is the solution's weights (first same as last): the last stage is
    # the field at the solution, which the next step reuses.
    assert tableau.fsal and np.array_equal(a[-1, :-1], np.asarray(tableau.b_sol)[:-1]), method
    c = np.concatenate([[0.0], np.asarray(tableau.c, dtype=float)])
    return a, c, np.asarray(tableau.b_error, dtype=float), float(method.error_order(None))


def _step_source(method_name: str, system: str) -> str:
    """numba source of one step of a method on a closed loop, its stages written out with
    the tableau's coefficients as literals, as one would write them by hand: the stages
    (each `f dt`) into `k`, the candidate `y1` into `stage`, its field into `f_new`."""
    a, c, _, _ = _tableau(_method(method_name))
    field, stages = FIELDS[system], a.shape[0]
    lines = [
        '@numba.njit(inline="always", **_JIT)',
        f"def _{kind_name(method_name, system)}_step(t, dt, y, f, k, stage, f_new):",
        "    for i in range(y.shape[0]):",
        "        k[0, i] = f[i] * dt",
    ]
    for s in range(1, stages):
        terms = " + ".join(f"{float(a[s, j])!r} * k[{j}, i]" for j in range(s) if a[s, j] != 0.0)
        if s > 1:
            lines += ["    for i in range(y.shape[0]):", f"        k[{s - 1}, i] *= dt"]
        lines.append(f"        stage[i] = y[i] + ({terms})")
        target = "f_new" if s == stages - 1 else f"k[{s}]"
        lines.append(f"    {field}(t + {float(c[s])!r} * dt, stage, {target})")
    lines += ["    for i in range(y.shape[0]):", f"        k[{stages - 1}, i] = f_new[i] * dt"]
    return "\n".join(lines)


def _error_source(method_name: str) -> str:
    """numba source of a method's error estimate of component `i`, `sum_j b_error_j k_ji`."""
    _, _, b_error, _ = _tableau(_method(method_name))
    terms = " + ".join(f"{float(b)!r} * k[{j}, i]" for j, b in enumerate(b_error) if b != 0.0)
    return f'@numba.njit(inline="always", **_JIT)\ndef _{method_name}_error(k, i):\n    return {terms}'


def _entry_source(method_name: str, system: str) -> str:
    """numba source of the parallel loop over members of one method on one closed loop:
    its step and error estimate named as globals, so that numba compiles the pair as one
    program of its own (as if written alone) and caches it on disk."""
    name = kind_name(method_name, system)
    return "\n".join(
        [
            "@numba.njit(parallel=True, **_JIT)",
            f"def _solve_{name}(",
            "    stages, control, angles, x0s, t1, t1_floor, rtol, atol, max_steps,",
            "    finals, errors, steps, accepted, success,",
            "):",
            "    for member in numba.prange(x0s.shape[0]):",
            "        y = np.empty(x0s.shape[1] * 4)",
            "        n, taken, reached = _solve_member(",
            f"            {FIELDS[system]}, _{name}_step, _{method_name}_error, stages, control, x0s[member], t1,",
            "            t1_floor, rtol, atol, max_steps, y",
            "        )",
            "        _record(member, y, n, taken, reached, angles, finals, errors, steps, accepted, success)",
        ]
    )


def generated_steps() -> str:
    """The block between the markers below, as the tableaus give it: every method's error
    estimate, its step on every closed loop, and the loop over members of each pair."""
    constants = [
        f"STAGES = {{{', '.join(f'{name!r}: {len(_method(name).tableau.c) + 1}' for name in METHODS)}}}",
        f"ERROR_ORDERS = {{{', '.join(f'{name!r}: {_tableau(_method(name))[3]!r}' for name in METHODS)}}}",
    ]
    parts = ["\n".join(constants), *(_error_source(name) for name in METHODS)]
    parts += [_step_source(name, system) for name, system in KINDS]
    parts += [_entry_source(name, system) for name, system in KINDS]
    return "\n\n\n".join(parts) + "\n"


def generated_block(path: str) -> str:
    """The generated block of `path` (benchmarks/numba_baseline.py) as it stands."""
    with open(path) as file:
        return file.read().split(BEGIN, 1)[1].split(END, 1)[0]


def is_current(path: str) -> bool:
    """Whether `path`'s block is what the tableaus give, compared as syntax trees (the
    formatter rewraps the generated lines)."""
    return ast.dump(ast.parse(generated_block(path))) == ast.dump(ast.parse(generated_steps()))


def write(path: str) -> None:
    """Rewrite `path`'s generated block from diffrax's tableaus."""
    with open(path) as file:
        head, rest = file.read().split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    with open(path, "w") as file:
        file.write(f"{head}{BEGIN}{generated_steps()}{END}{tail}")
