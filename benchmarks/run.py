"""Run every benchmark, print one table, and with --json print one JSON object.

    python benchmarks/run.py [--quick | --smoke] [--only PART ...] [--json] [--out DIR]

- default (the full run, tens of minutes on 2 cores): every benchmark at full size; writes
  DIR/results.json, each script's own JSON, and the plots DIR/throughput_vs_batch.png and
  DIR/cost_vs_order.png.
- `--quick` (about five minutes on 2 cores): smaller batches and fewer repeats.
- `--smoke` (about a minute; CI): tiny sizes, to check that everything runs and that the
  JSON has its keys. Its numbers mean nothing.
- `--only PART ...` (`montecarlo`, `scaling`, `gradient`, `compile`, `mpc`, `flops`): those
  parts alone, each written to DIR/PART.json; DIR/results.json, the record of a whole run,
  and the plots are left as they are.

Parts whose optional packages are missing (scipy, control, casadi: `pip install
".[bench]"`) say "skipped: ... not installed" in their place instead of failing. The
scripts run in this one process, so JAX is configured here first: float64, and one CPU
device per core (fatjax.montecarlo splits its chunks over them).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import traceback

import jax

jax.config.update("jax_enable_x64", True)

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import _common  # noqa: E402

_common.use_cpu_cores()

GOALS = {
    "montecarlo.speedup_vs_scipy": (">=", 500.0),
    "montecarlo.speedup_vs_plain_diffrax": (">=", 2.5),
    "gradient.grad_over_forward": ("<=", 3.0),
}


def _part(name: str, function, log, seconds: dict):
    """`function()`, its output in the log and its wall clock in `seconds[name]`; a part
    that raises gives `{"error": ...}`."""
    print(f"[{name}] ...", file=log, flush=True)
    try:
        # The scripts' own progress output goes to the log, not to the JSON on stdout.
        with contextlib.redirect_stdout(log):
            value, seconds[name] = _common.timed(function)
    except Exception as error:  # one broken part must not hide the others' numbers
        traceback.print_exc(file=log)
        value, seconds[name] = {"error": f"{type(error).__name__}: {error}"}, None
    print(f"[{name}] {seconds[name] or 0:.0f} s", file=log, flush=True)
    return value


def _gradient(quick: bool, smoke: bool) -> dict:
    if smoke:
        return {
            "grad_over_forward": None,
            "skipped": "not run in --smoke mode (python benchmarks/gradients.py --quick)",
        }
    # In a process of its own, which starts JAX as `fatjax tune` does (one CPU device,
    # gradients.py's first lines); this one has a device per core for the Monte-Carlo parts.
    results = _common.child(
        f"import sys; sys.path.insert(0, {HERE!r}); import json, _common, gradients; "
        f"print(json.dumps(gradients.run({quick!r}), default=_common._plain))"
    )
    if "error" in results:
        raise RuntimeError(f"benchmarks/gradients.py failed: {results['error']}")
    by_system = {
        name: row["grad_over_forward"]
        for name, row in results.items()
        if isinstance(row, dict) and "grad_over_forward" in row
    }
    # The headline is the worst system's ratio (the goal must hold for each).
    headline = max(by_system.values()) if by_system else _find(results, "grad_over_forward")
    return {"grad_over_forward": headline, "by_system": by_system, "raw": results}


def _find(tree, key):
    """The first value named `key` in a nested result (depth first)."""
    if isinstance(tree, dict):
        if key in tree and isinstance(tree[key], (int, float)):
            return tree[key]
        for value in tree.values():
            found = _find(value, key)
            if found is not None:
                return found
    if isinstance(tree, list):
        for value in tree:
            found = _find(value, key)
            if found is not None:
                return found
    return None


def _montecarlo(quick: bool, smoke: bool) -> dict:
    import baselines

    results = baselines.run(quick, smoke)
    if "skipped" in results:
        return {"speedup_vs_scipy": None, "speedup_vs_plain_diffrax": None, "speedup_vs_numba": None, **results}
    out = {
        "speedup_vs_scipy": results["speedup_vs_scipy"],
        "speedup_vs_plain_diffrax": results["speedup_vs_plain_diffrax"],
        # fatjax's best throughput over the hand-written numba baseline (same members, same
        # process; None without numba). Not a goal in GOALS: a ratio to read, >= 1 is parity.
        "speedup_vs_numba": results.get("speedup_vs_numba"),
        "by_system": {
            name: {key: results[name][key] for key in results[name] if key.startswith("speedup")}
            for name in baselines.SETUPS
            if name in results
        },
        "raw": results,
    }
    if smoke:
        out["montecarlo_script"] = {"skipped": "not run in --smoke mode"}
    else:
        import montecarlo

        out["montecarlo_script"] = montecarlo.run(quick)
    return out


PARTS = ("montecarlo", "scaling", "gradient", "compile", "mpc", "flops")


def run(quick: bool = False, smoke: bool = False, log=sys.stderr, only=PARTS) -> dict:
    import compile as compile_benchmark
    import flops
    import mpc
    import scaling

    results = {"mode": "smoke" if smoke else "quick" if quick else "full", "seconds": {}}
    parts = {
        "montecarlo": lambda: _montecarlo(quick, smoke),
        "scaling": lambda: scaling.run(quick, smoke),
        "gradient": lambda: _gradient(quick, smoke),
        "compile": lambda: compile_benchmark.run(quick, smoke),
        "mpc": lambda: mpc.run(quick, smoke),
        "flops": lambda: flops.run(quick, smoke),
    }
    assert tuple(parts) == PARTS
    for name in only:
        results[name] = _part(name, parts[name], log, results["seconds"])
    results["goals"] = goals(results)
    return results


def goals(results: dict) -> dict:
    out = {}
    for path, (sense, target) in GOALS.items():
        section, key = path.split(".")
        value = (results.get(section) or {}).get(key)
        met = None if value is None else (value >= target if sense == ">=" else value <= target)
        out[path] = {"value": value, "goal": f"{sense} {target:g}", "met": met}
    return out


def print_table(results: dict, out=sys.stdout) -> None:
    import baselines
    import compile as compile_benchmark
    import flops
    import mpc
    import scaling

    with contextlib.redirect_stdout(out):
        m = _common.machine()
        print(
            f"machine: {m['cpu_model']}, {m['cores']} cores, {m['memory_gib']} GiB, {m['simd']}; jax {m['jax']}, "
            f"{m['devices']} devices; mode {results['mode']}"
        )
        for title, section, printer in (
            (
                "1. Monte-Carlo throughput against scipy, python-control, plain diffrax and numba",
                "montecarlo",
                lambda r: baselines.print_table(r["raw"]),
            ),
            ("2. scaling", "scaling", scaling.print_table),
            ("4. compile time", "compile", compile_benchmark.print_table),
            ("5. FAT against nonlinear MPC (unicycle)", "mpc", mpc.print_table),
            ("6. FLOPs, peak and where the time goes", "flops", flops.print_table),
        ):
            if section not in results:  # not run (--only)
                continue
            print(f"\n{title}")
            value = results[section]
            if "error" in value:
                print(f"  error: {value['error']}")
                continue
            try:
                printer(value)
            except Exception as error:  # a table that cannot print must not lose the JSON
                print(f"  (table not printable: {error!r})")
        if "gradient" in results:
            print("\n3. gradients")
            g = results["gradient"]
            print(
                f"  grad_over_forward (worst system) = {g.get('grad_over_forward')}"
                + (f" ({g['skipped']})" if "skipped" in g else "")
                + (f"; by system {g['by_system']}" if g.get("by_system") else "")
            )
        print("\ngoals")
        for path, goal in results["goals"].items():
            value = goal["value"]
            shown = "n/a" if value is None else f"{value:.2f}"
            verdict = "n/a" if goal["met"] is None else "met" if goal["met"] else "MISSED"
            print(f"  {path:<40} {shown:>10} (goal {goal['goal']}): {verdict}")


def plots(results: dict, folder: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    rows = [r for r in results["scaling"].get("batch_size", []) if "traj_per_s" in r]
    if rows:
        figure, axis = plt.subplots(figsize=(6, 4))
        for system, devices in sorted({(r["system"], r["devices"]) for r in rows}):
            mine = sorted((r for r in rows if r["system"] == system and r["devices"] == devices), key=lambda r: r["n"])
            axis.loglog(
                [r["n"] for r in mine], [r["traj_per_s"] for r in mine], "o-", label=f"{system}, {devices} device(s)"
            )
        axis.set_xlabel("batch size n (members)")
        axis.set_ylabel("trajectories / s (steady state)")
        axis.set_title("fatjax.montecarlo throughput, t1 = 10 s, chunk min(n, 512)")
        axis.grid(True, which="both", alpha=0.3)
        axis.legend()
        path = os.path.join(folder, "throughput_vs_batch.png")
        figure.tight_layout()
        figure.savefig(path, dpi=120)
        plt.close(figure)
        written.append(path)
    rows = results["scaling"].get("basis_order", [])
    if rows:
        figure, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
        for system in sorted({r["system"] for r in rows}):
            mine = [r for r in rows if r["system"] == system]
            left.semilogy([r["order"] for r in mine], [r["run_ms"] for r in mine], "o-", label=system)
            right.plot([r["order"] for r in mine], [r["us_per_step"] for r in mine], "o-", label=system)
        left.set_xlabel("basis order N")
        left.set_ylabel("one rollout, ms (t1 = 10 s)")
        right.set_xlabel("basis order N")
        right.set_ylabel("us per accepted step")
        for axis in (left, right):
            axis.grid(True, alpha=0.3)
            axis.legend()
        figure.suptitle("cost against basis order (rollouts that hit max_steps stop at 100,000 steps)")
        path = os.path.join(folder, "cost_vs_order.png")
        figure.tight_layout()
        figure.savefig(path, dpi=120)
        plt.close(figure)
        written.append(path)
    return written


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="about five minutes on 2 cores")
    size.add_argument("--smoke", action="store_true", help="tiny sizes, about a minute: checks that it runs")
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object on stdout (the table goes to stderr)"
    )
    parser.add_argument(
        "--out", default=None, help="folder for results.json, each script's JSON and (full run) the plots"
    )
    parser.add_argument("--only", nargs="+", choices=PARTS, metavar="PART", help=f"run only these: {', '.join(PARTS)}")
    args = parser.parse_args(argv)
    whole = args.only is None
    results, seconds = _common.timed(lambda: run(args.quick, args.smoke, only=args.only or PARTS))
    if args.out is not None:
        for name, part_seconds in results["seconds"].items():
            _common.save(args.out, name, results[name], part_seconds)
        if whole:  # the whole run's record and plots; --only leaves them as they are
            if not (args.quick or args.smoke):
                results["plots"] = [os.path.basename(path) for path in plots(results, args.out)]
            _common.save(args.out, "results", results, seconds)
    table = io.StringIO()
    print_table(results, table)
    if args.json:
        sys.stderr.write(table.getvalue())
        json.dump(_common.record("results", results, seconds), sys.stdout, default=_common._plain)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(table.getvalue())
    return 0


if __name__ == "__main__":
    sys.exit(main())
