"""A hand-written numba baseline: the paper's two closed loops (Fig. 2's unicycle, Fig. 4's
rolling ball; N = 2, t1 = 10 s) under an adaptive explicit Runge-Kutta method, compiled by
numba, one member per thread.

    python benchmarks/numba_baseline.py [--system unicycle|rolling-ball] [--method tsit5|dopri8]
        [--rtol R] [--atol A] [--n N] [--seed S] [--threads T] [--json]

The strongest CPU peer we could write for `fatjax.montecarlo`: no Python in the loop, no
batching overhead, scalar float64 code that LLVM compiles for this CPU. What it solves:

- the closed loop of eqs. (11)-(13), (18), (20)-(22) with the figures' gains,
  `u* = -K(t) x - psi(t) @ dhat`, `psi = (1, t, t^2)`, `x' = P(x) u*` (`P = G G*`, the
  plants' closed forms for W = I), `dhat' = psi x^T` (Gamma = 1, delta = 0), from
  `dhat(0) = 0`:
  - unicycle: `K(t) = diag(5, 5, e^(t + 0.5) / 50)`, `x' = (cos theta v, sin theta v, u*_3)`
    with `v = cos theta u*_1 + sin theta u*_2`;
  - rolling ball (R = 1): `K(t) = e^(t + 0.5) diag(1/10, 1/10, 1/10, 1/2, 1/25)`, `P` the
    repaired eq. (30) as `fatjax.RollingBall.closed_form_projector` writes it;
  the same equations as `fatjax.paper.unicycle()` and `fatjax.paper.rolling_ball()`;
- by an explicit Runge-Kutta method whose last stage is taken at the solution (Tsit5 or
  Dopri8), with diffrax's tableau (`diffrax.Tsit5.tableau`, `diffrax.Dopri8.tableau`), its
  error estimate (`b_error`) and first-same-as-last reuse of the last stage. Each method's
  step is written out stage by stage with its coefficients as literals, as one writes it by
  hand: the block of generated code below, which `--write-steps` writes from the tableaus
  (benchmarks/_tableaus.py) and tests/test_benchmarks.py checks is current (the same
  steps as the hand-written Tsit5 this script had before, and within noise in time);
- with diffrax's `PIDController` step control, PI as fatjax's default (`pcoeff` 0.4,
  `icoeff` 0.3; `--pcoeff 0 --icoeff 1` is diffrax's own default, the I controller): the
  factor `0.9 e_n^-(p + i)/k e_(n-1)^(p/k)` of this step's scaled error and the last
  accepted one's (1 before the first), clipped to [1, 10] after an accepted step and to
  [0.2, 0.9] after a reject, `k` the method's error order (5 for Tsit5, 8 for Dopri8); the
  RMS norm over the whole augmented state `(x, dhat)` of
  `error / (atol + rtol max(|y0|, |y1|))`, diffrax's clipping of the last step to `t1`
  (within 100 ULPs), and the first step diffrax takes: `dt0 = 0.01`, fixed. (fatjax passes
  `dt0=None`, but diffrax 0.7.2's heuristic `_select_initial_step` sees a `WrapTerm`, not
  an `ODETerm`, and returns 0.01.)
- per member, what `fatjax.montecarlo` reduces a member to: the final state, the number
  of steps (attempted, as diffrax's `num_steps`), success (reached t1 within
  `max_steps` = 20,000, finite), and the final error `max_j |error_j(x(t1))|` with the angles
  wrapped into [-pi, pi) as `AbstractSystem.error` does (converged: below tol, 1e-2).
  It does less than fatjax does: no save grid, no dense output, no settling time or peaks.

Members run in a `numba.prange` loop (`parallel=True`): one member per thread at a time,
all threads (numba's default: one per core). The initial states are the ones
`fatjax.montecarlo`'s default sampler draws (uniform on the plant's default box, member
`i` from `fold_in(key(seed), i)`), so that the members are the same: drawn here with JAX by
`fatjax.initial_states`, or given as a file (`--x0s`, what benchmarks/whole_process.py
does, so that the numba process imports no JAX, as a numba user's would not). Compiled
functions are cached on disk (`cache=True`, in benchmarks/__pycache__ or
`NUMBA_CACHE_DIR`): a second process loads them instead of compiling. IEEE arithmetic (no fastmath).

Run alone it prints what `fatjax montecarlo SYSTEM --n N --json` prints about the
statistics (converged fraction, final-error quantiles, steps) and a breakdown of the
whole process's time (imports, drawing, compile or cache load, run); `--errors FILE`
writes every member's final error (`.npy`), what benchmarks/whole_process.py compares with
a tight reference.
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _tableaus  # noqa: E402
from _tableaus import METHODS, SYSTEMS  # noqa: E402

_NUMBA_IMPORTED = time.perf_counter()

T1, RTOL, ATOL, TOL, MAX_STEPS = 10.0, 1e-6, 1e-8, 1e-2, 20_000
# fatjax's step control (fatjax/_defaults.py, which tests/test_benchmarks.py checks these
# against: this process imports no fatjax).
PCOEFF, ICOEFF = 0.4, 0.3
# (states, augmented dimension: the states and dhat, 3 basis functions x the states)
SHAPES = {"unicycle": (3, 12), "rolling-ball": (5, 20)}
# The plants' states (as fatjax names them), and which are angles (wrapped into [-pi, pi)
# in the error), by plant.
NAMES = {"unicycle": ("x", "y", "theta"), "rolling-ball": ("u_b", "v_b", "u_o", "v_o", "psi")}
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
    out[0] = c * v
    out[1] = s * v
    out[2] = u2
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
    sp, cp = math.sin(y[4]), math.cos(y[4])
    s, c = math.sin(y[3]), math.cos(y[3])
    inv_e = 1 / (1 + R**2 * c**2)
    inv_g = 1 / (1 + R**2)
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
    control's exponents `control` (`_control`): the final augmented state into `y`;
    returns `(num_steps, num_accepted, reached_t1)`."""
    beta1, beta2 = control
    dim = y.shape[0]
    k = np.empty((stages, dim))
    f = np.empty(dim)
    f_new = np.empty(dim)
    stage = np.empty(dim)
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
        if keep:
            factor = min(max(factor, 1.0), FACTOR_MAX)
        else:
            factor = min(max(factor, FACTOR_MIN), SAFETY)
        new_dt = dt * factor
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
    if -math.pi <= angle < math.pi:
        return angle
    return (angle + math.pi) % (2 * math.pi) - math.pi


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
    steps[member] = n
    accepted[member] = taken
    success[member] = reached and finite
    errors[member] = error if reached and finite else math.nan


# Generated from diffrax's tableaus by benchmarks/_tableaus.py (`python
# benchmarks/numba_baseline.py --write-steps`); tests/test_benchmarks.py checks it is current.
# BEGIN GENERATED STEPS
STAGES = {"tsit5": 7, "dopri8": 14}
ERROR_ORDERS = {"tsit5": 5.0, "dopri8": 8.0}


@numba.njit(inline="always", **_JIT)
def _tsit5_error(k, i):
    return (
        0.0017800110522257773 * k[0, i]
        + 0.0008164344596567463 * k[1, i]
        + -0.007880878010261994 * k[2, i]
        + 0.1447110071732629 * k[3, i]
        + -0.5823571654525552 * k[4, i]
        + 0.45808210592918686 * k[5, i]
        + -0.015151515151515152 * k[6, i]
    )


@numba.njit(inline="always", **_JIT)
def _dopri8_error(k, i):
    return (
        0.012194277465176744 * k[0, i]
        + 0.7731539478765578 * k[5, i]
        + -0.07192809284993823 * k[6, i]
        + -1.763834521196444 * k[7, i]
        + 1.787182038027448 * k[8, i]
        + -0.7829855527544889 * k[9, i]
        + 0.07877188662899604 * k[10, i]
        + -0.28255398319730723 * k[11, i]
        + 0.25 * k[12, i]
    )


@numba.njit(inline="always", **_JIT)
def _tsit5_unicycle_step(t, dt, y, f, k, stage, f_new):
    for i in range(y.shape[0]):
        k[0, i] = f[i] * dt
        stage[i] = y[i] + (0.161 * k[0, i])
    _unicycle_field(t + 0.161 * dt, stage, k[1])
    for i in range(y.shape[0]):
        k[1, i] *= dt
        stage[i] = y[i] + (-0.008480655492356989 * k[0, i] + 0.335480655492357 * k[1, i])
    _unicycle_field(t + 0.327 * dt, stage, k[2])
    for i in range(y.shape[0]):
        k[2, i] *= dt
        stage[i] = y[i] + (2.8971530571054935 * k[0, i] + -6.359448489975075 * k[1, i] + 4.3622954328695815 * k[2, i])
    _unicycle_field(t + 0.9 * dt, stage, k[3])
    for i in range(y.shape[0]):
        k[3, i] *= dt
        stage[i] = y[i] + (
            5.325864828439257 * k[0, i]
            + -11.748883564062828 * k[1, i]
            + 7.4955393428898365 * k[2, i]
            + -0.09249506636175525 * k[3, i]
        )
    _unicycle_field(t + 0.9800255409045097 * dt, stage, k[4])
    for i in range(y.shape[0]):
        k[4, i] *= dt
        stage[i] = y[i] + (
            5.86145544294642 * k[0, i]
            + -12.92096931784711 * k[1, i]
            + 8.159367898576159 * k[2, i]
            + -0.071584973281401 * k[3, i]
            + -0.028269050394068383 * k[4, i]
        )
    _unicycle_field(t + 1.0 * dt, stage, k[5])
    for i in range(y.shape[0]):
        k[5, i] *= dt
        stage[i] = y[i] + (
            0.09646076681806523 * k[0, i]
            + 0.01 * k[1, i]
            + 0.4798896504144996 * k[2, i]
            + 1.379008574103742 * k[3, i]
            + -3.290069515436081 * k[4, i]
            + 2.324710524099774 * k[5, i]
        )
    _unicycle_field(t + 1.0 * dt, stage, f_new)
    for i in range(y.shape[0]):
        k[6, i] = f_new[i] * dt


@numba.njit(inline="always", **_JIT)
def _tsit5_ball_step(t, dt, y, f, k, stage, f_new):
    for i in range(y.shape[0]):
        k[0, i] = f[i] * dt
        stage[i] = y[i] + (0.161 * k[0, i])
    _ball_field(t + 0.161 * dt, stage, k[1])
    for i in range(y.shape[0]):
        k[1, i] *= dt
        stage[i] = y[i] + (-0.008480655492356989 * k[0, i] + 0.335480655492357 * k[1, i])
    _ball_field(t + 0.327 * dt, stage, k[2])
    for i in range(y.shape[0]):
        k[2, i] *= dt
        stage[i] = y[i] + (2.8971530571054935 * k[0, i] + -6.359448489975075 * k[1, i] + 4.3622954328695815 * k[2, i])
    _ball_field(t + 0.9 * dt, stage, k[3])
    for i in range(y.shape[0]):
        k[3, i] *= dt
        stage[i] = y[i] + (
            5.325864828439257 * k[0, i]
            + -11.748883564062828 * k[1, i]
            + 7.4955393428898365 * k[2, i]
            + -0.09249506636175525 * k[3, i]
        )
    _ball_field(t + 0.9800255409045097 * dt, stage, k[4])
    for i in range(y.shape[0]):
        k[4, i] *= dt
        stage[i] = y[i] + (
            5.86145544294642 * k[0, i]
            + -12.92096931784711 * k[1, i]
            + 8.159367898576159 * k[2, i]
            + -0.071584973281401 * k[3, i]
            + -0.028269050394068383 * k[4, i]
        )
    _ball_field(t + 1.0 * dt, stage, k[5])
    for i in range(y.shape[0]):
        k[5, i] *= dt
        stage[i] = y[i] + (
            0.09646076681806523 * k[0, i]
            + 0.01 * k[1, i]
            + 0.4798896504144996 * k[2, i]
            + 1.379008574103742 * k[3, i]
            + -3.290069515436081 * k[4, i]
            + 2.324710524099774 * k[5, i]
        )
    _ball_field(t + 1.0 * dt, stage, f_new)
    for i in range(y.shape[0]):
        k[6, i] = f_new[i] * dt


@numba.njit(inline="always", **_JIT)
def _dopri8_unicycle_step(t, dt, y, f, k, stage, f_new):
    for i in range(y.shape[0]):
        k[0, i] = f[i] * dt
        stage[i] = y[i] + (0.05555555555555555 * k[0, i])
    _unicycle_field(t + 0.05555555555555555 * dt, stage, k[1])
    for i in range(y.shape[0]):
        k[1, i] *= dt
        stage[i] = y[i] + (0.020833333333333332 * k[0, i] + 0.0625 * k[1, i])
    _unicycle_field(t + 0.08333333333333333 * dt, stage, k[2])
    for i in range(y.shape[0]):
        k[2, i] *= dt
        stage[i] = y[i] + (0.03125 * k[0, i] + 0.09375 * k[2, i])
    _unicycle_field(t + 0.125 * dt, stage, k[3])
    for i in range(y.shape[0]):
        k[3, i] *= dt
        stage[i] = y[i] + (0.3125 * k[0, i] + -1.171875 * k[2, i] + 1.171875 * k[3, i])
    _unicycle_field(t + 0.3125 * dt, stage, k[4])
    for i in range(y.shape[0]):
        k[4, i] *= dt
        stage[i] = y[i] + (0.0375 * k[0, i] + 0.1875 * k[3, i] + 0.15 * k[4, i])
    _unicycle_field(t + 0.375 * dt, stage, k[5])
    for i in range(y.shape[0]):
        k[5, i] *= dt
        stage[i] = y[i] + (
            0.04791013711111111 * k[0, i]
            + 0.11224871277777777 * k[3, i]
            + -0.02550567377777778 * k[4, i]
            + 0.012846823888888888 * k[5, i]
        )
    _unicycle_field(t + 0.1475 * dt, stage, k[6])
    for i in range(y.shape[0]):
        k[6, i] *= dt
        stage[i] = y[i] + (
            0.01691798978729228 * k[0, i]
            + 0.3878482784860432 * k[3, i]
            + 0.03597736985150033 * k[4, i]
            + 0.19697021421566607 * k[5, i]
            + -0.17271385234050185 * k[6, i]
        )
    _unicycle_field(t + 0.465 * dt, stage, k[7])
    for i in range(y.shape[0]):
        k[7, i] *= dt
        stage[i] = y[i] + (
            0.0690957533591923 * k[0, i]
            + -0.6342479767288541 * k[3, i]
            + -0.16119757522460407 * k[4, i]
            + 0.13865030945882525 * k[5, i]
            + 0.9409286140357562 * k[6, i]
            + 0.21163632648194397 * k[7, i]
        )
    _unicycle_field(t + 0.5648654513822595 * dt, stage, k[8])
    for i in range(y.shape[0]):
        k[8, i] *= dt
        stage[i] = y[i] + (
            0.1835569968390454 * k[0, i]
            + -2.4687680843155926 * k[3, i]
            + -0.29128688781630047 * k[4, i]
            + -0.026473020233117376 * k[5, i]
            + 2.8478387641928005 * k[6, i]
            + 0.2813873314698498 * k[7, i]
            + 0.12374489986331466 * k[8, i]
        )
    _unicycle_field(t + 0.65 * dt, stage, k[9])
    for i in range(y.shape[0]):
        k[9, i] *= dt
        stage[i] = y[i] + (
            -1.2154248173958881 * k[0, i]
            + 16.672608665945774 * k[3, i]
            + 0.915741828416818 * k[4, i]
            + -6.056605804357471 * k[5, i]
            + -16.00357359415618 * k[6, i]
            + 14.849303086297663 * k[7, i]
            + -13.371575735289849 * k[8, i]
            + 5.134182648179638 * k[9, i]
        )
    _unicycle_field(t + 0.9246562776405044 * dt, stage, k[10])
    for i in range(y.shape[0]):
        k[10, i] *= dt
        stage[i] = y[i] + (
            0.25886091643826425 * k[0, i]
            + -4.774485785489205 * k[3, i]
            + -0.4350930137770325 * k[4, i]
            + -3.0494833320722416 * k[5, i]
            + 5.5779200399360995 * k[6, i]
            + 6.15583158986104 * k[7, i]
            + -5.062104586736939 * k[8, i]
            + 2.193926173180679 * k[9, i]
            + 0.13462799865933495 * k[10, i]
        )
    _unicycle_field(t + 1.0 * dt, stage, k[11])
    for i in range(y.shape[0]):
        k[11, i] *= dt
        stage[i] = y[i] + (
            0.8224275996265075 * k[0, i]
            + -11.658673257277664 * k[3, i]
            + -0.7576221166909362 * k[4, i]
            + 0.7139735881595816 * k[5, i]
            + 12.075774986890057 * k[6, i]
            + -2.127659113920403 * k[7, i]
            + 1.9901662070489554 * k[8, i]
            + -0.23428647154404028 * k[9, i]
            + 0.17589857770794226 * k[10, i]
        )
    _unicycle_field(t + 1.0 * dt, stage, k[12])
    for i in range(y.shape[0]):
        k[12, i] *= dt
        stage[i] = y[i] + (
            0.041747491141530244 * k[0, i]
            + -0.05545232861123931 * k[5, i]
            + 0.2393128072011801 * k[6, i]
            + 0.703510669403443 * k[7, i]
            + -0.7597596138144609 * k[8, i]
            + 0.6605630309222863 * k[9, i]
            + 0.15818748251012332 * k[10, i]
            + -0.2381095387528628 * k[11, i]
            + 0.25 * k[12, i]
        )
    _unicycle_field(t + 1.0 * dt, stage, f_new)
    for i in range(y.shape[0]):
        k[13, i] = f_new[i] * dt


@numba.njit(inline="always", **_JIT)
def _dopri8_ball_step(t, dt, y, f, k, stage, f_new):
    for i in range(y.shape[0]):
        k[0, i] = f[i] * dt
        stage[i] = y[i] + (0.05555555555555555 * k[0, i])
    _ball_field(t + 0.05555555555555555 * dt, stage, k[1])
    for i in range(y.shape[0]):
        k[1, i] *= dt
        stage[i] = y[i] + (0.020833333333333332 * k[0, i] + 0.0625 * k[1, i])
    _ball_field(t + 0.08333333333333333 * dt, stage, k[2])
    for i in range(y.shape[0]):
        k[2, i] *= dt
        stage[i] = y[i] + (0.03125 * k[0, i] + 0.09375 * k[2, i])
    _ball_field(t + 0.125 * dt, stage, k[3])
    for i in range(y.shape[0]):
        k[3, i] *= dt
        stage[i] = y[i] + (0.3125 * k[0, i] + -1.171875 * k[2, i] + 1.171875 * k[3, i])
    _ball_field(t + 0.3125 * dt, stage, k[4])
    for i in range(y.shape[0]):
        k[4, i] *= dt
        stage[i] = y[i] + (0.0375 * k[0, i] + 0.1875 * k[3, i] + 0.15 * k[4, i])
    _ball_field(t + 0.375 * dt, stage, k[5])
    for i in range(y.shape[0]):
        k[5, i] *= dt
        stage[i] = y[i] + (
            0.04791013711111111 * k[0, i]
            + 0.11224871277777777 * k[3, i]
            + -0.02550567377777778 * k[4, i]
            + 0.012846823888888888 * k[5, i]
        )
    _ball_field(t + 0.1475 * dt, stage, k[6])
    for i in range(y.shape[0]):
        k[6, i] *= dt
        stage[i] = y[i] + (
            0.01691798978729228 * k[0, i]
            + 0.3878482784860432 * k[3, i]
            + 0.03597736985150033 * k[4, i]
            + 0.19697021421566607 * k[5, i]
            + -0.17271385234050185 * k[6, i]
        )
    _ball_field(t + 0.465 * dt, stage, k[7])
    for i in range(y.shape[0]):
        k[7, i] *= dt
        stage[i] = y[i] + (
            0.0690957533591923 * k[0, i]
            + -0.6342479767288541 * k[3, i]
            + -0.16119757522460407 * k[4, i]
            + 0.13865030945882525 * k[5, i]
            + 0.9409286140357562 * k[6, i]
            + 0.21163632648194397 * k[7, i]
        )
    _ball_field(t + 0.5648654513822595 * dt, stage, k[8])
    for i in range(y.shape[0]):
        k[8, i] *= dt
        stage[i] = y[i] + (
            0.1835569968390454 * k[0, i]
            + -2.4687680843155926 * k[3, i]
            + -0.29128688781630047 * k[4, i]
            + -0.026473020233117376 * k[5, i]
            + 2.8478387641928005 * k[6, i]
            + 0.2813873314698498 * k[7, i]
            + 0.12374489986331466 * k[8, i]
        )
    _ball_field(t + 0.65 * dt, stage, k[9])
    for i in range(y.shape[0]):
        k[9, i] *= dt
        stage[i] = y[i] + (
            -1.2154248173958881 * k[0, i]
            + 16.672608665945774 * k[3, i]
            + 0.915741828416818 * k[4, i]
            + -6.056605804357471 * k[5, i]
            + -16.00357359415618 * k[6, i]
            + 14.849303086297663 * k[7, i]
            + -13.371575735289849 * k[8, i]
            + 5.134182648179638 * k[9, i]
        )
    _ball_field(t + 0.9246562776405044 * dt, stage, k[10])
    for i in range(y.shape[0]):
        k[10, i] *= dt
        stage[i] = y[i] + (
            0.25886091643826425 * k[0, i]
            + -4.774485785489205 * k[3, i]
            + -0.4350930137770325 * k[4, i]
            + -3.0494833320722416 * k[5, i]
            + 5.5779200399360995 * k[6, i]
            + 6.15583158986104 * k[7, i]
            + -5.062104586736939 * k[8, i]
            + 2.193926173180679 * k[9, i]
            + 0.13462799865933495 * k[10, i]
        )
    _ball_field(t + 1.0 * dt, stage, k[11])
    for i in range(y.shape[0]):
        k[11, i] *= dt
        stage[i] = y[i] + (
            0.8224275996265075 * k[0, i]
            + -11.658673257277664 * k[3, i]
            + -0.7576221166909362 * k[4, i]
            + 0.7139735881595816 * k[5, i]
            + 12.075774986890057 * k[6, i]
            + -2.127659113920403 * k[7, i]
            + 1.9901662070489554 * k[8, i]
            + -0.23428647154404028 * k[9, i]
            + 0.17589857770794226 * k[10, i]
        )
    _ball_field(t + 1.0 * dt, stage, k[12])
    for i in range(y.shape[0]):
        k[12, i] *= dt
        stage[i] = y[i] + (
            0.041747491141530244 * k[0, i]
            + -0.05545232861123931 * k[5, i]
            + 0.2393128072011801 * k[6, i]
            + 0.703510669403443 * k[7, i]
            + -0.7597596138144609 * k[8, i]
            + 0.6605630309222863 * k[9, i]
            + 0.15818748251012332 * k[10, i]
            + -0.2381095387528628 * k[11, i]
            + 0.25 * k[12, i]
        )
    _ball_field(t + 1.0 * dt, stage, f_new)
    for i in range(y.shape[0]):
        k[13, i] = f_new[i] * dt


@numba.njit(parallel=True, **_JIT)
def _solve_tsit5_unicycle(
    stages,
    control,
    angles,
    x0s,
    t1,
    t1_floor,
    rtol,
    atol,
    max_steps,
    finals,
    errors,
    steps,
    accepted,
    success,
):
    for member in numba.prange(x0s.shape[0]):
        y = np.empty(x0s.shape[1] * 4)
        n, taken, reached = _solve_member(
            _unicycle_field,
            _tsit5_unicycle_step,
            _tsit5_error,
            stages,
            control,
            x0s[member],
            t1,
            t1_floor,
            rtol,
            atol,
            max_steps,
            y,
        )
        _record(member, y, n, taken, reached, angles, finals, errors, steps, accepted, success)


@numba.njit(parallel=True, **_JIT)
def _solve_tsit5_ball(
    stages,
    control,
    angles,
    x0s,
    t1,
    t1_floor,
    rtol,
    atol,
    max_steps,
    finals,
    errors,
    steps,
    accepted,
    success,
):
    for member in numba.prange(x0s.shape[0]):
        y = np.empty(x0s.shape[1] * 4)
        n, taken, reached = _solve_member(
            _ball_field,
            _tsit5_ball_step,
            _tsit5_error,
            stages,
            control,
            x0s[member],
            t1,
            t1_floor,
            rtol,
            atol,
            max_steps,
            y,
        )
        _record(member, y, n, taken, reached, angles, finals, errors, steps, accepted, success)


@numba.njit(parallel=True, **_JIT)
def _solve_dopri8_unicycle(
    stages,
    control,
    angles,
    x0s,
    t1,
    t1_floor,
    rtol,
    atol,
    max_steps,
    finals,
    errors,
    steps,
    accepted,
    success,
):
    for member in numba.prange(x0s.shape[0]):
        y = np.empty(x0s.shape[1] * 4)
        n, taken, reached = _solve_member(
            _unicycle_field,
            _dopri8_unicycle_step,
            _dopri8_error,
            stages,
            control,
            x0s[member],
            t1,
            t1_floor,
            rtol,
            atol,
            max_steps,
            y,
        )
        _record(member, y, n, taken, reached, angles, finals, errors, steps, accepted, success)


@numba.njit(parallel=True, **_JIT)
def _solve_dopri8_ball(
    stages,
    control,
    angles,
    x0s,
    t1,
    t1_floor,
    rtol,
    atol,
    max_steps,
    finals,
    errors,
    steps,
    accepted,
    success,
):
    for member in numba.prange(x0s.shape[0]):
        y = np.empty(x0s.shape[1] * 4)
        n, taken, reached = _solve_member(
            _ball_field,
            _dopri8_ball_step,
            _dopri8_error,
            stages,
            control,
            x0s[member],
            t1,
            t1_floor,
            rtol,
            atol,
            max_steps,
            y,
        )
        _record(member, y, n, taken, reached, angles, finals, errors, steps, accepted, success)


# END GENERATED STEPS


def _floor(t1: float, ulps: int = 100) -> float:
    """`t1` less 100 ULPs: where diffrax rounds the next step's end to `t1`."""
    for _ in range(ulps):
        t1 = float(np.nextafter(t1, -np.inf))
    return t1


def _control(method: str, pcoeff: float, icoeff: float) -> tuple[float, float]:
    """The exponents of this step's and the last accepted step's inverse scaled errors in
    the step factor, as diffrax's `PIDController` computes them (no derivative term)."""
    order = ERROR_ORDERS[method]
    return (icoeff + pcoeff) / order, -pcoeff / order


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
    out = dict(
        final_state=np.empty((n, states)),
        final_error=np.empty(n),
        num_steps=np.empty(n, np.int64),
        num_accepted_steps=np.empty(n, np.int64),
        successful=np.empty(n, np.bool_),
    )
    arrays = (out["final_state"], out["final_error"], out["num_steps"], out["num_accepted_steps"], out["successful"])
    angles = np.array(ANGLES[system])
    _entry(method, system)(
        STAGES[method],
        _control(method, float(pcoeff), float(icoeff)),
        angles,
        x0s,
        float(t1),
        _floor(float(t1)),
        float(rtol),
        float(atol),
        int(max_steps),
        *arrays,
    )
    with np.errstate(invalid="ignore"):
        out["converged"] = out["successful"] & (out["final_error"] < tol)
    return out


def _entry(method: str, system: str):
    return globals()[f"_solve_{_tableaus.kind_name(method, system)}"]


def cache_state(method: str, system: str) -> dict:
    """Whether the calls so far of `method` on `system` compiled or loaded from numba's cache."""
    stats = _entry(method, system).stats
    return {"cache_hits": sum(stats.cache_hits.values()), "cache_misses": sum(stats.cache_misses.values())}


def statistics(out: dict, system: str = "unicycle", tol: float = TOL) -> dict:
    """What `fatjax.statistics.summary(result)` says about these members (see `_common.member_statistics`)."""
    return _shared().member_statistics(
        NAMES[system], ANGLES[system], out["final_state"], out["successful"], out["num_steps"], tol, out["converged"]
    )


def _shared():
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    return importlib.import_module("_common")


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
    parser.add_argument(
        "--x0s",
        metavar="FILE",
        help="the members' initial states (.npy, n x m; --n and --seed then unused): no JAX in this process",
    )
    parser.add_argument("--threads", type=int, help="numba threads (default: numba's, one per core)")
    parser.add_argument("--errors", metavar="FILE", help="write every member's final error (.npy)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--write-steps", action="store_true", help="regenerate the stages from diffrax's tableaus")
    args = parser.parse_args(argv)
    if args.write_steps:
        _tableaus.write(os.path.abspath(__file__))
        return 0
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
        x0s = _shared().draw_x0s(args.system, args.n, args.seed)
    drawn = time.perf_counter()
    options = dict(
        system=args.system, method=args.method, rtol=args.rtol, atol=args.atol, pcoeff=args.pcoeff, icoeff=args.icoeff
    )
    solve(x0s[:1], **options)  # compile (or load from the cache) on one member
    compiled = time.perf_counter()
    out = solve(x0s, **options)
    done = time.perf_counter()
    if args.errors:
        np.save(args.errors, out["final_error"])
    threads = numba.get_num_threads()
    info = {
        "system": args.system,
        "solver": f"numba {args.method} (diffrax's tableau and PIDController, dt0 = 0.01 as diffrax takes)",
        "rtol": args.rtol,
        "atol": args.atol,
        "pcoeff": args.pcoeff,
        "icoeff": args.icoeff,
        "seed": args.seed,
        "threads": threads,
        "threading_layer": numba.threading_layer(),
        **statistics(out, args.system),
        **cache_state(args.method, args.system),
        "seconds": {
            "import_numba": _NUMBA_IMPORTED - _START,
            "import_jax_fatjax": imported - _NUMBA_IMPORTED,
            "draw_x0": drawn - imported,  # or loading them (--x0s)
            "compile_or_cache_load": compiled - drawn,
            "run": done - compiled,
            "in_process_total": done - _START,
        },
        "throughput_traj_per_s": len(x0s) / (done - compiled),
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
