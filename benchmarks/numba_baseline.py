"""The strongest CPU peer we could write for `fatjax.montecarlo`: the paper's two closed
loops (Fig. 2's unicycle, Fig. 4's rolling ball; N = 2, t1 = 10 s) under an adaptive explicit
Runge-Kutta method, compiled by numba, one member per thread, no Python in the loop.

    python benchmarks/numba_baseline.py [--system unicycle|rolling-ball] [--method tsit5|dopri8]
        [--rtol R] [--atol A] [--pcoeff P] [--icoeff I] [--n N | --x0s FILE] [--errors FILE] [--json]

It solves the equations of `fatjax.paper.unicycle()` and `fatjax.paper.rolling_ball()`
(`psi = (1, t, t^2)`, Gamma = 1, delta = 0, `dhat(0) = 0`) by diffrax's tableaus written out
stage by stage (benchmarks/_tableaus.py) under diffrax's `PIDController` as fatjax uses it:
the RMS norm over the augmented state, the factor clipped as diffrax clips it, the last step
clipped to `t1`, a first step of 0.01. Each member ends as a study reduces it: final state,
steps, success (t1 within 20,000 steps, finite) and `max_j |e_j(t1)|`, angles wrapped.

Members run in a `numba.prange` loop on every core, IEEE arithmetic, no fastmath, compiled
functions cached on disk. `--x0s FILE` takes the members from a file (saved by
benchmarks/whole_process.py) so that this process imports no JAX, as a numba user's would not.
"""

from __future__ import annotations

import time

_START = time.perf_counter()

import argparse  # noqa: E402
import hashlib  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402  (numpy alone: no JAX in this process)
import _tableaus  # noqa: E402
from _tableaus import METHODS, SYSTEMS  # noqa: E402

_NUMBA_IMPORTED = time.perf_counter()

T1, RTOL, ATOL, TOL, MAX_STEPS = 10.0, 1e-6, 1e-8, 1e-2, 20_000
# fatjax's step control (fatjax/_defaults.py, which tests/test_benchmarks.py checks these
# against: this process imports no fatjax).
PCOEFF, ICOEFF = 0.4, 0.3
# (states, augmented dimension: the states and dhat, 3 basis functions x the states)
SHAPES = {"unicycle": (3, 12), "rolling-ball": (5, 20)}
# Which states are angles (wrapped into [-pi, pi) in the error), by plant.
ANGLES = {"unicycle": (False, False, True), "rolling-ball": (False, False, True, True, True)}
# diffrax's PIDController defaults.
SAFETY, FACTOR_MIN, FACTOR_MAX = 0.9, 0.2, 10.0
DT0 = 0.01  # the first step diffrax takes with dt0=None (see the module docstring)

_JIT = dict(cache=True, error_model="numpy")  # numpy's error model: 1 / 0 is inf, as in JAX


@numba.njit(inline="always", **_JIT)
def _unicycle_field(t, y, out):
    """The unicycle's closed loop at `(t, y)`, `y = (x, dhat.ravel())`, into `out`."""
    x0, x1, x2 = y[0], y[1], y[2]
    p2 = t * t  # psi = (1, t, t^2), fatjax's running product
    k2 = math.exp(t + 0.5) / 50
    u0 = -5.0 * x0 - (y[3] + t * y[6] + p2 * y[9])
    u1 = -5.0 * x1 - (y[4] + t * y[7] + p2 * y[10])
    u2 = -k2 * x2 - (y[5] + t * y[8] + p2 * y[11])
    c, s = math.cos(x2), math.sin(x2)
    v = c * u0 + s * u1  # u = G^T u* = (v, omega = u2)
    out[0], out[1], out[2] = c * v, s * v, u2
    for i in range(3):
        out[3 + i] = y[i]
        out[6 + i] = t * y[i]
        out[9 + i] = p2 * y[i]


@numba.njit(inline="always", **_JIT)
def _ball_field(t, y, out):
    """The rolling ball's closed loop (R = 1) at `(t, y)` into `out`: `x' = P(x) u*`."""
    e = math.exp(t + 0.5)
    p2 = t * t
    u0 = -e / 10 * y[0] - (y[5] + t * y[10] + p2 * y[15])
    u1 = -e / 10 * y[1] - (y[6] + t * y[11] + p2 * y[16])
    u2 = -e / 10 * y[2] - (y[7] + t * y[12] + p2 * y[17])
    u3 = -e / 2 * y[3] - (y[8] + t * y[13] + p2 * y[18])
    u4 = -e / 25 * y[4] - (y[9] + t * y[14] + p2 * y[19])
    R = 1.0
    sp, cp, s, c = math.sin(y[4]), math.cos(y[4]), math.sin(y[3]), math.cos(y[3])
    inv_e, inv_g = 1 / (1 + R**2 * c**2), 1 / (1 + R**2)
    inv_d = inv_g * inv_e
    p11 = R**2 * (R**2 * c**2 + sp**2 + cp**2 * c**2) * inv_d
    p22 = R**2 * (1 + R**2 - R**2 * s**2 - sp**2 * s**2) * inv_d
    off = R**2 * sp * cp * s**2 * inv_d
    p13, p23 = -R * cp * c * inv_e, R * sp * c * inv_e
    p14, p24 = R * sp * inv_g, R * cp * inv_g
    out[0] = p11 * u0 + off * u1 + p13 * u2 + p14 * u3
    out[1] = off * u0 + p22 * u1 + p23 * u2 + p24 * u3
    out[2] = p13 * u0 + p23 * u1 + inv_e * u2
    out[3] = p14 * u0 + p24 * u1 + inv_g * u3
    out[4] = u4
    for i in range(5):
        out[5 + i] = y[i]
        out[10 + i] = t * y[i]
        out[15 + i] = p2 * y[i]


@numba.njit(inline="always", **_JIT)
def _solve_member(field, step, step_error, stages, control, x0, t1, t1_floor, rtol, atol, max_steps, y):
    """One member from `(x0, dhat = 0)` at t = 0 to `t1` by a method's generated `step` and
    `step_error` on the closed loop `field`, the method of `stages` stages, under the step
    control's exponents `control` (see `solve`): the final augmented state into `y`;
    returns `(num_steps, num_accepted, reached_t1)`."""
    beta1, beta2 = control
    dim = y.shape[0]
    k = np.empty((stages, dim))
    f, f_new, stage = np.empty(dim), np.empty(dim), np.empty(dim)
    y[:] = 0.0
    y[: x0.shape[0]] = x0
    tprev = 0.0
    field(tprev, y, f)
    tnext = min(tprev + DT0, t1)
    steps, accepted = 0, 0
    previous = 1.0  # the last accepted step's inverse scaled error (diffrax starts it at 1)
    while tprev < t1 and steps < max_steps:
        dt = tnext - tprev
        # f holds the field at (tprev, y): computed above, or the last accepted step's last stage.
        step(tprev, dt, y, f, k, stage, f_new)
        total = 0.0
        for i in range(dim):
            error = step_error(k, i)
            if math.isnan(error):
                error = math.inf
            # diffrax's scale takes y0 where the candidate is nan (checked per leaf there;
            # a nan anywhere fails the member either way).
            y1 = y[i] if math.isnan(stage[i]) else stage[i]
            total += (error / (atol + max(abs(y[i]), abs(y1)) * rtol)) ** 2
        scaled_error = math.sqrt(total / dim)
        keep = scaled_error < 1.0
        inverse = 1.0 / scaled_error
        factor = SAFETY * inverse**beta1 * previous**beta2
        new_dt = dt * (min(max(factor, 1.0), FACTOR_MAX) if keep else min(max(factor, FACTOR_MIN), SAFETY))
        steps += 1
        if keep:
            accepted += 1
            # diffrax keeps 1 instead of a zero or infinite error's (a failed or exact step)
            previous = inverse if 0.0 < inverse < math.inf else 1.0
            for i in range(dim):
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
    return angle if -math.pi <= angle < math.pi else (angle + math.pi) % (2 * math.pi) - math.pi


@numba.njit(**_JIT)
def _record(member, y, n, taken, reached, angles, finals, errors, steps, accepted, success):
    """Member `member`'s final state, error, steps and success, from its final `y`."""
    finite = True
    for i in range(y.shape[0]):
        finite = finite and math.isfinite(y[i])
    error = 0.0
    for i in range(finals.shape[1]):
        finals[member, i] = y[i]
        error = max(error, abs(_wrap_angle(y[i]) if angles[i] else y[i]))
    steps[member], accepted[member] = n, taken
    success[member] = reached and finite
    errors[member] = error if reached and finite else math.nan


# The steps, written out from diffrax's tableaus (benchmarks/_tableaus.py), as a module of
# their own beside this one's compiled cache: generated once per version of this file and of
# the tableaus, so that numba's on-disk cache, which does not see a change in a function that
# a cached one calls, is never stale.
_TABLEAUS = _tableaus.load()
STAGES = {name: len(tableau["a"]) for name, tableau in _TABLEAUS.items()}
ERROR_ORDERS = {name: tableau["error_order"] for name, tableau in _TABLEAUS.items()}


def _generated():
    source = _tableaus.source(_TABLEAUS)
    with open(__file__, "rb") as file:
        digest = hashlib.sha256(file.read() + source.encode()).hexdigest()[:16]
    folder = os.path.join(os.path.dirname(os.path.abspath(__file__)), "__pycache__")
    path = os.path.join(folder, f"numba_steps_{digest}.py")
    if not os.path.exists(path):
        os.makedirs(folder, exist_ok=True)
        with open(f"{path}.{os.getpid()}.tmp", "w") as file:
            file.write(source)
        os.replace(f"{path}.{os.getpid()}.tmp", path)
    spec = importlib.util.spec_from_file_location(f"numba_steps_{digest}", path)
    module = importlib.util.module_from_spec(spec)
    names = ("_JIT", "_unicycle_field", "_ball_field", "_solve_member", "_record")
    vars(module).update(numba=numba, np=np, **{name: globals()[name] for name in names})
    sys.modules[spec.name] = module  # where numba's cache finds the functions' globals
    spec.loader.exec_module(module)
    return module


_STEPS = _generated()


def solve(
    x0s,
    *,
    system="unicycle",
    method="tsit5",
    t1=T1,
    rtol=RTOL,
    atol=ATOL,
    pcoeff=PCOEFF,
    icoeff=ICOEFF,
    tol=TOL,
    max_steps=MAX_STEPS,
) -> dict:
    """Every member of `x0s` (shape `(n, m)`): final states and errors, steps, success, converged."""
    x0s = np.ascontiguousarray(x0s, dtype=np.float64)
    n, states = x0s.shape
    if (states, states * 4) != SHAPES[system]:
        raise ValueError(f"x0s must have {SHAPES[system][0]} columns for {system}, got {states}")
    arrays = (np.empty((n, states)), np.empty(n), np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.bool_))
    out = dict(zip(("final_state", "final_error", "num_steps", "num_accepted_steps", "successful"), arrays))
    angles = np.array(ANGLES[system])
    # The exponents of this step's and the last accepted step's inverse scaled errors in the step
    # factor, as diffrax's `PIDController` computes them (no derivative term).
    order, pcoeff, icoeff = ERROR_ORDERS[method], float(pcoeff), float(icoeff)
    control = ((icoeff + pcoeff) / order, -pcoeff / order)
    t1, rtol, atol = float(t1), float(rtol), float(atol)
    t1_floor = t1
    for _ in range(100):  # `t1` less 100 ULPs: where diffrax rounds the next step's end to `t1`
        t1_floor = float(np.nextafter(t1_floor, -np.inf))
    _entry(method, system)(STAGES[method], control, angles, x0s, t1, t1_floor, rtol, atol, int(max_steps), *arrays)
    with np.errstate(invalid="ignore"):
        out["converged"] = out["successful"] & (out["final_error"] < tol)
    return out


def _entry(method: str, system: str):
    return getattr(_STEPS, f"_solve_{_tableaus.kind_name(method, system)}")


def statistics(out: dict) -> dict:
    """The counts `fatjax montecarlo SYSTEM --json` gives for these members."""
    n, ok, converged = len(out["successful"]), int(np.sum(out["successful"])), int(np.sum(out["converged"]))
    fraction = converged / ok if ok else float("nan")
    steps = int(np.sum(out["num_steps"]))
    return dict(n=n, n_failed=n - ok, n_converged=converged, converged_fraction=fraction, num_steps_total=steps)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--system", choices=SYSTEMS, default="unicycle")
    parser.add_argument("--method", choices=tuple(METHODS), default="tsit5")
    parser.add_argument("--rtol", type=float, default=RTOL)
    parser.add_argument("--atol", type=float, default=ATOL)
    parser.add_argument("--pcoeff", type=float, default=PCOEFF, help="step control (default %(default)s)")
    parser.add_argument("--icoeff", type=float, default=ICOEFF, help="step control (default %(default)s)")
    parser.add_argument("--n", type=int, default=20_000, help="members (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="root random seed, as fatjax's --seed")
    parser.add_argument("--x0s", metavar="FILE", help="the members' initial states (.npy, n x m): no JAX imported")
    parser.add_argument("--threads", type=int, help="numba threads (default: numba's, one per core)")
    parser.add_argument("--errors", metavar="FILE", help="write every member's final error (.npy)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.threads:
        numba.set_num_threads(args.threads)
    if args.x0s:
        # The members as a file: what a numba user's process does, no JAX in it.
        imported = time.perf_counter()
        x0s = np.load(args.x0s)
    else:
        import jax

        jax.config.update("jax_enable_x64", True)
        import fatjax  # noqa: F401  (for the draw; timed as an import)

        imported = time.perf_counter()
        x0s = _common.draw_x0s(args.system, args.n, args.seed)
    drawn = time.perf_counter()
    options = {k: getattr(args, k) for k in ("system", "method", "rtol", "atol", "pcoeff", "icoeff")}
    solve(x0s[:1], **options)  # compile (or load from the cache) on one member
    compiled = time.perf_counter()
    out = solve(x0s, **options)
    done = time.perf_counter()
    if args.errors:
        np.save(args.errors, out["final_error"])
    threads = numba.get_num_threads()
    cache = _entry(args.method, args.system).stats  # whether the calls compiled or loaded from numba's cache
    info = {
        **options,
        "solver": f"numba {args.method} (diffrax's tableau and PIDController, dt0 = 0.01 as diffrax takes)",
        "seed": args.seed,
        "threads": threads,
        "threading_layer": numba.threading_layer(),
        **statistics(out),
        "cache_hits": sum(cache.cache_hits.values()),
        "cache_misses": sum(cache.cache_misses.values()),
        "seconds": {
            "import_numba": _NUMBA_IMPORTED - _START,
            "import_jax_fatjax": imported - _NUMBA_IMPORTED,
            "draw_x0": drawn - imported,  # or loading them (--x0s)
            "compile_or_cache_load": compiled - drawn,
            "run": done - compiled,
            "in_process_total": done - _START,
        },
        "us_per_member_step": (done - compiled) * threads / max(int(np.sum(out["num_steps"])), 1) * 1e6,
    }
    print(json.dumps(info) if args.json else "\n".join(f"{name}: {value}" for name, value in info.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
