"""Trajectories per second of `fatjax.montecarlo` against a scipy loop and a plain
`jax.vmap(diffrax.diffeqsolve)`, on the paper's unicycle setup (Fig. 2 gains, t1 = 10 s).

    python benchmarks/montecarlo.py [--quick] [--out DIR] [--cpu-devices K]

All three solve the same closed loop from the same initial states (fatjax's default box
sampler, seed 0) at rtol = 1e-6, atol = 1e-8 and save the same 101-point grid:
- scipy: a Python loop of `solve_ivp` (RK45, the Dormand-Prince pair closest to Tsit5)
  over a small subset of the members; its trajectories/s is 1 / (median seconds per
  trajectory), an extrapolation to the full set, and reported as such;
- plain: the closed loop written in plain `jax.numpy` (no fatjax), `jax.vmap` of one
  `diffrax.diffeqsolve` (Tsit5, fatjax's PI step control) over all members in one call, saving
  `(x, dhat)` on the grid, as one would write it by hand;
- plain, chunked: the same function called on fatjax-sized chunks in a Python loop (to
  show how much of the difference is chunk sizing alone);
- fatjax: `fatjax.montecarlo`, on one device and on all local devices.

Each is warmed up (the first call, compile included, is timed apart), then repeated; the
table gives the median. Ratios are given both for the steady state (medians) and for the
whole job (compile + one run). `--cpu-devices K` splits the CPU into K JAX devices (default:
one per core); it must be decided before JAX starts, so it applies to the whole process.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402


def _configure(cpu_devices: int | None) -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    _common.use_cpu_cores(cpu_devices)


def _plain_closed_loop():
    """The unicycle closed loop (eqs. 11, 12, 18, 20-22 with Fig. 2's gains, N = 2, delta = 0)
    in plain jax.numpy, and the same in numpy for scipy."""
    import jax.numpy as jnp
    import numpy as np

    a, b = np.array([5.0, 5.0, 0.0]), np.array([0.0, 0.0, 1 / 50])

    def jax_field(t, state, args):
        x, dhat = state
        psi = jnp.stack([jnp.ones_like(t), t, t * t])
        ustar = -(a + b * jnp.exp(t + 0.5)) * x - psi @ dhat
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        v = c * ustar[0] + s * ustar[1]  # u = G^T u*
        return jnp.stack([c * v, s * v, ustar[2]]), psi[:, None] * x[None, :]

    def numpy_field(t, y):
        x, dhat = y[:3], y[3:].reshape(3, 3)
        psi = np.array([1.0, t, t * t])
        ustar = -(a + b * np.exp(t + 0.5)) * x - psi @ dhat
        c, s = np.cos(x[2]), np.sin(x[2])
        v = c * ustar[0] + s * ustar[1]
        return np.concatenate([[c * v, s * v, ustar[2]], (psi[:, None] * x[None, :]).ravel()])

    return jax_field, numpy_field


def run(quick: bool = False) -> dict:
    import diffrax
    import jax
    import jax.numpy as jnp
    import numpy as np
    from scipy.integrate import solve_ivp

    import fatjax
    from fatjax import _defaults
    from fatjax._options import MONTECARLO_OPTIONS

    _configure(None)

    n = 1024 if quick else 4096
    scipy_subset = 4 if quick else 24
    repeats = 2 if quick else 3
    chunk = 512
    t1, rtol, atol, n_points = 10.0, 1e-6, 1e-8, 101
    setup = fatjax.paper.unicycle(t1=t1)
    ts = np.linspace(0.0, t1, n_points)
    jax_field, numpy_field = _plain_closed_loop()
    rows: dict[str, dict] = {}

    def fatjax_study(devices, lockstep):
        return fatjax.montecarlo(
            setup.system,
            setup.controller,
            None,
            n,
            key=jax.random.key(0),
            t1=t1,
            n_points=n_points,
            options=MONTECARLO_OPTIONS.replace(rtol=rtol, atol=atol),
            solving=fatjax.Lockstep() if lockstep else fatjax.Independent(),
            execution=fatjax.Execution(chunk_size=chunk, devices=devices, progress=False),
        )

    device_sets = {"1 device": jax.local_devices()[:1]}
    if len(jax.local_devices()) > 1:
        device_sets[f"{len(jax.local_devices())} devices"] = jax.local_devices()
    reference = None
    for lockstep in (False, True):
        for devices_name, devices in device_sets.items():
            name = f"fatjax{' lockstep' if lockstep else ''}, {devices_name}"
            first = fatjax_study(devices, lockstep)
            if reference is None:
                reference = first
            elif lockstep:
                # Lockstep members share step sizes: agreement to the tolerance, not the last digit.
                np.testing.assert_allclose(first.final_state, reference.final_state, atol=1e-4, err_msg=name)
            times = [fatjax_study(devices, lockstep).seconds for _ in range(repeats)]
            rows[name] = dict(members=n, first_call_s=first.seconds, compile_s=first.compile_seconds, run_s=times)
    x0s = reference.x0

    @jax.jit
    def plain(x0s):
        def one(x0):
            solution = diffrax.diffeqsolve(
                diffrax.ODETerm(jax_field),
                diffrax.Tsit5(),
                0.0,
                t1,
                None,
                (x0, jnp.zeros((3, 3))),
                saveat=diffrax.SaveAt(ts=jnp.asarray(ts)),
                stepsize_controller=diffrax.PIDController(
                    rtol=rtol, atol=atol, pcoeff=_defaults.PCOEFF, icoeff=_defaults.ICOEFF
                ),
                max_steps=20_000,
                throw=False,
            )
            return solution.ys, solution.result._value

        return jax.vmap(one)(x0s)

    def plain_all():
        (xs, _), result = jax.block_until_ready(plain(jnp.asarray(x0s)))
        return np.asarray(xs[:, -1]), np.asarray(result)

    def plain_chunked():
        finals = []
        for start in range(0, n, chunk):
            (xs, _), _ = plain(jnp.asarray(x0s[start : start + chunk]))
            finals.append(np.asarray(xs[:, -1]))
        return np.concatenate(finals), None

    for name, function in (("plain vmap, one call", plain_all), (f"plain vmap, chunks of {chunk}", plain_chunked)):
        (final, _), first, times = _common.repeat(function, repeats)
        rows[name] = dict(members=n, first_call_s=first, compile_s=first - statistics.median(times), run_s=times)
        np.testing.assert_allclose(final, reference.final_state, rtol=1e-7, atol=1e-9, err_msg=name)

    def scipy_one(x0):
        y0 = np.concatenate([x0, np.zeros(9)])
        return solve_ivp(numpy_field, (0.0, t1), y0, method="RK45", t_eval=ts, rtol=rtol, atol=atol).y[:3, -1]

    per_trajectory = []
    for i in range(scipy_subset):
        final, seconds = _common.timed(lambda: scipy_one(x0s[i]))
        per_trajectory.append(seconds)
        # A different solver: agreement to the tolerances, not to the last digit.
        np.testing.assert_allclose(final, reference.final_state[i], rtol=1e-3, atol=1e-4)
    seconds = statistics.median(per_trajectory)
    rows["scipy solve_ivp loop (extrapolated)"] = dict(
        members=scipy_subset, first_call_s=seconds * n, compile_s=0.0, run_s=[seconds * n]
    )

    for row in rows.values():
        row["run_s_median"] = statistics.median(row["run_s"])
        row["traj_per_s"] = n / row["run_s_median"]
        row["traj_per_s_whole"] = n / row["first_call_s"]
    best = max((name for name in rows if name.startswith("fatjax")), key=lambda name: rows[name]["traj_per_s"])
    ratios = {}
    for baseline in ("scipy solve_ivp loop (extrapolated)", "plain vmap, one call", f"plain vmap, chunks of {chunk}"):
        ratios[f"{best} / {baseline}"] = {
            "steady": rows[best]["traj_per_s"] / rows[baseline]["traj_per_s"],
            "whole": rows[best]["traj_per_s_whole"] / rows[baseline]["traj_per_s_whole"],
        }
    steps = reference.num_steps
    return {
        "setup": dict(system="unicycle", t1=t1, rtol=rtol, atol=atol, n_points=n_points, n=n, chunk=chunk, quick=quick),
        "steps": dict(min=int(steps.min()), median=float(np.median(steps)), max=int(steps.max())),
        "rows": rows,
        "ratios": ratios,
        "goals": {"vs scipy": 500.0, "vs plain vmap": 2.5},
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer members and repeats")
    parser.add_argument("--out", default="benchmarks/results", help="folder for montecarlo_script.json")
    parser.add_argument("--cpu-devices", type=int, help="JAX CPU devices (default: one per core)")
    args = parser.parse_args(argv)
    _configure(args.cpu_devices)
    results, seconds = _common.timed(lambda: run(args.quick))
    print(
        f"unicycle, t1 = {results['setup']['t1']:g} s, {results['setup']['n']} members, steps per member "
        f"{results['steps']['min']}..{results['steps']['max']} (median {results['steps']['median']:g})"
    )
    print(f"{'method':<38} {'traj/s':>9} {'incl. compile':>14} {'compile s':>10} {'run s (median)':>15}")
    for name, row in results["rows"].items():
        print(
            f"{name:<38} {row['traj_per_s']:>9.0f} {row['traj_per_s_whole']:>14.0f} "
            f"{row['compile_s']:>10.2f} {row['run_s_median']:>15.2f}"
        )
    for name, ratio in results["ratios"].items():
        print(f"{name}: {ratio['steady']:.1f}x steady, {ratio['whole']:.1f}x with compile")
    _common.save(args.out, "montecarlo_script", results, seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
