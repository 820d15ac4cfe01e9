"""How fatjax's cost grows: with the batch size, the basis order N, the state dimension
(the chained form), and with the float width (float32 against float64).

    python benchmarks/scaling.py [--quick] [--smoke] [--out DIR]

- Batch size: `fatjax.montecarlo` of the paper's unicycle and ball (Fig. 2 / Fig. 4 gains,
  N = 2, t1 = 10, rtol 1e-6, atol 1e-8, initial states uniform on the default box, key 0)
  for n members; whole-call throughput with the compile (first call) reported apart.
  The chunk is `min(n, 512)` on one device (montecarlo's default is 1024; 512 is what these
  sizes were measured with); the last rows run
  the same studies with the chunk split over every CPU device (JAX is started with one
  CPU device per core).
- Basis order: one rollout of the paper's unicycle (and ball) for N = 0..8: steps, run
  time, time per step, the solver's result.
- State dimension: `fatjax.ChainedForm(n)`, n = 3..10 (generic Cholesky pseudoinverse),
  constant gain 1, N = 2, t1 = 10 from `x0 = (0.5, ..., 0.5)`: time per step of one rollout
  and of a vmapped batch of 64.
- float32 against float64: the same batch of 64 initial states in both widths; run time,
  steps, and the largest final-state difference of the float32 run from the float64 one.
"""

from __future__ import annotations

import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

_common.use_cpu_cores()

import fatjax  # noqa: E402

SETUPS = {"unicycle": fatjax.paper.unicycle, "rolling-ball": fatjax.paper.rolling_ball}


def _montecarlo(name: str, n: int, chunk: int, repeats: int, devices) -> dict:
    system, controller, _, t1 = SETUPS[name]()

    def study():
        return fatjax.montecarlo(
            system,
            controller,
            n=n,
            key=jax.random.key(0),
            t1=t1,
            execution=fatjax.Execution(chunk_size=min(n, chunk), devices=devices, progress=False),
        )

    # Studies of more than 2048 members run once: every chunk after the first is steady
    # state already, and the chunk (512) was compiled by the smaller studies before.
    first = study()
    runs = [study() for _ in range(repeats)] if n <= 2048 else [first]
    seconds = [r.seconds for r in runs]
    median = float(np.median(seconds))
    steps = first.num_steps
    return {
        "system": name,
        "n": n,
        "chunk": first.chunk_size,
        "devices": first.devices,
        "traj_per_s": n / median,
        "run_s_median": median,
        "run_s_spread": max(seconds) - min(seconds),
        "compile_s": float(first.compile_seconds),
        "first_call_s": float(first.seconds),
        "steps_mean": float(steps.mean()),
        "steps_max": int(steps.max()),
        "n_failed": int(first.n_failed),
    }


def batch_size(quick: bool, smoke: bool) -> list[dict]:
    if smoke:
        jobs, repeats = [("unicycle", 8)], 1
    elif quick:
        jobs, repeats = [("unicycle", n) for n in (1, 8, 64, 512)] + [("rolling-ball", n) for n in (1, 64)], 2
    else:
        jobs = [("unicycle", n) for n in (1, 10, 100, 1000, 10_000, 100_000)] + [
            ("rolling-ball", n) for n in (1, 10, 100, 1000, 10_000)
        ]
        repeats = 3
    rows = []
    one = jax.local_devices()[:1]
    for name, n in jobs:
        # Big studies once: they take minutes, and their spread is small against that.
        rows.append(_montecarlo(name, n, 512, repeats, one))
    if len(jax.local_devices()) > 1:
        # The same studies split over every device (one per core): where the 2 cores help.
        for name, n in jobs:
            if smoke or 512 <= n <= 10_000:
                rows.append(_montecarlo(name, n, 512, repeats, jax.local_devices()))
    return rows


def basis_order(quick: bool, smoke: bool) -> list[dict]:
    orders = (1,) if smoke else range(9)
    names = ("unicycle",) if smoke or quick else ("unicycle", "rolling-ball")
    repeats = 1 if smoke else 3
    rows = []
    options = fatjax.SolveOptions(max_steps=100_000)
    for name in names:
        for order in orders:
            system, controller, x0, t1 = SETUPS[name](order=order)
            call = lambda: fatjax.simulate(system, controller, x0, t1, n_points=101, options=options)  # noqa: E731
            rollout, first = _common.timed(call)
            timing = _common.measure(call, repeats, warmup=False)
            timing["compile_s"] = max(first - timing["median_s"], 0.0)
            steps = int(rollout.num_steps)
            rows.append(
                {
                    "system": name,
                    "order": order,
                    "result": fatjax.result_name(rollout.result),
                    "num_steps": steps,
                    "run_ms": 1e3 * timing["median_s"],
                    "spread_ms": 1e3 * timing["spread_s"],
                    "compile_s": timing["compile_s"],
                    "us_per_step": 1e6 * timing["median_s"] / steps,
                    "max_abs_final": float(np.max(np.abs(np.asarray(rollout.final_state)))),
                }
            )
    return rows


def state_dimension(quick: bool, smoke: bool) -> list[dict] | dict:
    if not hasattr(fatjax, "ChainedForm"):
        return {"skipped": "fatjax.ChainedForm not available in this version"}
    dims = (3,) if smoke else (3, 6, 10) if quick else range(3, 11)
    batch, repeats = (8, 1) if smoke else (64, 3)
    rows = []
    for n in dims:
        system = fatjax.ChainedForm(n)
        controller = fatjax.FATController(fatjax.Polynomial(2), fatjax.ConstantGain(1.0))
        x0 = jnp.full(n, 0.5)
        one = lambda: fatjax.simulate(system, controller, x0, 10.0, n_points=2)  # noqa: E731
        rollout, first = _common.timed(one)
        single = _common.measure(one, repeats, warmup=False)
        single["compile_s"] = max(first - single["median_s"], 0.0)
        x0s = x0 * jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, (batch, n)))
        many = eqx.filter_jit(jax.vmap(lambda x: fatjax.simulate(system, controller, x, 10.0, n_points=2).num_steps))
        steps = np.asarray(many(x0s))
        batched = _common.measure(lambda: many(x0s), repeats)
        rows.append(
            {
                "n": n,
                "inputs": 2,
                "augmented_states": n + 3 * n,
                "result": fatjax.result_name(rollout.result),
                "num_steps": int(rollout.num_steps),
                "us_per_step": 1e6 * single["median_s"] / int(rollout.num_steps),
                "batch": batch,
                "batch_traj_per_s": batch / batched["median_s"],
                "batch_us_per_lane_step": 1e6 * batched["median_s"] / (batch * int(steps.max())),
                "compile_s": single["compile_s"],
            }
        )
    return rows


def float_width(quick: bool, smoke: bool) -> list[dict]:
    batch, repeats = (8, 1) if smoke else (64, 3)
    names = ("unicycle",) if smoke else ("unicycle", "rolling-ball")
    rows = []
    for name in names:
        system, controller, _, t1 = SETUPS[name]()
        low, high = fatjax.default_box(system)
        x0s = np.random.default_rng(0).uniform(low, high, (batch, len(low)))
        options = fatjax.SolveOptions(max_steps=20_000)
        run = eqx.filter_jit(
            jax.vmap(lambda x: fatjax.simulate(system, controller, x, t1, n_points=2, options=options))
        )
        finals = {}
        for dtype in (jnp.float64, jnp.float32):
            x = jnp.asarray(x0s, dtype)
            rollout, first = _common.timed(lambda: run(x))
            timing = _common.measure(lambda: run(x), repeats, warmup=False)
            timing["compile_s"] = max(first - timing["median_s"], 0.0)
            finals[dtype] = np.asarray(rollout.final_state, np.float64)
            ok = np.asarray(rollout.successful)
            rows.append(
                {
                    "system": name,
                    "dtype": jnp.dtype(dtype).name,
                    "batch": batch,
                    "run_ms": 1e3 * timing["median_s"],
                    "spread_ms": 1e3 * timing["spread_s"],
                    "traj_per_s": batch / timing["median_s"],
                    "compile_s": timing["compile_s"],
                    "steps_mean": float(np.mean(rollout.num_steps)),
                    "steps_max": int(np.max(rollout.num_steps)),
                    "n_failed": int(np.sum(~ok)),
                }
            )
        both = np.isfinite(finals[jnp.float32]).all(axis=1) & np.isfinite(finals[jnp.float64]).all(axis=1)
        error = np.abs(finals[jnp.float32] - finals[jnp.float64])[both]
        rows[-1]["max_final_error_vs_float64"] = float(error.max()) if error.size else float("nan")
        rows[-1]["median_final_error_vs_float64"] = float(np.median(error.max(axis=1))) if error.size else float("nan")
        rows[-1]["speedup_vs_float64"] = rows[-2]["run_ms"] / rows[-1]["run_ms"]
    return rows


def run(quick: bool = False, smoke: bool = False) -> dict:
    return {
        "batch_size": batch_size(quick, smoke),
        "basis_order": basis_order(quick, smoke),
        "state_dimension": state_dimension(quick, smoke),
        "float_width": float_width(quick, smoke),
    }


def print_table(results: dict) -> None:
    print("throughput against batch size (fatjax.montecarlo, chunk = min(n, 512))")
    print(
        f"  {'system':<13} {'n':>7} {'devices':>7} {'traj/s':>9} {'run s':>8} {'compile s':>9} {'steps mean/max':>15}"
    )
    for row in results["batch_size"]:
        if "traj_per_s" in row:
            print(
                f"  {row['system']:<13} {row['n']:>7} {row['devices']:>7} "
                f"{row['traj_per_s']:>9.1f} {row['run_s_median']:>8.2f} "
                f"{row['compile_s']:>9.2f} {row['steps_mean']:>8.0f}/{row['steps_max']:<6}"
            )
        else:
            print(f"  {row}")
    print("cost against basis order N (one rollout, t1 = 10)")
    print(
        f"  {'system':<13} {'N':>2} {'steps':>7} {'run ms':>8} "
        f"{'us/step':>8} {'compile s':>9} {'result':<18} {'max|x(t1)|':>10}"
    )
    for row in results["basis_order"]:
        print(
            f"  {row['system']:<13} {row['order']:>2} {row['num_steps']:>7} "
            f"{row['run_ms']:>8.1f} {row['us_per_step']:>8.2f} "
            f"{row['compile_s']:>9.2f} {row['result']:<18} {row['max_abs_final']:>10.1e}"
        )
    print("cost against state dimension (chained form, N = 2)")
    if isinstance(results["state_dimension"], dict):
        print(f"  {results['state_dimension']}")
    else:
        print(f"  {'n':>3} {'steps':>7} {'us/step (1)':>11} {'us/lane-step (batch)':>21} {'batch traj/s':>12}")
        for row in results["state_dimension"]:
            print(
                f"  {row['n']:>3} {row['num_steps']:>7} {row['us_per_step']:>11.2f} "
                f"{row['batch_us_per_lane_step']:>21.2f} {row['batch_traj_per_s']:>12.1f}"
            )
    print("float32 against float64 (vmapped batch)")
    print(
        f"  {'system':<13} {'dtype':<8} {'batch':>5} {'run ms':>8} {'traj/s':>8} "
        f"{'steps mean/max':>15} {'failed':>6} {'max err vs f64':>14}"
    )
    for row in results["float_width"]:
        error = row.get("max_final_error_vs_float64")
        print(
            f"  {row['system']:<13} {row['dtype']:<8} {row['batch']:>5} "
            f"{row['run_ms']:>8.1f} {row['traj_per_s']:>8.1f} "
            f"{row['steps_mean']:>8.0f}/{row['steps_max']:<6} "
            f"{row['n_failed']:>6} {'' if error is None else f'{error:.1e}':>14}"
        )


def main():
    _common.script_main(__doc__, run, print_table, "scaling")


if __name__ == "__main__":
    main()
