"""A stabilized explicit method on the rolling ball: does it beat Tsit5 where Tsit5 is
stability-bound?

    python benchmarks/stabilized.py [--quick] [--out DIR]

The ball's gains grow like `e^t`, and so does the stiffness of its closed loop: the
Jacobian's spectrum (printed along Fig. 4's solve) turns real and reaches about -1.1e4 at
`t1 = 10`, where an explicit step must stay inside its method's stability region. That is
the case Runge-Kutta-Chebyshev methods are made for: `s` stages buy a real stability
interval of about `0.65 s^2`, so the step count under stability grows with `sqrt(rho)`,
not `rho`. Here RKC (Sommeijer, Shampine and Verwer 1997: second order, damping 2/13, its
own error estimate, `s` chosen each step from the spectral radius `rho`, estimated by one
power iteration a step warm-started from the last) is written out in numpy around
fatjax's closed-loop field, with the same I step control diffrax's PIDController has, and
compared with diffrax's Tsit5 on the same members: field evaluations against accuracy,
the largest difference of the members' final errors `max_j |error_j(x(t1))|` to Dopri8 at
rtol 1e-12. Counts, not times: a numpy loop calling a jitted field says nothing about
speed, and the question is whether the method needs fewer evaluations for the same answer.
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

DAMPING = 2 / 13
RTOLS = (1e-4, 1e-5, 1e-6, 1e-7)


def _coefficients(s: int):
    """RKC's stage coefficients for `s` stages, from the Chebyshev polynomials `T_j(w0)`."""
    w0 = 1 + DAMPING / s**2
    t, dt, ddt = np.zeros(s + 1), np.zeros(s + 1), np.zeros(s + 1)
    t[0], t[1], dt[1] = 1.0, w0, 1.0
    for j in range(2, s + 1):
        t[j] = 2 * w0 * t[j - 1] - t[j - 2]
        dt[j] = 2 * t[j - 1] + 2 * w0 * dt[j - 1] - dt[j - 2]
        ddt[j] = 4 * dt[j - 1] + 2 * w0 * ddt[j - 1] - ddt[j - 2]
    w1 = dt[s] / ddt[s]
    b = np.zeros(s + 1)
    b[2:] = ddt[2:] / dt[2:] ** 2
    b[:2] = b[2]
    c = np.zeros(s + 1)
    c[2:] = w1 * ddt[2:] / dt[2:]
    c[1] = c[2] / dt[2]
    mu, nu, mu_tilde, gamma_tilde = (np.zeros(s + 1) for _ in range(4))
    mu_tilde[1] = b[1] * w1
    for j in range(2, s + 1):
        mu[j] = 2 * b[j] * w0 / b[j - 1]
        nu[j] = -b[j] / b[j - 2]
        mu_tilde[j] = 2 * b[j] * w1 / b[j - 1]
        gamma_tilde[j] = -(1 - b[j - 1] * t[j - 1]) * mu_tilde[j]
    return c, mu, nu, mu_tilde, gamma_tilde


def rkc(field, y0, t1: float, rtol: float, atol: float, dt0: float = 0.01, max_steps: int = 100_000):
    """Solve `y' = field(t, y)` on `[0, t1]`: `(y(t1), steps tried, field evaluations)`."""
    table = {}
    t, y = 0.0, np.asarray(y0, dtype=float)
    f0 = field(t, y)
    evaluations, tried, h, factor_cap = 1, 0, dt0, 10.0
    v = np.random.default_rng(0).standard_normal(y.size)
    v /= np.linalg.norm(v)
    while t < t1 * (1 - 1e-14):
        if tried == max_steps:
            raise RuntimeError(f"rkc: {max_steps} steps tried, t = {t} of {t1}")
        h = min(h, t1 - t)
        delta = 1e-7 * max(1.0, float(np.linalg.norm(y)))
        jv = (field(t, y + delta * v) - f0) / delta
        rho = float(np.linalg.norm(jv))
        v = jv / max(rho, 1e-300)
        evaluations += 1
        s = max(2, int(np.ceil(np.sqrt(1.5 + 1.2 * h * rho / 0.653))))
        if s not in table:
            table[s] = _coefficients(s)
        c, mu, nu, mu_tilde, gamma_tilde = table[s]
        before, last = y, y + mu_tilde[1] * h * f0
        for j in range(2, s + 1):
            stage = (1 - mu[j] - nu[j]) * y + mu[j] * last + nu[j] * before
            stage = stage + mu_tilde[j] * h * field(t + c[j - 1] * h, last) + gamma_tilde[j] * h * f0
            before, last = last, stage
        f1 = field(t + h, last)
        evaluations += s
        tried += 1
        estimate = (12 * (y - last) + 6 * h * (f0 + f1)) / 15
        scale = atol + rtol * np.maximum(np.abs(y), np.abs(last))
        error = float(np.sqrt(np.mean((estimate / scale) ** 2)))
        if error <= 1:
            t, y, f0 = t + h, last, f1
            factor = min(factor_cap, 0.9 * error ** (-1 / 3)) if error > 0 else factor_cap
            factor_cap = 10.0
        else:
            factor, factor_cap = max(0.2, 0.9 * error ** (-1 / 3)), 1.0
        h *= max(0.2, factor)
    return y, tried, evaluations


def run(quick: bool, smoke: bool) -> dict:
    import diffrax
    import jax
    import jax.flatten_util
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import fatjax

    setup = fatjax.paper.rolling_ball()
    n = 1 if quick or smoke else 8
    x0s = np.asarray(setup.x0)[None]
    if n > 1:  # and the first members of a default study
        x0s = np.concatenate([x0s, _common.draw_x0s("rolling-ball", n - 1)])
    rtols = RTOLS[:1] if smoke else RTOLS
    closed = fatjax.closed_loop(setup.system, setup.controller)
    m = setup.system.state_dim

    def solve(x0, solver, rtol, atol):
        start = (jnp.asarray(x0), jnp.zeros((setup.controller.basis.size, m)))
        y0, unravel = jax.flatten_util.ravel_pytree(start)
        flat = jax.jit(lambda t, y: jax.flatten_util.ravel_pytree(closed(t, unravel(y), None))[0])
        if solver == "rkc":
            y, tried, evaluations = rkc(lambda t, y: np.asarray(flat(t, y)), np.asarray(y0), setup.t1, rtol, atol)
            return y[:m], tried, evaluations
        term = diffrax.ODETerm(lambda t, y, args: flat(t, y))
        controller = diffrax.PIDController(rtol=rtol, atol=atol)
        done = diffrax.diffeqsolve(
            term, solver, 0.0, setup.t1, 0.01, y0, stepsize_controller=controller, max_steps=10**6
        )
        tried = int(done.stats["num_steps"])
        stages = 6 if isinstance(solver, diffrax.Tsit5) else 12  # new evaluations a step (first same as last)
        return np.asarray(done.ys[-1][:m]), tried, stages * tried

    def errors(final):
        return _common.final_errors(setup.system, np.stack(final))

    reference = errors([solve(x0, diffrax.Dopri8(), 1e-12, 1e-14)[0] for x0 in x0s])
    rows = []
    for name, rtol in [("tsit5", 1e-6), *(("rkc", rtol) for rtol in rtols)]:
        solved = [solve(x0, diffrax.Tsit5() if name == "tsit5" else "rkc", rtol, rtol / 100) for x0 in x0s]
        rows.append(
            {
                "method": name,
                "rtol": rtol,
                "members": len(x0s),
                "steps_tried_mean": float(np.mean([s[1] for s in solved])),
                "evaluations_mean": float(np.mean([s[2] for s in solved])),
                "max_final_error_difference": float(np.max(np.abs(errors([s[0] for s in solved]) - reference))),
            }
        )
    # The spectrum along Fig. 4's solve: why the ball is stability-bound late.
    first = fatjax.simulate(*setup, n_points=11)
    spectrum = []
    for t, x, dhat in zip(np.asarray(first.ts), first.xs, first.dhat, strict=True):
        y, unravel = jax.flatten_util.ravel_pytree((x, dhat))
        jacobian = jax.jacfwd(lambda y, t=t: jax.flatten_util.ravel_pytree(closed(t, unravel(y), None))[0])(y)
        eigenvalues = np.linalg.eigvals(np.asarray(jacobian))
        extremes = {"min_real": float(eigenvalues.real.min()), "max_abs_imag": float(np.abs(eigenvalues.imag).max())}
        spectrum.append({"t": float(t), **extremes})
    return {"rows": rows, "spectrum": spectrum}


def print_table(results: dict) -> None:
    print("rolling ball, Fig. 4's gains: field evaluations against accuracy (Dopri8 at rtol 1e-12 the reference)")
    print(f"  {'method':8s} {'rtol':>7s} {'members':>7s} {'steps':>8s} {'evaluations':>11s} {'max |de|':>9s}")
    for row in results["rows"]:
        print(
            f"  {row['method']:8s} {row['rtol']:7.0e} {row['members']:7d} {row['steps_tried_mean']:8.0f} "
            f"{row['evaluations_mean']:11.0f} {row['max_final_error_difference']:9.1e}"
        )
    print("the closed loop's Jacobian along Fig. 4's solve:")
    for point in results["spectrum"]:
        low, imag = point["min_real"], point["max_abs_imag"]
        print(f"  t = {point['t']:4.1f}: most negative real part {low:10.1f}, largest |imag| {imag:6.2f}")


if __name__ == "__main__":
    _common.script_main(__doc__, run, print_table, "stabilized")
