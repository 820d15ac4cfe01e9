"""The lockstep group size: what a study of each paper plant costs, and how accurate it is,
for each number of members a device solves together.

    python benchmarks/groups.py [--quick] [--smoke] [--out DIR]

Each plant's study (`fatjax.montecarlo`, the paper's setups, `N = 2`, `t1 = 10`, the
default box, key 0; unicycle 8,192 members, rolling ball 4,096) on every CPU device (one
per core) for `chunk_size` (members per device, one lockstep group) 64 ... 2048, and
without lockstep, in alternating rounds:

- the steady-state study's median wall and CPU time (its chunk compiled first by a small
  study); CPU time moves less than wall time on a shared machine;
- mean solver steps (a group steps as its hardest member needs) and the cost of one
  member-step on one core (`run s x devices / sum of members' steps`);
- the accuracy: the largest final-error difference to every member solved alone by
  Dopri8 at 1e-12, and the members a `1e-2` decision puts on the other side.

`cpu_time_vs_default` is each configuration's CPU time over the default group's: montecarlo's
default on a CPU (256, `fatjax.Execution.chunk_size=None`) is chosen from it.
"""

from __future__ import annotations

import os
import statistics
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

_common.use_cpu_cores()

import fatjax  # noqa: E402
from fatjax._defaults import CPU_CHUNK_SIZE  # noqa: E402

SETUPS = {"unicycle": fatjax.paper.unicycle, "rolling-ball": fatjax.paper.rolling_ball}


def run(quick: bool = False, smoke: bool = False, out: str | None = None) -> dict:
    """`{"rows": [...]}`, a row per plant and configuration (the module docstring says what each holds)."""
    if smoke:
        plants, groups, rounds = {"unicycle": 64}, (8, 32), 1
    elif quick:
        plants, groups, rounds = {"unicycle": 2048, "rolling-ball": 1024}, (128, 256, 1024), 2
    else:
        plants, groups, rounds = {"unicycle": 8192, "rolling-ball": 4096}, (64, 128, 256, 512, 1024, 2048), 4
    devices = jax.local_devices()
    rows = []
    for name, n in plants.items():
        setup = SETUPS[name]()
        key = jax.random.key(0)
        reference = _common.tight_reference(setup, fatjax.initial_states(fatjax.Box.default(setup.system), key, n))
        configurations = [(g, True) for g in groups] + [(groups[-1], False)]

        def study(group, lockstep, members=n):
            solving = fatjax.Lockstep() if lockstep else fatjax.Independent()
            execution = fatjax.Execution(chunk_size=group, progress=False)
            return fatjax.montecarlo(*setup[:2], n=members, key=key, t1=setup.t1, solving=solving, execution=execution)

        for group, lockstep in configurations:
            study(group, lockstep, min(n, 2 * group * len(devices)))  # compiles the chunk
        wall, cpu, results = {}, {}, {}
        for r in range(rounds):
            for configuration in configurations if r % 2 == 0 else configurations[::-1]:
                start = time.process_time()
                results[configuration] = result = study(*configuration)
                cpu.setdefault(configuration, []).append(time.process_time() - start)
                wall.setdefault(configuration, []).append(result.seconds - result.compile_seconds)
        for (group, lockstep), result in results.items():
            run_s = statistics.median(wall[group, lockstep])
            errors = _common.final_errors(setup.system, result.final_state)
            row = {
                "system": name,
                "group": group,
                "lockstep": lockstep,
                "n": n,
                "devices": len(devices),
                "rounds": rounds,
                "run_s": run_s,
                "cpu_s": statistics.median(cpu[group, lockstep]),
                "traj_per_s": n / run_s,
                "steps_mean": float(result.num_steps.mean()),
                "us_per_member_step_per_core": 1e6 * run_s * len(devices) / float(result.num_steps.sum()),
                "max_final_error_difference": float(np.max(np.abs(errors - reference))),
                "misclassified": int(np.sum((errors < _common.TOL) != (reference < _common.TOL))),
            }
            rows.append(row)
    for row in rows:  # CPU time against montecarlo's default group on a CPU, where it was measured
        default = [r for r in rows if (r["system"], r["group"], r["lockstep"]) == (row["system"], CPU_CHUNK_SIZE, True)]
        row["cpu_time_vs_default"] = row["cpu_s"] / default[0]["cpu_s"] if default else None
    return {"rows": rows}


if __name__ == "__main__":
    _common.script_main(__doc__, run, "groups")
