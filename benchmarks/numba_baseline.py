"""A hand-written numba baseline: the paper's unicycle closed loop (Fig. 2's controller,
N = 2, t1 = 10 s) and an adaptive Tsit5, compiled by numba, one member per thread.

    python benchmarks/numba_baseline.py [--n N] [--seed S] [--threads T] [--json]

The strongest CPU peer we could write for `fatjax.montecarlo`: no Python in the loop, no
batching overhead, scalar float64 code that LLVM compiles for this CPU. What it solves:

- the closed loop of eqs. (11)-(13), (18), (20)-(22) with Fig. 2's gains,
  `u* = -K(t) x - psi(t) @ dhat`, `K(t) = diag(5, 5, e^(t + 0.5) / 50)`,
  `psi = (1, t, t^2)`, `u = G^T u*` (the unicycle's closed-form `G*`, W = I),
  `x' = G u = G G^T u*`, `dhat' = psi x^T` (Gamma = 1, delta = 0), from `dhat(0) = 0`:
  the same equations as `fatjax.paper.unicycle()` and tests/reference.py;
- by Tsit5 with diffrax's tableau (`diffrax.Tsit5.tableau`, written out below as
  constants and checked against diffrax by `check_tableau`), its error estimate
  (`b_error`), first-same-as-last reuse of the last stage;
- with diffrax's `PIDController` defaults (pcoeff = 0, icoeff = 1, dcoeff = 0, i.e. an
  I controller; safety 0.9, factors clipped to [0.2, 10], at most 0.9 after a reject,
  error order 5), `rtol = 1e-6`, `atol = 1e-8`, the RMS norm over the whole augmented state
  `(x, dhat)` of `error / (atol + rtol max(|y0|, |y1|))`, diffrax's clipping of the last
  step to `t1` (within 100 ULPs), and the first step diffrax takes: `dt0 = 0.01`, fixed.
  (fatjax passes `dt0=None`, but diffrax 0.7.2's heuristic `_select_initial_step` sees a
  `WrapTerm`, not an `ODETerm`, and returns 0.01; checked step by step against diffrax.)
- per member, what `fatjax.montecarlo` reduces a member to: the final state, the number
  of steps (attempted, as diffrax's `num_steps`), success (reached t1 within
  `max_steps` = 20,000, finite), and whether `max_j |error_j(x(t1))| < tol` (tol 1e-2),
  the heading wrapped into [-pi, pi) as `AbstractSystem.error` does.
  It does less than fatjax does: no save grid, no dense output, no settling time or peaks.

Members run in a `numba.prange` loop (`parallel=True`): one member per thread at a time,
all threads (numba's default: one per core). The initial states are the ones
`fatjax.montecarlo`'s default sampler draws (uniform on the unicycle's default box, member
`i` from `fold_in(key(seed), i)`), drawn with JAX by `fatjax.initial_states`, so the
numbers agree member by member. Compiled functions are cached on disk (`cache=True`, in
benchmarks/__pycache__ or `NUMBA_CACHE_DIR`): a second process loads them instead of
compiling. IEEE arithmetic (no fastmath).

Run alone it prints what `fatjax montecarlo unicycle --n N --json` prints about the
statistics (converged fraction, final-error quantiles, steps) and a breakdown of the
whole process's time (imports, drawing, compile or cache load, run).
"""

from __future__ import annotations

import time

_START = time.perf_counter()

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402

_NUMBA_IMPORTED = time.perf_counter()

T1, RTOL, ATOL, TOL, MAX_STEPS = 10.0, 1e-6, 1e-8, 1e-2, 20_000
DIM = 12  # (x, y, theta) and dhat (3 basis functions x 3 states, row i = psi_i)

# Fig. 2's gain K(t) = a + b exp(t + t0).
GAIN_A0, GAIN_A1, GAIN_B2, GAIN_T0 = 5.0, 5.0, 1 / 50, 0.5

# diffrax.Tsit5.tableau (diffrax 0.7.2), to the last digit.
C1, C2, C3, C4, C5, C6 = 0.161, 0.327, 0.9, 0.9800255409045097, 1.0, 1.0
A10 = 0.161
A20, A21 = -0.008480655492356989, 0.335480655492357
A30, A31, A32 = 2.8971530571054935, -6.359448489975075, 4.3622954328695815
A40, A41, A42, A43 = 5.325864828439257, -11.748883564062828, 7.4955393428898365, -0.09249506636175525
A50, A51, A52, A53, A54 = (
    5.86145544294642,
    -12.92096931784711,
    8.159367898576159,
    -0.071584973281401,
    -0.028269050394068383,
)
A60, A61, A62, A63, A64, A65 = (
    0.09646076681806523,
    0.01,
    0.4798896504144996,
    1.379008574103742,
    -3.290069515436081,
    2.324710524099774,
)
E0, E1, E2, E3, E4, E5, E6 = (
    0.0017800110522257773,
    0.0008164344596567463,
    -0.007880878010261994,
    0.1447110071732629,
    -0.5823571654525552,
    0.45808210592918686,
    -0.015151515151515152,
)
# diffrax's PIDController defaults, and Tsit5's error order (its order, 5).
SAFETY, FACTOR_MIN, FACTOR_MAX, EXPONENT = 0.9, 0.2, 10.0, 1 / 5
# The first step diffrax takes with dt0=None: its `_select_initial_step` returns a fixed 0.01
# for any term that is not an `ODETerm`, and diffeqsolve hands it a `WrapTerm` (diffrax 0.7.2).
DT0 = 0.01

_JIT = dict(cache=True, error_model="numpy")  # numpy's error model: 1 / 0 is inf, as in JAX


def check_tableau() -> float:
    """The largest difference between the constants above and `diffrax.Tsit5.tableau`."""
    import diffrax

    tableau = diffrax.Tsit5.tableau
    mine = (
        [C1, C2, C3, C4, C5, C6],
        [A10, A20, A21, A30, A31, A32, A40, A41, A42, A43, A50, A51, A52, A53, A54],
        [A60, A61, A62, A63, A64, A65],
        [E0, E1, E2, E3, E4, E5, E6],
    )
    theirs = (
        list(tableau.c),
        [a for row in tableau.a_lower[:-1] for a in row],
        list(tableau.a_lower[-1]),
        list(tableau.b_error),
    )
    return max(float(np.max(np.abs(np.subtract(a, b)))) for a, b in zip(mine, theirs))


@numba.njit(inline="always", **_JIT)
def field(t, y, out):
    """The closed loop's right-hand side at `(t, y)`, `y = (x, dhat.ravel())`, into `out`."""
    x0, x1, x2 = y[0], y[1], y[2]
    p2 = t * t  # psi = (1, t, t^2), fatjax's running product
    k2 = GAIN_B2 * math.exp(t + GAIN_T0)
    u0 = -GAIN_A0 * x0 - (y[3] + t * y[6] + p2 * y[9])
    u1 = -GAIN_A1 * x1 - (y[4] + t * y[7] + p2 * y[10])
    u2 = -k2 * x2 - (y[5] + t * y[8] + p2 * y[11])
    c, s = math.cos(x2), math.sin(x2)
    v = c * u0 + s * u1  # u = G^T u* = (v, omega = u2)
    out[0] = c * v
    out[1] = s * v
    out[2] = u2
    out[3] = x0
    out[4] = x1
    out[5] = x2
    out[6] = t * x0
    out[7] = t * x1
    out[8] = t * x2
    out[9] = p2 * x0
    out[10] = p2 * x1
    out[11] = p2 * x2


@numba.njit(**_JIT)
def solve_member(x0, t1, t1_floor, rtol, atol, max_steps, y):
    """One member from `(x0, dhat = 0)` at t = 0 to `t1`: the final augmented state into `y`;
    returns `(num_steps, num_accepted, reached_t1)`."""
    k = np.empty((7, DIM))
    stage = np.empty(DIM)
    f = np.empty(DIM)
    f_new = np.empty(DIM)
    for i in range(DIM):
        y[i] = 0.0
    for i in range(3):
        y[i] = x0[i]
    tprev = 0.0
    field(tprev, y, f)
    tnext = min(tprev + DT0, t1)
    steps, accepted = 0, 0
    while tprev < t1 and steps < max_steps:
        dt = tnext - tprev
        # f holds the field at (tprev, y): computed above, or the last accepted step's last stage.
        for i in range(DIM):
            k[0, i] = f[i] * dt
        for i in range(DIM):
            stage[i] = y[i] + A10 * k[0, i]
        field(tprev + C1 * dt, stage, k[1])
        for i in range(DIM):
            k[1, i] *= dt
            stage[i] = y[i] + (A20 * k[0, i] + A21 * k[1, i])
        field(tprev + C2 * dt, stage, k[2])
        for i in range(DIM):
            k[2, i] *= dt
            stage[i] = y[i] + (A30 * k[0, i] + A31 * k[1, i] + A32 * k[2, i])
        field(tprev + C3 * dt, stage, k[3])
        for i in range(DIM):
            k[3, i] *= dt
            stage[i] = y[i] + (A40 * k[0, i] + A41 * k[1, i] + A42 * k[2, i] + A43 * k[3, i])
        field(tprev + C4 * dt, stage, k[4])
        for i in range(DIM):
            k[4, i] *= dt
            stage[i] = y[i] + (A50 * k[0, i] + A51 * k[1, i] + A52 * k[2, i] + A53 * k[3, i] + A54 * k[4, i])
        field(tprev + C5 * dt, stage, k[5])
        for i in range(DIM):
            k[5, i] *= dt
            stage[i] = y[i] + (
                A60 * k[0, i] + A61 * k[1, i] + A62 * k[2, i] + A63 * k[3, i] + A64 * k[4, i] + A65 * k[5, i]
            )
        field(tprev + C6 * dt, stage, f_new)  # the field at the candidate y1 (FSAL)
        # diffrax's scale: where a leaf of y1 (x, or dhat) has a nan, that leaf's y0 instead.
        nan_x, nan_dhat = False, False
        for i in range(DIM):
            if math.isnan(stage[i]):
                if i < 3:
                    nan_x = True
                else:
                    nan_dhat = True
        total = 0.0
        for i in range(DIM):
            k6 = f_new[i] * dt
            e = E0 * k[0, i] + E1 * k[1, i] + E2 * k[2, i] + E3 * k[3, i] + E4 * k[4, i] + E5 * k[5, i] + E6 * k6
            if math.isnan(e):
                e = math.inf
            y1 = y[i] if (nan_x if i < 3 else nan_dhat) else stage[i]
            total += (e / (atol + max(abs(y[i]), abs(y1)) * rtol)) ** 2
        scaled_error = math.sqrt(total / DIM)
        keep = scaled_error < 1.0
        factor = SAFETY * (1.0 / scaled_error) ** EXPONENT
        if keep:
            factor = min(max(factor, 1.0), FACTOR_MAX)
        else:
            factor = min(max(factor, FACTOR_MIN), SAFETY)
        new_dt = dt * factor
        steps += 1
        if keep:
            accepted += 1
            for i in range(DIM):
                y[i] = stage[i]
                f[i] = f_new[i]
            tprev = tnext
        tprev = min(tprev, t1)
        tnext = tprev + new_dt
        if tnext > t1_floor:  # diffrax's _clip_to_end
            tnext = t1 if keep else tprev + 0.5 * (t1 - tprev)
    return steps, accepted, tprev >= t1


@numba.njit(inline="always", **_JIT)
def _wrap_angle(angle):
    """`fatjax.wrap_angle`: into [-pi, pi), angles already there returned exactly."""
    if -math.pi <= angle < math.pi:
        return angle
    return (angle + math.pi) % (2 * math.pi) - math.pi


@numba.njit(parallel=True, **_JIT)
def solve_members(x0s, t1, t1_floor, rtol, atol, max_steps, tol, finals, steps, accepted, success, converged):
    """Every member (rows of `x0s`), in parallel over members: outputs into the arrays."""
    for member in numba.prange(x0s.shape[0]):
        y = np.empty(DIM)
        n, a, reached = solve_member(x0s[member], t1, t1_floor, rtol, atol, max_steps, y)
        finite = True
        for i in range(DIM):
            finite = finite and math.isfinite(y[i])
        for i in range(3):
            finals[member, i] = y[i]
        steps[member] = n
        accepted[member] = a
        success[member] = reached and finite
        error = max(abs(y[0]), abs(y[1]), abs(_wrap_angle(y[2])))
        converged[member] = reached and finite and error < tol


def _floor(t1: float, ulps: int = 100) -> float:
    """`t1` less 100 ULPs: where diffrax rounds the next step's end to `t1`."""
    for _ in range(ulps):
        t1 = float(np.nextafter(t1, -np.inf))
    return t1


def solve(x0s, *, t1=T1, rtol=RTOL, atol=ATOL, tol=TOL, max_steps=MAX_STEPS) -> dict:
    """Every member of `x0s` (shape `(n, 3)`): final states, steps, success, converged."""
    x0s = np.ascontiguousarray(x0s, dtype=np.float64)
    n = x0s.shape[0]
    out = dict(
        final_state=np.empty((n, 3)),
        num_steps=np.empty(n, np.int64),
        num_accepted_steps=np.empty(n, np.int64),
        successful=np.empty(n, np.bool_),
        converged=np.empty(n, np.bool_),
    )
    solve_members(
        x0s,
        float(t1),
        _floor(float(t1)),
        float(rtol),
        float(atol),
        int(max_steps),
        float(tol),
        out["final_state"],
        out["num_steps"],
        out["num_accepted_steps"],
        out["successful"],
        out["converged"],
    )
    return out


def cache_state() -> dict:
    """Whether the last `solve_members` call compiled or loaded from numba's cache."""
    stats = solve_members.stats
    return {"cache_hits": sum(stats.cache_hits.values()), "cache_misses": sum(stats.cache_misses.values())}


def statistics(out: dict, tol: float = TOL) -> dict:
    """What `fatjax.statistics.summary(result)` says about these members (see `_common.unicycle_statistics`)."""
    return _shared().unicycle_statistics(out["final_state"], out["successful"], out["num_steps"], tol, out["converged"])


def _shared():
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    return importlib.import_module("_common")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20_000, help="members (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="root random seed, as fatjax's --seed")
    parser.add_argument("--threads", type=int, help="numba threads (default: numba's, one per core)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.threads:
        numba.set_num_threads(args.threads)
    import jax

    jax.config.update("jax_enable_x64", True)
    import fatjax  # noqa: F401  (for the draw; timed as an import)

    imported = time.perf_counter()
    x0s = _shared().draw_unicycle_x0s(args.n, args.seed)
    drawn = time.perf_counter()
    solve(x0s[:1])  # compile (or load from the cache) on one member
    compiled = time.perf_counter()
    out = solve(x0s)
    done = time.perf_counter()
    threads = numba.get_num_threads()
    info = {
        "system": "unicycle",
        "solver": "numba Tsit5 (diffrax's tableau, PIDController defaults, dt0 = 0.01 as diffrax takes)",
        "seed": args.seed,
        "threads": threads,
        "threading_layer": numba.threading_layer(),
        **statistics(out),
        **cache_state(),
        "seconds": {
            "import_numba": _NUMBA_IMPORTED - _START,
            "import_jax_fatjax": imported - _NUMBA_IMPORTED,
            "draw_x0": drawn - imported,
            "compile_or_cache_load": compiled - drawn,
            "run": done - compiled,
            "in_process_total": done - _START,
        },
        "throughput_traj_per_s": args.n / (done - compiled),
        "us_per_member_step": (done - compiled) * threads / max(int(np.sum(out["num_steps"])), 1) * 1e6,
        "numba": numba.__version__,
        "cache_dir": os.environ.get("NUMBA_CACHE_DIR", "benchmarks/__pycache__"),
    }
    if args.json:
        json.dump(info, sys.stdout)
        sys.stdout.write("\n")
    else:
        for name, value in info.items():
            print(f"{name}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
