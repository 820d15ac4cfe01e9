"""The physical limit: floating-point operations per closed-loop right-hand side and per
solver step, fatjax's achieved rate against the machine's peak, and where the time goes.

    python benchmarks/flops.py [--quick] [--smoke] [--out DIR]

- Counts: XLA's own cost analysis (`jit(f).lower(...).compile().cost_analysis()`) of the
  paper unicycle's closed-loop field `(t, (x, dhat)) -> (x', dhat')` and of one Tsit5
  step (`solver.step`, 6 field evaluations and the stage sums) plus the PID controller's
  step-size update. Transcendentals (sin, cos, exp) are counted apart, as XLA does.
- Achieved rate: a vmapped batch of rollouts (the default-box initial states, key 0);
  lane-steps per second times FLOPs per step.
- Peak: cores x clock x float64 SIMD lanes x FMA units x 2 (assumptions printed; the
  clock is /proc/cpuinfo's, the FMA-unit count is assumed 2 for AVX-512 server cores).
- Where the time goes, at batch 1 and at a batch, all with a constant step (the same
  number of steps, so only the cost per step differs):
  a. fatjax's closed loop in `diffrax.diffeqsolve` (Tsit5, constant step);
  a2. the same with `fatjax.Tsit5Unrolled` (fatjax's default: the stages unrolled);
  b. the same solve with a trivial field of the same state shape (`-y`): diffrax's
     per-step machinery alone;
  c. a hand-written fixed-step Tsit5 loop (`lax.fori_loop`) with fatjax's field;
  d. that hand-written loop with the trivial field: the loop floor.
  (a - b) is the field's cost inside diffrax, (b - d) diffrax's per-step overhead over a
  bare loop, (c - d) the field's cost in a bare loop.
"""

from __future__ import annotations

import os
import re
import statistics
import sys

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

import fatjax  # noqa: E402

STEPS = 1000


def _cost(function, *args) -> dict:
    compiled = jax.jit(function).lower(*args).compile()
    analysis = compiled.cost_analysis()
    analysis = analysis[0] if isinstance(analysis, (list, tuple)) else analysis
    text = compiled.as_text()
    return {
        "flops": float(analysis.get("flops", float("nan"))),
        "transcendentals": float(analysis.get("transcendentals", 0.0)),
        "bytes_accessed": float(analysis.get("bytes accessed", float("nan"))),
        "hlo_instructions": len(re.findall(r"^\s+\S+ = ", text, flags=re.M)),
    }


def counts(system, controller, x0) -> dict:
    field = fatjax.closed_loop(system, controller)
    y0 = (x0, controller.init(system, x0))
    term = diffrax.ODETerm(field)
    solver = diffrax.Tsit5()
    t0, h = jnp.asarray(1.0), jnp.asarray(1e-3)
    state = solver.init(term, t0, t0 + h, y0, None)

    def step(y):
        y1, error, dense, _, _ = solver.step(term, t0, t0 + h, y, None, state, False)
        return y1, error

    rhs = _cost(lambda t, y: field(t, y, None), t0, y0)
    one_step = _cost(step, y0)
    size = int(sum(np.size(leaf) for leaf in jax.tree.leaves(y0)))
    a_lower, b, _ = _tsit5_tableau()
    tableau = diffrax.Tsit5().tableau
    coefficients = (
        sum(int(np.count_nonzero(row)) for row in a_lower)
        + int(np.count_nonzero(b))
        + int(np.count_nonzero(np.asarray(tableau.b_error)))
    )
    # By hand: 6 new field evaluations per step (FSAL), a multiply-add per tableau
    # coefficient per state for the stages, the solution and the error estimate, and the
    # PID controller's scaled RMS norm (about 4 flops per state).
    by_hand = 6 * rhs["flops"] + 2 * size * coefficients + 4 * size
    return {
        "rhs": rhs,
        "tsit5_step": one_step,
        "state_size": size,
        "tableau_coefficients": coefficients,
        "step_flops_by_hand": by_hand,
        "step_transcendentals_by_hand": 6 * rhs["transcendentals"],
    }


def peak(info: dict) -> dict:
    lanes = {"avx512": 8, "avx2": 4, "sse": 2}.get(info["simd"], 1)
    fma_units = 2 if info["simd"] == "avx512" else 2 if info["fma"] else 1
    ghz = (info.get("cpu_mhz") or 2000.0) / 1e3
    cores = info["cores"]
    return {
        "cores": cores,
        "ghz": ghz,
        "float64_lanes": lanes,
        "fma_units_per_core": fma_units,
        "flops_per_fma": 2,
        "peak_gflops_float64": cores * ghz * lanes * fma_units * 2,
        "peak_gflops_float64_one_core": ghz * lanes * fma_units * 2,
        "assumptions": "clock from /proc/cpuinfo (no turbo), 2 "
        "FMA units per core, float64 SIMD width from the CPU flags",
    }


def _tsit5_tableau():
    tableau = diffrax.Tsit5().tableau
    return [np.asarray(a) for a in tableau.a_lower], np.asarray(tableau.b_sol), np.asarray(tableau.c)


def _hand_tsit5(field, y0, h, steps):
    """A bare fixed-step Tsit5 in `lax.fori_loop`: the explicit stages and the solution sum."""
    a_lower, b, c = _tsit5_tableau()

    def axpy(y, terms):
        return jax.tree.map(lambda base, *ks: base + h * sum(w * k for w, k in zip(terms[0], ks)), y, *terms[1])

    def body(i, y):
        # t depends on the lane (as it does under adaptive steps), so that the gain and
        # basis are computed per lane here as inside diffrax.
        t = i * h + 0.0 * jax.tree.leaves(y)[0][0]
        ks = [field(t, y, None)]
        for row, ci in zip(a_lower, c):
            ks.append(field(t + ci * h, axpy(y, (row, ks)), None))
        return axpy(y, (b, ks))

    return jax.lax.fori_loop(0, steps, body, y0)


def _diffrax_const(field, y0, h, steps, solver=diffrax.Tsit5()):
    solution = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        solver,
        0.0,
        h * steps,
        h,
        y0,
        saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=diffrax.ConstantStepSize(),
        max_steps=steps + 1,
        throw=False,
    )
    return solution.ys


def breakdown(system, controller, x0s, repeats) -> dict:
    field = fatjax.closed_loop(system, controller)
    trivial = lambda t, y, args: jax.tree.map(lambda leaf: -leaf, y)  # noqa: E731
    h = 10.0 / STEPS
    variants = {
        "a_diffrax_fatjax_field": lambda x0: _diffrax_const(field, (x0, controller.init(system, x0)), h, STEPS),
        "a2_diffrax_unrolled_tsit5_fatjax_field": lambda x0: _diffrax_const(
            field, (x0, controller.init(system, x0)), h, STEPS, fatjax.Tsit5Unrolled()
        ),
        "b_diffrax_trivial_field": lambda x0: _diffrax_const(trivial, (x0, controller.init(system, x0)), h, STEPS),
        "c_bare_loop_fatjax_field": lambda x0: _hand_tsit5(field, (x0, controller.init(system, x0)), h, STEPS),
        "d_bare_loop_trivial_field": lambda x0: _hand_tsit5(trivial, (x0, controller.init(system, x0)), h, STEPS),
    }
    rows = {}
    for batch in sorted({1, x0s.shape[0]}):
        xs = x0s[:batch]
        row = {}
        for name, one in variants.items():
            run = jax.jit(jax.vmap(one))
            jax.block_until_ready(run(xs))
            # Interleaving-free minimum of repeats: these are micro-benchmarks on a shared
            # machine, and the minimum is the least disturbed measurement.
            times = [_common.timed(lambda: run(xs))[1] for _ in range(repeats)]
            row[name] = {
                "us_per_lane_step_min": 1e6 * min(times) / (batch * STEPS),
                "us_per_lane_step_median": 1e6 * statistics.median(times) / (batch * STEPS),
            }
        rows[str(batch)] = row
    return rows


def achieved(system, controller, x0s, flops_per_step, repeats) -> dict:
    options = fatjax.SolveOptions(max_steps=20_000)
    run = jax.jit(
        jax.vmap(lambda x: fatjax.simulate(system, controller, x, 10.0, n_points=2, options=options).num_steps)
    )
    steps = np.asarray(run(x0s))
    times = [_common.timed(lambda: run(x0s))[1] for _ in range(repeats)]
    seconds = statistics.median(times)
    # Under vmap every lane runs until the slowest is done: the hardware does max-steps
    # lane-steps, of which the sum of each lane's own steps is useful work.
    executed = steps.max() * steps.size
    return {
        "batch": int(steps.size),
        "run_s_median": seconds,
        "useful_lane_steps": int(steps.sum()),
        "executed_lane_steps": int(executed),
        "lane_efficiency": float(steps.sum() / executed),
        "us_per_lane_step": 1e6 * seconds / executed,
        "achieved_gflops": flops_per_step * steps.sum() / seconds / 1e9,
    }


def run(quick: bool = False, smoke: bool = False) -> dict:
    system, controller, x0, _ = fatjax.paper.unicycle()
    low, high = fatjax.default_box(system)
    batch = 8 if smoke else 256
    x0s = jnp.asarray(np.random.default_rng(0).uniform(low, high, (batch, 3)))
    repeats = 1 if smoke else 3 if quick else 7
    info = _common.machine()
    count = counts(system, controller, x0)
    limits = peak(info)
    step_flops = count["step_flops_by_hand"]
    rate = achieved(system, controller, x0s, step_flops, repeats)
    rate["fraction_of_peak"] = rate["achieved_gflops"] / limits["peak_gflops_float64"]
    rate["fraction_of_one_core_peak"] = rate["achieved_gflops"] / limits["peak_gflops_float64_one_core"]
    return {"counts": count, "peak": limits, "achieved": rate, "breakdown": breakdown(system, controller, x0s, repeats)}


def print_table(results: dict) -> None:
    c = results["counts"]
    for name in ("rhs", "tsit5_step"):
        row = c[name]
        if "error" in row:
            print(f"  {name}: {row['error']}")
            continue
        print(
            f"  {name:<20} {row['flops']:>7.0f} flops {row['transcendentals']:>4.0f} transcendentals "
            f"{row['bytes_accessed']:>7.0f} bytes {row['hlo_instructions']:>5} HLO instructions"
        )
    print(
        f"  one step by hand: {c['step_flops_by_hand']:.0f} flops + "
        f"{c['step_transcendentals_by_hand']:.0f} transcendentals "
        f"(6 x field + 2 x {c['state_size']} states x {c['tableau_coefficients']} "
        "tableau coefficients + norm); XLA's count of "
        f"solver.step is lower because it counts the stage loop's body once"
    )
    p, a = results["peak"], results["achieved"]
    print(
        f"  peak: {p['cores']} cores x {p['ghz']:.2f} GHz x "
        f"{p['float64_lanes']} lanes x {p['fma_units_per_core']} FMA x 2 = "
        f"{p['peak_gflops_float64']:.0f} GFLOP/s float64 ({p['assumptions']})"
    )
    print(
        f"  achieved (batch {a['batch']}): {a['achieved_gflops']:.3f} "
        f"GFLOP/s = {100 * a['fraction_of_peak']:.2f}% of peak "
        f"({100 * a['fraction_of_one_core_peak']:.2f}% of one core); {a['us_per_lane_step']:.2f} us per lane-step; "
        f"lane efficiency {100 * a['lane_efficiency']:.0f}%"
    )
    print("  where the time goes (us per lane-step, min of repeats; constant step, 1000 steps)")
    for batch, row in results["breakdown"].items():
        print(
            f"    batch {batch:>4}: "
            + "  ".join(f"{name}={value['us_per_lane_step_min']:.3f}" for name, value in row.items())
        )


def main():
    _common.script_main(__doc__, run, print_table, "flops")


if __name__ == "__main__":
    main()
