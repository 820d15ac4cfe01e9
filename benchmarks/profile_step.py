"""Where a lockstep step's time goes, kernel by kernel, traced back to the source line.

    python benchmarks/profile_step.py [--quick] [--smoke] [--out DIR]

One lockstep solve of the paper's unicycle (`fatjax.simulate_batch`, Fig. 2's gains,
`N = 2`, `t1 = 10`, 101 saved points; 1,024 members, `--quick` 256, `--smoke` 16) runs
under JAX's profiler, with XLA's optimised program written to a temporary folder. Each XLA
kernel the profiler timed is matched to its instruction in that program, whose metadata
names the Python frames that made it: the time is charged to the innermost frame in
`fatjax/` (else in diffrax). Printed: kernels per solver step, milliseconds per source
line, and the share of the step. Not run by run.py: it needs XLA_FLAGS set before JAX
starts, so it runs in a process of its own.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile

DUMP = tempfile.mkdtemp(prefix="fatjax-hlo-")
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_dump_to={DUMP} --xla_dump_hlo_pass_re=NONE"

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

import fatjax  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

_SECTIONS = ("FileNames", "FunctionNames", "FileLocations", "StackFrames")


def _frames(path: str):
    """`({instruction: stack frame id}, frame id -> [(file, function, line), ...] innermost first)`."""
    section, files, functions, locations, frames, instructions = None, {}, {}, {}, {}, {}
    for line in open(path).read().splitlines():
        if line in _SECTIONS:
            section = line
            continue
        numbered = re.match(r"(\d+) (.*)", line)
        if section is not None and numbered is None:
            section = None  # the tables come first; the program follows them
        if section is None:
            found = re.match(r"\s*(?:ROOT )?%(\S+) = .*stack_frame_id=(\d+)", line)
            if found:
                instructions[found.group(1)] = int(found.group(2))
            continue
        index, rest = int(numbered.group(1)), numbered.group(2)
        fields = dict(re.findall(r"(\w+)=(\d+)", rest))
        if section == "FileNames":
            files[index] = rest.strip('"')
        elif section == "FunctionNames":
            functions[index] = rest.strip('"')
        elif section == "FileLocations":
            locations[index] = (int(fields["file_name_id"]), int(fields["function_name_id"]), int(fields["line"]))
        else:
            frames[index] = (int(fields["file_location_id"]), int(fields.get("parent_frame_id", 0)))

    def chain(frame):
        out, seen = [], set()
        while frame in frames and frame not in seen:
            seen.add(frame)
            location, parent = frames[frame]
            file, function, line = locations[location]
            out.append((re.sub(r".*/(?=(fatjax|diffrax)/)", "", files[file]), functions[function], line))
            frame = parent
        return out

    return instructions, chain


def _source(chain) -> str:
    for prefix in ("fatjax/", "diffrax/"):
        for file, function, line in chain:
            if file.startswith(prefix):
                return f"{file}:{line} ({function})"
    return "other"


def run(quick: bool = False, smoke: bool = False) -> dict:
    batch = 16 if smoke else 256 if quick else 1024
    setup = fatjax.paper.unicycle()
    box = fatjax.Box.default(setup.system)
    x0s = jax.vmap(lambda key: box(key, 0))(jax.random.split(jax.random.key(0), batch))
    ts = jnp.linspace(0.0, setup.t1, 101)
    options = fatjax.SolveOptions(max_steps=20_000)  # montecarlo's

    def solve():
        return fatjax.simulate_batch(setup.system, setup.controller, x0s, setup.t1, ts=ts, options=options)

    jax.block_until_ready(solve())  # compiles
    _, seconds = _common.timed(lambda: jax.block_until_ready(solve()))
    with tempfile.TemporaryDirectory(prefix="fatjax-trace-") as where:
        with jax.profiler.trace(where, create_perfetto_trace=True):
            rollout = jax.block_until_ready(solve())
        (trace,) = glob.glob(os.path.join(where, "**", "*.trace.json.gz"), recursive=True)
        with gzip.open(trace) as file:
            events = json.load(file)
    events = events["traceEvents"] if isinstance(events, dict) else events
    (program,) = glob.glob(os.path.join(DUMP, "*jit__simulate.cpu_after_optimizations.txt"))
    instructions, chain = _frames(program)
    steps = int(rollout.num_steps[0])
    total, count = collections.Counter(), collections.Counter()
    for event in events:
        if event.get("ph") == "X" and event["name"] in instructions:
            total[event["name"]] += event.get("dur", 0)
            count[event["name"]] += 1
    # The kernels of the step loop run once per step (or per save, for the save loop's).
    per_step = [name for name in total if count[name] >= 0.9 * steps]
    by_source, kernels = collections.Counter(), collections.Counter()
    for name in per_step:
        source = _source(chain(instructions[name]))
        by_source[source] += total[name] / 1e3
        kernels[source] += 1
    profiled_ms = sum(by_source.values())
    return {
        "batch": batch,
        "steps": steps,
        "run_s_unprofiled": seconds,
        "us_per_member_step_unprofiled": 1e6 * seconds / (steps * batch),
        "kernels_per_step": len(per_step),
        "step_loop_ms_profiled": profiled_ms,
        "by_source": [
            {"source": source, "ms": ms, "share": ms / profiled_ms, "kernels": kernels[source]}
            for source, ms in by_source.most_common()
        ],
    }


def print_table(results: dict) -> None:
    print(
        f"lockstep unicycle, {results['batch']} members, {results['steps']} steps: "
        f"{results['us_per_member_step_unprofiled']:.3f} us per member-step unprofiled; "
        f"{results['kernels_per_step']} kernels per step"
    )
    print(f"  {'ms (profiled)':>13} {'share':>6} {'kernels':>7}  source")
    for row in results["by_source"][:20]:
        print(f"  {row['ms']:>13.1f} {row['share']:>6.1%} {row['kernels']:>7}  {row['source']}")


def main():
    _common.script_main(__doc__, run, print_table, "profile_step")


if __name__ == "__main__":
    main()
