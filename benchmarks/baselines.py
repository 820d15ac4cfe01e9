"""Monte-Carlo throughput of fatjax against what a user had before, on both paper setups.

    python benchmarks/baselines.py [--quick] [--smoke] [--out DIR]

What `benchmarks/montecarlo.py` does not: the rolling ball as well as the unicycle, scipy's
LSODA as well as RK45, and a loop of python-control's `input_output_response`. Every
method solves the same closed loop (Fig. 2 / Fig. 4 gains, N = 2, delta = 0, R = 1,
t1 = 10 s) from the same initial states (fatjax's default box sampler, key 0) at
rtol = 1e-6, atol = 1e-8, saving the same 101-point grid, and each final state is checked
against fatjax's:

- fatjax: `fatjax.montecarlo` on all local devices (one per core) and on one;
- plain diffrax: the closed loop in plain `jax.numpy`, one `jax.vmap(diffrax.diffeqsolve)`
  (Tsit5, fatjax's PI step control) over all members in one call (the unicycle's field is
  benchmarks/montecarlo.py's);
- scipy: a Python loop of `solve_ivp` (RK45, LSODA) with the same field in numpy;
- python-control: a loop of `input_output_response` of the closed loop as a
  `NonlinearIOSystem` (no inputs; its default solver, RK45, at the same tolerances);
- numba (unicycle only): benchmarks/numba_baseline.py, the closed loop and diffrax's
  Tsit5 + PID step control written by hand and compiled by numba, `prange` over members on
  every core, on the same members; it must agree with fatjax member by member (final
  states, steps) and in the statistics (converged fraction, final-error quantiles).
  Its compile time (or numba cache load) is the first call on one member, apart.

The loops run over a subset of the members; their trajectories/s is the subset's count
over its total time (a loop's cost is linear in the count). Compile time is reported
apart; throughputs are steady-state (median of repeats) unless named "whole".
"""

from __future__ import annotations

import os
import statistics
import sys

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

_common.use_cpu_cores()

import fatjax  # noqa: E402
from fatjax import _defaults  # noqa: E402
from fatjax._options import MONTECARLO_OPTIONS  # noqa: E402

T1, RTOL, ATOL, N_POINTS = 10.0, 1e-6, 1e-8, 101
UNICYCLE_A, UNICYCLE_B = np.array([5.0, 5.0, 0.0]), np.array([0.0, 0.0, 1 / 50])
BALL_B = np.array([1 / 10, 1 / 10, 1 / 10, 1 / 2, 1 / 25])


def _unicycle_fields():
    try:
        import montecarlo  # benchmarks/montecarlo.py: one definition of the plain closed loop

        return montecarlo._plain_closed_loop()
    except (ImportError, AttributeError):  # pragma: no cover - that script is absent
        return _unicycle_fields_here()


def _unicycle_fields_here():
    def jax_field(t, state, args):
        x, dhat = state
        psi = jnp.stack([jnp.ones_like(t), t, t * t])
        ustar = -(UNICYCLE_A + UNICYCLE_B * jnp.exp(t + 0.5)) * x - psi @ dhat
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        v = c * ustar[0] + s * ustar[1]
        return jnp.stack([c * v, s * v, ustar[2]]), psi[:, None] * x[None, :]

    def numpy_field(t, y):
        x, dhat = y[:3], y[3:].reshape(3, 3)
        psi = np.array([1.0, t, t * t])
        ustar = -(UNICYCLE_A + UNICYCLE_B * np.exp(t + 0.5)) * x - psi @ dhat
        c, s = np.cos(x[2]), np.sin(x[2])
        v = c * ustar[0] + s * ustar[1]
        return np.concatenate([[c * v, s * v, ustar[2]], (psi[:, None] * x[None, :]).ravel()])

    return jax_field, numpy_field


def _ball_velocity(xp, x, w, R=1.0):
    """`P(x) u*` for the ball (the closed form of eq. 30, W = I), written out by hand."""
    sp, cp, s, c = xp.sin(x[4]), xp.cos(x[4]), xp.sin(x[3]), xp.cos(x[3])
    g1, e = 1 + R**2, 1 + R**2 * c**2
    D = g1 * e
    off = R**2 * sp * cp * s**2 / D
    p11 = R**2 * (R**2 * c**2 + sp**2 + cp**2 * c**2) / D
    p22 = R**2 * (1 + R**2 - R**2 * s**2 - sp**2 * s**2) / D
    p13, p23, p14, p24 = -R * cp * c / e, R * sp * c / e, R * sp / g1, R * cp / g1
    return (
        p11 * w[0] + off * w[1] + p13 * w[2] + p14 * w[3],
        off * w[0] + p22 * w[1] + p23 * w[2] + p24 * w[3],
        p13 * w[0] + p23 * w[1] + w[2] / e,
        p14 * w[0] + p24 * w[1] + w[3] / g1,
        w[4],
    )


def _ball_fields():
    def jax_field(t, state, args):
        x, dhat = state
        psi = jnp.stack([jnp.ones_like(t), t, t * t])
        ustar = -(BALL_B * jnp.exp(t + 0.5)) * x - psi @ dhat
        return jnp.stack(_ball_velocity(jnp, x, ustar)), psi[:, None] * x[None, :]

    def numpy_field(t, y):
        x, dhat = y[:5], y[5:].reshape(3, 5)
        psi = np.array([1.0, t, t * t])
        ustar = -(BALL_B * np.exp(t + 0.5)) * x - psi @ dhat
        return np.concatenate([_ball_velocity(np, x, ustar), (psi[:, None] * x[None, :]).ravel()])

    return jax_field, numpy_field


SETUPS = {
    "unicycle": (fatjax.paper.unicycle, _unicycle_fields),
    "rolling-ball": (fatjax.paper.rolling_ball, _ball_fields),
}


def _steady(function, repeats):
    value, first, times = _common.repeat(function, repeats)
    return value, {
        "first_call_s": first,
        "run_s": times,
        "run_s_median": statistics.median(times),
        "compile_s": max(first - statistics.median(times), 0.0),
    }


def _plain_diffrax(jax_field, m):
    ts = jnp.linspace(0.0, T1, N_POINTS)

    @jax.jit
    def plain(x0s):
        def one(x0):
            solution = diffrax.diffeqsolve(
                diffrax.ODETerm(jax_field),
                diffrax.Tsit5(),
                0.0,
                T1,
                None,
                (x0, jnp.zeros((3, m))),
                saveat=diffrax.SaveAt(ts=ts),
                stepsize_controller=diffrax.PIDController(
                    rtol=RTOL, atol=ATOL, pcoeff=_defaults.PCOEFF, icoeff=_defaults.ICOEFF
                ),
                max_steps=20_000,
                throw=False,
            )
            return solution.ys[0][-1], solution.stats["num_steps"]

        return jax.vmap(one)(x0s)

    return plain


def _control_system(numpy_field, m):
    import control

    return control.nlsys(lambda t, x, u, params: numpy_field(t, x), None, inputs=0, outputs=m + 3 * m, states=m + 3 * m)


def _loop(name, solve, x0s, reference, m):
    """Time `solve(x0) -> final x` over the rows of `x0s` in a Python loop."""
    times, errors = [], []
    for x0, ref in zip(x0s, reference):
        final, seconds = _common.timed(lambda: solve(x0))
        times.append(seconds)
        errors.append(float(np.max(np.abs(np.asarray(final)[:m] - ref))))
    return {
        "members": len(times),
        "loop_s": sum(times),
        "per_trajectory_s_median": statistics.median(times),
        "traj_per_s": len(times) / sum(times),
        "max_final_diff_vs_fatjax": max(errors),
    }


def run_setup(name: str, quick: bool, smoke: bool) -> dict:
    from scipy.integrate import solve_ivp

    make, fields = SETUPS[name]
    system, controller, _, t1 = make(t1=T1)
    m = system.state_dim
    ball = name == "rolling-ball"
    if smoke:
        n, subset, repeats = 8, 1, 1
    elif quick:
        n, subset, repeats = (64 if ball else 512), (2 if ball else 4), 2
    else:
        n, subset, repeats = (512 if ball else 4096), (8 if ball else 24), 3
    rows: dict[str, dict] = {}

    def study(devices, lockstep):
        return fatjax.montecarlo(
            system,
            controller,
            None,
            n,
            key=jax.random.key(0),
            t1=t1,
            n_points=N_POINTS,
            options=MONTECARLO_OPTIONS.replace(rtol=RTOL, atol=ATOL),
            solving=fatjax.Lockstep() if lockstep else fatjax.Independent(),
            # `chunk_size` is members a device: at most 512, and small enough that every
            # device has members of its own (a lockstep group is exactly `chunk_size`
            # members, so 512 ball members in one group of 512 left the second device
            # solving padding).
            execution=fatjax.Execution(chunk_size=min(-(-n // len(devices)), 512), devices=devices, progress=False),
        )

    device_sets = {f"{len(jax.local_devices())} devices": jax.local_devices()}
    if len(jax.local_devices()) > 1 and not smoke:
        device_sets["1 device"] = jax.local_devices()[:1]
    variants = {
        f"fatjax{' lockstep' if lockstep else ''} ({where})": (devices, lockstep)
        for lockstep in (False, True)
        for where, devices in device_sets.items()
    }
    reference = None
    for label, (devices, lockstep) in variants.items():
        first = study(devices, lockstep)
        reference = first if reference is None else reference
        times = [study(devices, lockstep).seconds for _ in range(repeats)]
        rows[label] = {
            "members": n,
            "first_call_s": first.seconds,
            "compile_s": first.compile_seconds,
            "run_s": times,
            "run_s_median": statistics.median(times),
            # Steps summed over members (a lockstep member counts its batch's steps) / wall / cores.
            "steps_total": int(np.sum(first.num_steps)),
            "cores": len(devices),
            "us_per_member_step": statistics.median(times) * len(devices) / max(int(np.sum(first.num_steps)), 1) * 1e6,
        }
    x0s, finals = reference.x0, reference.final_state

    jax_field, numpy_field = fields()
    plain = _plain_diffrax(jax_field, m)
    (final, steps), timing = _steady(lambda: plain(jnp.asarray(x0s)), repeats)
    rows["plain jax.vmap(diffrax)"] = {
        "members": n,
        **timing,
        "max_final_diff_vs_fatjax": float(np.max(np.abs(np.asarray(final) - finals))),
    }
    for row in rows.values():
        row["traj_per_s"] = n / row["run_s_median"]
        row["traj_per_s_whole"] = n / row["first_call_s"]

    ts = np.linspace(0.0, t1, N_POINTS)
    y0 = lambda x0: np.concatenate([x0, np.zeros(3 * m)])  # noqa: E731
    for method in ("RK45", "LSODA"):
        rows[f"scipy solve_ivp {method} loop"] = _loop(
            method,
            lambda x0: solve_ivp(numpy_field, (0.0, t1), y0(x0), method=method, t_eval=ts, rtol=RTOL, atol=ATOL).y[
                :, -1
            ],
            x0s[:subset],
            finals[:subset],
            m,
        )
    if _common.have("control"):
        import control

        closed = _control_system(numpy_field, m)
        rows["python-control input_output_response loop"] = _loop(
            "control",
            lambda x0: control.input_output_response(
                closed, ts, 0.0, y0(x0), solve_ivp_kwargs=dict(rtol=RTOL, atol=ATOL)
            ).states[:, -1],
            x0s[:subset],
            finals[:subset],
            m,
        )
    else:
        rows["python-control input_output_response loop"] = _common.skipped("control")

    if name == "unicycle":
        rows["numba prange Tsit5 (hand-written)"] = (
            _numba(reference, repeats) if _common.have("numba") else _common.skipped("numba")
        )

    # fatjax's number is its best variant (one device can win on a loaded machine).
    fat = max((rows[label] for label in variants), key=lambda row: row["traj_per_s"])
    fastest_scipy = max((k for k in rows if k.startswith("scipy")), key=lambda k: rows[k]["traj_per_s"])
    out = {
        "system": name,
        "n": n,
        "t1": t1,
        "rtol": RTOL,
        "atol": ATOL,
        "n_points": N_POINTS,
        "steps": {"median": float(np.median(reference.num_steps)), "max": int(reference.num_steps.max())},
        "n_failed": int(reference.n_failed),
        "rows": rows,
        "fastest_scipy": fastest_scipy,
        "speedup_vs_scipy": fat["traj_per_s"] / rows[fastest_scipy]["traj_per_s"],
        "speedup_vs_scipy_whole": fat["traj_per_s_whole"] / rows[fastest_scipy]["traj_per_s"],
        "speedup_vs_plain_diffrax": fat["traj_per_s"] / rows["plain jax.vmap(diffrax)"]["traj_per_s"],
        "speedup_vs_plain_diffrax_whole": fat["traj_per_s_whole"] / rows["plain jax.vmap(diffrax)"]["traj_per_s_whole"],
    }
    control_row = rows["python-control input_output_response loop"]
    if "traj_per_s" in control_row:
        out["speedup_vs_python_control"] = fat["traj_per_s"] / control_row["traj_per_s"]
    numba_row = rows.get("numba prange Tsit5 (hand-written)", {})
    if "traj_per_s" in numba_row:
        out["speedup_vs_numba"] = fat["traj_per_s"] / numba_row["traj_per_s"]
        out["fatjax_best"] = max(variants, key=lambda label: rows[label]["traj_per_s"])
        out["us_per_member_step"] = {
            label: rows[label]["us_per_member_step"] for label in [*variants, "numba prange Tsit5 (hand-written)"]
        }
        out["numba_statistics_check"] = numba_row["statistics_check"]
    return out


def _numba(reference, repeats: int) -> dict:
    """The numba baseline on fatjax's members (`reference`: a study without lockstep, whose
    members are solved one by one as numba solves them), checked against it."""
    import numba
    import numba_baseline

    x0s = reference.x0
    _, compile_s = _common.timed(lambda: numba_baseline.solve(x0s[:1]))  # compile, or load numba's cache
    cache = numba_baseline.cache_state("tsit5", "unicycle")
    out, timing = _steady(lambda: numba_baseline.solve(x0s), repeats)
    threads = numba.get_num_threads()
    steps_total = int(np.sum(out["num_steps"]))
    return {
        "members": len(x0s),
        **timing,
        "compile_s": compile_s,
        "compile_note": "first call on one member: numba compile, or a load of its on-disk cache (cache_hits)",
        **cache,
        "threads": threads,
        "threading_layer": numba.threading_layer(),
        "traj_per_s": len(x0s) / timing["run_s_median"],
        "traj_per_s_whole": len(x0s) / (compile_s + timing["first_call_s"]),
        "steps_total": steps_total,
        "cores": threads,
        "us_per_member_step": timing["run_s_median"] * threads / max(steps_total, 1) * 1e6,
        "max_final_diff_vs_fatjax": float(np.max(np.abs(out["final_state"] - reference.final_state))),
        "statistics_check": _compare_statistics(
            reference, out, numba_baseline.statistics(out, "unicycle", reference.tol)
        ),
    }


def _compare_statistics(reference, out, mine) -> dict:
    """numba's members against fatjax's: one by one (final states, steps, converged) and in
    the statistics a study reports (converged fraction, quantiles of the final error).
    They agree when they differ by no more than the two solvers' rounding could explain:
    final states within 1e-5, at most max(1, n / 1000) members on the other side of tol,
    quantiles within 1e-3 relative (1e-9 absolute below 1e-6)."""
    n = len(reference.x0)
    disagree = int(np.sum(out["converged"] != reference.converged))
    theirs = reference.final_abs_quantiles()
    rel = 0.0
    for state, qs in theirs.items():
        for q, value in qs.items():
            other = mine["final_abs_quantiles"][state][q]
            rel = max(rel, abs(other - value) / max(abs(value), 1e-6))
    final_diff = float(np.max(np.abs(out["final_state"] - reference.final_state)))
    agree = final_diff <= 1e-5 and disagree <= max(1, n // 1000) and rel <= 1e-3
    return {
        "members": n,
        "max_final_diff": final_diff,
        "steps_equal_fraction": float(np.mean(out["num_steps"] == reference.num_steps)),
        "max_steps_diff": int(np.max(np.abs(out["num_steps"] - reference.num_steps))),
        "converged_fraction": {"fatjax": reference.converged_fraction, "numba": mine["converged_fraction"]},
        "converged_disagreements": disagree,
        "final_abs_quantiles": {"fatjax": theirs, "numba": mine["final_abs_quantiles"]},
        "final_abs_quantiles_max_rel_diff": rel,
        "agree": bool(agree),
    }


def run(quick: bool = False, smoke: bool = False) -> dict:
    if not _common.have("scipy"):
        return _common.skipped("scipy")
    results = {name: run_setup(name, quick, smoke) for name in (("unicycle",) if smoke else SETUPS)}
    head = results["unicycle"]
    results["speedup_vs_scipy"] = head["speedup_vs_scipy"]
    results["speedup_vs_plain_diffrax"] = head["speedup_vs_plain_diffrax"]
    results["speedup_vs_numba"] = head.get("speedup_vs_numba")
    results["goals"] = {"speedup_vs_scipy": 500.0, "speedup_vs_plain_diffrax": 2.5}
    return results


def print_table(results: dict) -> None:
    if "skipped" in results:
        print(f"baselines: {results['skipped']}")
        return
    for name in SETUPS:
        if name not in results:
            continue
        setup = results[name]
        print(
            f"{name}: t1 = {setup['t1']:g} s, n = {setup['n']}, steps median "
            f"{setup['steps']['median']:g}, max {setup['steps']['max']}"
        )
        print(f"  {'method':<44} {'members':>7} {'traj/s':>10} {'compile s':>9} {'final diff':>10}")
        for label, row in setup["rows"].items():
            if "skipped" in row:
                print(f"  {label:<44} {row['skipped']}")
                continue
            diff = row.get("max_final_diff_vs_fatjax")
            print(
                f"  {label:<44} {row['members']:>7} {row['traj_per_s']:>10.1f} {row.get('compile_s', 0.0):>9.2f} "
                f"{'' if diff is None else f'{diff:.1e}':>10}"
            )
        print(
            f"  fatjax over fastest scipy ({setup['fastest_scipy']}): {setup['speedup_vs_scipy']:.1f}x (goal 500x); "
            f"over plain diffrax: {setup['speedup_vs_plain_diffrax']:.2f}x (goal 2.5x)"
            + (
                f"; over python-control: {setup['speedup_vs_python_control']:.1f}x"
                if "speedup_vs_python_control" in setup
                else ""
            )
        )
        if "speedup_vs_numba" in setup:
            check = setup["numba_statistics_check"]
            print(
                f"  fatjax ({setup['fatjax_best']}) over numba: {setup['speedup_vs_numba']:.2f}x; us per member-step "
                "(steps summed over members / wall / cores): "
                + ", ".join(f"{label} {us:.3f}" for label, us in setup["us_per_member_step"].items())
            )
            fractions = check["converged_fraction"]
            print(
                f"  numba against fatjax, member by member: final states within {check['max_final_diff']:.1e}, "
                f"steps equal for {100 * check['steps_equal_fraction']:.1f}% (max diff {check['max_steps_diff']}), "
                f"converged {fractions['numba']:.4f} against {fractions['fatjax']:.4f} "
                f"({check['converged_disagreements']} members differ), final-error quantiles within "
                f"{check['final_abs_quantiles_max_rel_diff']:.1e} relative: {'agree' if check['agree'] else 'DISAGREE'}"
            )


def main():
    _common.script_main(__doc__, run, print_table, "baselines")


if __name__ == "__main__":
    main()
