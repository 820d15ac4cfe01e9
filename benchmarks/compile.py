"""Compile time of `fatjax.simulate`, of `fatjax.montecarlo`'s chunk and of the tuning
step, and a check that a second call with new values (gains, x0, t1, delta) compiles
nothing.

    python benchmarks/compile.py [--quick] [--smoke] [--out DIR]

Compiles are counted with a `jax.monitoring` listener on XLA's backend-compile event
(every program XLA compiles, the eager one-op programs included), and their seconds
summed, apart from the tracing and lowering JAX does before. Each first call starts from
`jax.clear_caches()`; the Monte-Carlo study uses a chunk size no other benchmark uses, so
that its compiled chunk is not already cached.
"""

from __future__ import annotations

import os
import sys
import time
from collections import defaultdict

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

import fatjax  # noqa: E402

BACKEND = "/jax/core/compile/backend_compile_duration"
TRACE = "/jax/core/compile/jaxpr_trace_duration"
LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"


class CompileCounter:
    """Counts and times the compiles made while it is active (`with counter: ...`)."""

    def __init__(self):
        self.active = False
        self.events = []
        jax.monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, **kwargs):
        if self.active and event in (BACKEND, TRACE, LOWER):
            self.events.append((event, duration, kwargs.get("fun_name")))

    def __enter__(self):
        self.events, self.active, self.start = [], True, time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.active = False
        self.wall = time.perf_counter() - self.start

    def summary(self) -> dict:
        seconds, names = defaultdict(float), defaultdict(int)
        for event, duration, name in self.events:
            seconds[event] += duration
            if event == BACKEND:
                names[name] += 1
        return {
            "wall_s": self.wall,
            "compiles": sum(names.values()),
            "backend_compile_s": seconds[BACKEND],
            "trace_s": seconds[TRACE],
            "lower_s": seconds[LOWER],
            "programs": sorted(names.items(), key=lambda item: -item[1])[:8],
        }


def _new_unicycle_values():
    """The paper's unicycle with every value changed and the structure kept."""
    system, _, x0, t1 = fatjax.paper.unicycle()
    gain = fatjax.ExponentialGain(a=jnp.array([4.0, 6.0, 0.0]), b=jnp.array([0.0, 0.0, 1 / 40]), rate=0.9, t0=0.4)
    controller = fatjax.FATController(fatjax.Polynomial(2), gain, gamma=2.0)
    return system, controller, x0 * 0.8, t1 * 0.7


def simulate_compile(counter: CompileCounter) -> dict:
    setup = fatjax.paper.unicycle()
    jax.clear_caches()
    with counter:
        jax.block_until_ready(fatjax.simulate(*setup))
    first = counter.summary()
    _, run_s = _common.timed(lambda: fatjax.simulate(*setup))
    new = jax.block_until_ready(_new_unicycle_values())  # built before counting: its eager ops are not simulate's
    with counter:
        jax.block_until_ready(fatjax.simulate(*new))
    second = counter.summary()
    return {"first_call": first, "run_s": run_s, "second_call_new_values": second, "recompiled": second["compiles"] > 0}


def montecarlo_compile(counter: CompileCounter, smoke: bool) -> dict:
    chunk, n = 40, 40 if not smoke else 8  # a chunk length no other benchmark uses
    key = jax.random.key(0)
    system, controller, _, t1 = fatjax.paper.unicycle()
    with counter:
        first = fatjax.montecarlo(
            system, controller, None, n, key=key, t1=t1, execution=fatjax.Execution(chunk_size=chunk, progress=False)
        )
    one = counter.summary()
    system, controller, _, t1 = _new_unicycle_values()
    key = jax.random.key(1)
    with counter:
        second = fatjax.montecarlo(
            system, controller, None, n, key=key, t1=t1, execution=fatjax.Execution(chunk_size=chunk, progress=False)
        )
    two = counter.summary()
    return {
        "chunk": first.chunk_size,
        "compile_s_reported": first.compile_seconds,
        "first_call": one,
        "first_call_s": first.seconds,
        "second_call_new_values": two,
        "second_call_s": second.seconds,
        "recompiled": two["compiles"] > 0 or second.compile_seconds > 0,
    }


def tune_compile(counter: CompileCounter, smoke: bool) -> dict:
    system, controller, _, _ = fatjax.paper.unicycle()
    objective = fatjax.loss.Objective(system, t1=5.0, options=fatjax.SolveOptions(max_steps=4096))
    low, high = fatjax.default_box(system)
    x0s = jnp.asarray(np.random.default_rng(0).uniform(low, high, (4 if smoke else 16, 3)))

    def tune(controller, x0s):
        return fatjax.tune.tune(objective, controller, ("a", "b"), x0s, steps=2, progress=False)

    jax.clear_caches()
    with counter:
        tune(controller, x0s)
    first = counter.summary()
    _, new_controller, _, _ = _new_unicycle_values()
    new_x0s = jax.block_until_ready(x0s * 0.9)
    with counter:
        tune(new_controller, new_x0s)
    second = counter.summary()
    return {
        "batch": int(x0s.shape[0]),
        "steps": 2,
        "first_call": first,
        "second_call_new_values": second,
        "recompiled": second["compiles"] > 0,
    }


def run(quick: bool = False, smoke: bool = False) -> dict:
    counter = CompileCounter()
    results = {"simulate": simulate_compile(counter), "montecarlo_chunk": montecarlo_compile(counter, smoke)}
    if smoke:
        results["tune_step"] = {"skipped": "not run in --smoke mode (its compile takes tens of seconds)"}
    else:
        results["tune_step"] = tune_compile(counter, smoke)
    results["no_recompile_on_new_values"] = not any(
        results[k].get("recompiled", False) for k in ("simulate", "montecarlo_chunk", "tune_step")
    )
    return results


def print_table(results: dict) -> None:
    print(
        f"{'program':<18} {'first call s':>12} {'compiles':>8} "
        f"{'XLA compile s':>13} {'trace+lower s':>13} {'2nd call compiles':>17}"
    )
    for name in ("simulate", "montecarlo_chunk", "tune_step"):
        row = results[name]
        if "skipped" in row:
            print(f"{name:<18} {row['skipped']}")
            continue
        first, second = row["first_call"], row["second_call_new_values"]
        print(
            f"{name:<18} {first['wall_s']:>12.2f} {first['compiles']:>8} {first['backend_compile_s']:>13.2f} "
            f"{first['trace_s'] + first['lower_s']:>13.2f} {second['compiles']:>17}"
        )
    print(f"second call with new gain values, x0, t1 compiles nothing: {results['no_recompile_on_new_values']}")
    for name in ("simulate", "montecarlo_chunk", "tune_step"):
        if results[name].get("recompiled"):
            print(f"  {name} second call compiled: {results[name]['second_call_new_values']['programs']}")


def main():
    _common.script_main(__doc__, run, print_table, "compile")


if __name__ == "__main__":
    main()
