"""The paper's claim "a rather low computational cost compared with the MPC based
approaches", tested: the FAT law against a nonlinear MPC of the unicycle, per control step
and in closed loop from the same initial state.

    python benchmarks/mpc.py [--quick | --smoke] [--out DIR]

- FAT: the paper's unicycle controller (Fig. 2 gains, N = 2). Per control step: one
  evaluation of the law `(t, x, dhat) -> (u, dhat')`, jitted, called from Python (what a
  control loop calling JAX pays, dispatch included); the same law evaluated 10,000 times
  inside one compiled loop (its arithmetic alone); and the cost per closed-loop solver step
  of `fatjax.simulate` (run time / accepted steps; each step evaluates the law 6 times).
- MPC: a nonlinear MPC of the unicycle in CasADi (multiple shooting, RK4 per interval of
  dt = 0.1 s, horizon H = 15 intervals = 1.5 s, cost sum |x|^2 + 0.1 |u|^2 with a 10x
  terminal weight, inputs bounded by the FAT run's own peak |v|, |omega|, solved by IPOPT
  and warm-started from the previous solution, shifted). Per control step: the wall time
  of one IPOPT solve. Closed loop: the MPC's input held over each 0.1 s interval and the
  plant integrated exactly (RK4, 10 substeps).
- Both from x0 = (5 m, 5 m, pi) over 10 s: final state, peak input, and the time after
  which max_j |x_j| stays below 0.1 and below 0.01 ("never" within 10 s).
"""

from __future__ import annotations

import os
import statistics
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

import fatjax  # noqa: E402

DT, T1 = 0.1, 10.0
THRESHOLDS = (0.1, 0.01)


def _settling(ts, xs, threshold):
    inside = np.max(np.abs(xs), axis=1) < threshold
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    return float(ts[0] if outside.size == 0 else ts[min(outside[-1] + 1, len(ts) - 1)])


def fat(repeats: int) -> dict:
    system, controller, x0, t1 = fatjax.paper.unicycle(t1=T1)
    dhat = controller.init(system, x0)

    @jax.jit
    def law(t, x, dhat):
        feedback = controller(t, x, dhat, system)
        return feedback.u, feedback.zdot

    t = jnp.asarray(1.0)
    jax.block_until_ready(law(t, x0, dhat))

    def thousand_calls():
        for _ in range(1000):
            jax.block_until_ready(law(t, x0, dhat))

    calls = [_common.timed(thousand_calls)[1] / 1000 for _ in range(repeats)]

    @jax.jit
    def many(x):
        def body(i, carry):
            u, zdot = law(i * 1e-4, carry, dhat)
            return carry + 1e-9 * (u[0] + zdot[0, 0])

        return jax.lax.fori_loop(0, 10_000, body, x)

    jax.block_until_ready(many(x0))
    inner = [_common.timed(lambda: many(x0))[1] / 10_000 for _ in range(repeats)]
    call = lambda: fatjax.simulate(system, controller, x0, t1, n_points=int(T1 / DT) + 1)  # noqa: E731
    rollout, timing = _common.steady(call, repeats)
    ts, xs, us = np.asarray(rollout.ts), np.asarray(rollout.xs), np.asarray(rollout.us)
    return {
        "law_call_us": 1e6 * statistics.median(calls),
        "law_in_loop_us": 1e6 * statistics.median(inner),
        "closed_loop_step_us": 1e6 * timing["run_s_median"] / int(rollout.num_steps),
        "rollout_ms": 1e3 * timing["run_s_median"],
        "num_steps": int(rollout.num_steps),
        "final_state": xs[-1].tolist(),
        "peak_abs_input": np.max(np.abs(us), axis=0).tolist(),
        "settling_time": {str(th): _settling(ts, xs, th) for th in THRESHOLDS},
        "trajectory": {"t": ts.tolist(), "x": xs.tolist()},
    }


def _rk4(f, x, u, h, substeps):
    dt = h / substeps
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + dt / 2 * k1, u)
        k3 = f(x + dt / 2 * k2, u)
        k4 = f(x + dt * k3, u)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def mpc(horizon: int, bounds, steps: int) -> dict:
    import casadi as ca

    f = lambda x, u: ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1])
    X, U, P = ca.SX.sym("X", 3, horizon + 1), ca.SX.sym("U", 2, horizon), ca.SX.sym("P", 3)
    cost, constraints = 0, [X[:, 0] - P]
    for k in range(horizon):
        cost += ca.sumsqr(X[:, k]) + 0.1 * ca.sumsqr(U[:, k])
        constraints.append(X[:, k + 1] - _rk4(f, X[:, k], U[:, k], DT, 1))
    cost += 10 * ca.sumsqr(X[:, horizon])
    variables = ca.vertcat(ca.reshape(X, -1, 1), ca.reshape(U, -1, 1))
    problem = {"x": variables, "f": cost, "g": ca.vertcat(*constraints), "p": P}
    quiet = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-8}
    solver = ca.nlpsol("mpc", "ipopt", problem, quiet | {"ipopt.warm_start_init_point": "yes"})
    nx = 3 * (horizon + 1)
    lbx, ubx = -np.inf * np.ones(variables.shape[0]), np.inf * np.ones(variables.shape[0])
    lbx[nx:], ubx[nx:] = -np.tile(bounds, horizon), np.tile(bounds, horizon)  # U, column by column: (v, omega) a step
    limits = dict(lbx=lbx, ubx=ubx, lbg=np.zeros(3 * (horizon + 1)), ubg=np.zeros(3 * (horizon + 1)))
    plant = lambda x, u: np.array([u[0] * np.cos(x[2]), u[0] * np.sin(x[2]), u[1]])  # noqa: E731
    # Warm start: the solution shifted one interval, its last interval repeated.
    shift = lambda a: np.vstack([a[1:], a[-1:]]).ravel()
    x = np.array([5.0, 5.0, np.pi])
    guess = np.concatenate([np.tile(x, horizon + 1), np.zeros(2 * horizon)])
    lam_x, lam_g = np.zeros(variables.shape[0]), np.zeros(3 * (horizon + 1))
    ts, xs, us, solve_s, iterations, statuses = [0.0], [x.copy()], [], [], [], []
    for k in range(steps):
        sol, seconds = _common.timed(lambda: solver(x0=guess, p=x, lam_x0=lam_x, lam_g0=lam_g, **limits))
        solve_s.append(seconds)
        stats = solver.stats()
        iterations.append(int(stats.get("iter_count", -1)))
        statuses.append(stats.get("return_status", "?"))
        z = np.asarray(sol["x"]).ravel()
        lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        states, inputs = z[:nx].reshape(horizon + 1, 3), z[nx:].reshape(horizon, 2)
        u = inputs[0]
        x = _rk4(plant, x, u, DT, 10)
        guess = np.concatenate([shift(states), shift(inputs)])
        ts.append((k + 1) * DT)
        xs.append(x.copy())
        us.append(u)
    ts, xs, us, solve_s = np.asarray(ts), np.asarray(xs), np.asarray(us), np.asarray(solve_s)
    return {
        "horizon": horizon,
        "dt": DT,
        "input_bounds": list(bounds),
        "steps": steps,
        "solve_ms_median": 1e3 * float(np.median(solve_s)),
        "solve_ms_p90": 1e3 * float(np.quantile(solve_s, 0.9)),
        "solve_ms_max": 1e3 * float(solve_s.max()),
        "first_solve_ms": 1e3 * float(solve_s[0]),
        "ipopt_iterations_median": float(np.median(iterations)),
        "not_solved": int(sum(s != "Solve_Succeeded" for s in statuses)),
        "final_state": xs[-1].tolist(),
        "final_time": float(ts[-1]),
        "peak_abs_input": np.max(np.abs(us), axis=0).tolist(),
        "settling_time": {str(th): _settling(ts, xs, th) for th in THRESHOLDS},
        "trajectory": {"t": ts.tolist(), "x": xs.tolist()},
    }


def run(quick: bool = False, smoke: bool = False, out: str | None = None) -> dict:
    out = {"fat": fat(1 if smoke else 3 if quick else 7)}
    if not _common.have("casadi"):
        out["mpc"] = _common.skipped("casadi")
        return out
    steps = 5 if smoke else int(T1 / DT)
    out["mpc"] = mpc(15, out["fat"]["peak_abs_input"], steps)
    # FAT's time over MPC's: one control step (a law call from Python, or inside a compiled
    # loop), and the whole 10 s closed loop, where the FAT loop takes many solver steps per
    # MPC interval (its gains grow like e^t).
    mpc_step_us = out["mpc"]["solve_ms_median"] * 1e3
    out["time_vs_mpc"] = {
        "law_call": out["fat"]["law_call_us"] / mpc_step_us,
        "law_in_loop": out["fat"]["law_in_loop_us"] / mpc_step_us,
        "closed_loop": out["fat"]["rollout_ms"] * 1e3 / (mpc_step_us * steps),
    }
    return out


if __name__ == "__main__":
    _common.script_main(__doc__, run, "mpc")
