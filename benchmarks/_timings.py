"""The timing tables of the README and the site, rendered from the benchmarks' records: each
block between `<!-- timing: NAME -->` and `<!-- /timing -->` is `TABLES[NAME](records)`, with a
footer naming the records it read (date, commit, machine). `python benchmarks/run.py --render`
rewrites them; tests/test_benchmarks.py fails when one is not its rendering. Every ratio is a
time against the peer: below 1, fatjax is faster. Imports nothing but the standard library."""

from __future__ import annotations

import json
import os
import statistics

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
PLANTS = {"unicycle": "unicycle", "rolling-ball": "rolling ball"}


def load(folder: str = RESULTS) -> dict[str, dict]:
    """Every record in `folder`, by benchmark name (claims.json is the claims')."""
    records = {}
    for name in sorted(os.listdir(folder)):
        if name.endswith(".json") and name != "claims.json":
            with open(os.path.join(folder, name)) as file:
                records[name.removesuffix(".json")] = json.load(file)
    return records


def _footer(records: dict, *names: str) -> str:
    parts = []
    for name in names:
        r, m = records[name], records[name]["machine"]
        where = f"{m['cores']}-core {m['cpu_model']}, {m['memory_gib']} GiB, jax {m['jax']}"
        parts.append(f"`python benchmarks/{name}.py` on {r['date'][:10]} at commit {r['commit']} ({where})")
    return "\n\n*Measured by " + "; ".join(parts) + ".*"


def _ratio(value) -> str:
    return "-" if value is None else f"{value:.3g}"


def _spread(s: dict) -> str:
    """A ratio over alternating rounds: its median and range."""
    return f"{s['median']:.2f} ({s['min']:.2f}-{s['max']:.2f})" if len(s["rounds"]) > 1 else f"{s['median']:.2f}"


def _table(header: list[str], rows: list[list[str]], align: str = "---:") -> str:
    lines = ["| " + " | ".join(header) + " |", "| --- |" + f" {align} |" * (len(header) - 1)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def speed(records: dict) -> str:
    """The README's table: the time to an answer against each peer, both paper plants."""
    whole, base, gradients = (records[name]["results"] for name in ("whole_process", "baselines", "gradients"))
    sizes = {system: list(whole["plants"].get(system, {})) for system in PLANTS}

    def whole_row(i: int, label: str) -> list[str]:
        cells = []
        for system, n in sizes.items():
            ratios = whole["plants"][system][n[i]]["time_vs_numba"] if i < len(n) else {}
            cells.append(f"{_spread(ratios[label]['numba Tsit5, PI'])} at {int(n[i]):,}" if label in ratios else "-")
        return cells

    rows = [["whole process, defaults, against hand-written numba (same method and step control)"]]
    rows[0] += whole_row(0, "fatjax (defaults)")
    if all(len(s) > 1 for s in sizes.values()):
        rows.append(["the same, larger studies", *whole_row(1, "fatjax (defaults)")])
    choices = {label for s in whole["plants"].values() for size in s.values() for label in size["time_vs_numba"]}
    for label in sorted(choices - {"fatjax (defaults)"}):
        rows.append([f"the same with `{label.removeprefix('fatjax ')}`", *whole_row(0, label)])
    plain = whole["plain"]
    label = f"whole process against a plain `vmap(diffeqsolve)` script ({plain['members']:,} members)"
    rows.append([label, _spread(plain["time_vs_plain_diffrax"]), "-"])
    for key, label in (
        ("plain_diffrax", "plain `vmap(diffeqsolve)`, one call"),
        ("scipy", "the fastest scipy `solve_ivp` loop"),
        ("python_control", "a python-control loop"),
    ):
        cells = (_ratio(base[s]["time_vs"].get(key)) + f" at {base[s]['members']:,}" for s in PLANTS)
        rows.append([f"steady-state study against {label}", *cells])
    cells = (_ratio(gradients[s]["time_vs_forward"]) for s in PLANTS)
    rows.append(["a tuning gradient against its forward solve (batch 32)", *cells])
    table = _table(["time against", *PLANTS.values()], rows)
    return table + _footer(records, "whole_process", "baselines", "gradients")


def whole_process(records: dict) -> str:
    """Every whole-process row: wall time, accuracy, and time against numba with each step control."""
    whole = records["whole_process"]["results"]
    rows = []
    for system, sizes in whole["plants"].items():
        for n, size in sizes.items():
            for label, row in size["rows"].items():
                ratios = size["time_vs_numba"].get(label, {})
                error = row["accuracy"]["max_final_error_difference"]
                cold = "-" if row.get("cold_s") is None else f"{row['cold_s']:.1f}"
                against = (_spread(ratios[p]) if p in ratios else "-" for p in ("numba Tsit5, PI", "numba Tsit5, I"))
                wall = f"{statistics.median(row['wall_s']):.1f}"
                rows.append([f"{PLANTS[system]}, {int(n):,}", label, wall, cold, f"{error:.1e}", *against])
    header = "plant, members|command|wall s (warm)|wall s (cold)|largest final-error difference".split("|")
    header += ["time against numba Tsit5, PI", "against numba Tsit5, I"]
    return _table(header, rows) + _footer(records, "whole_process")


def baselines(records: dict) -> str:
    """Members solved a second at the largest size, and fatjax's time against each peer."""
    base = records["baselines"]["results"]
    largest = {system: list(plant["sizes"].values())[-1]["rows"] for system, plant in base.items()}
    cell = lambda row: row.get("skipped", "-") if "traj_per_s" not in row else f"{row['traj_per_s']:.4g}"
    rows = [[label, *(cell(largest[s].get(label, {})) for s in PLANTS)] for label in next(iter(largest.values()))]
    header = ["members solved a second", *(f"{PLANTS[s]} ({base[s]['members']:,})" for s in PLANTS)]
    return _table(header, rows) + _footer(records, "baselines")


def work_precision(records: dict) -> str:
    """The candidates' paired time against the bar, and the choice for both plants."""
    results = records["work_precision"]["results"]
    by = {}
    for plant, rows in results.get("confirm", {}).items():
        for row in rows:
            by.setdefault((row["method"], row["control"], row["rtol"]), {})[plant] = row["time_vs_bar"]
    rows = [[f"{m}, {c}, rtol {r:g}", *(_ratio(ratios.get(p)) for p in PLANTS)] for (m, c, r), ratios in by.items()]
    bar = ", ".join(str(v) for v in results["default"])
    chosen = (results.get("choice") or {}).get("both", {})
    note = f"\n\nChosen for both plants: {chosen.get('method')}, {chosen.get('control')}, rtol {chosen.get('rtol')}."
    table = _table([f"time against the bar ({bar}), paired rounds", *PLANTS.values()], rows)
    return table + (note if chosen else "") + _footer(records, "work_precision")


def gradients(records: dict) -> str:
    results = records["gradients"]["results"]
    cell = lambda adjoint: f"{_ratio(adjoint['time_vs_forward'])} ({adjoint['temp_mib'] or 0:.0f} MiB)"
    adjoints = next(iter(results.values()))["adjoints"]
    rows = [[f"`{name}`", *(cell(results[s]["adjoints"][name]) for s in PLANTS)] for name in adjoints]
    header = ["adjoint: time against the forward solve (peak memory)", *PLANTS.values()]
    return _table(header, rows) + _footer(records, "gradients")


def groups(records: dict) -> str:
    rows = []
    for r in records["groups"]["results"]["rows"]:
        group = f"{r['group']}{'' if r['lockstep'] else ' (independent)'}"
        error = f"{r['max_final_error_difference']:.1e}"
        rows.append([PLANTS[r["system"]], group, _ratio(r["cpu_time_vs_default"]), f"{r['steps_mean']:.0f}", error])
    header = "plant|members a device solves together|CPU time against the default (256)|steps, mean".split("|")
    header.append("largest final-error difference")
    return _table(header, rows) + _footer(records, "groups")


def mpc(records: dict) -> str:
    results = records["mpc"]["results"]
    if "time_vs_mpc" not in results:
        return "(casadi was not installed)" + _footer(records, "mpc")
    labels = {
        "law_call": "one control step, a jitted call from Python",
        "law_in_loop": "one control step, inside a compiled loop",
        "closed_loop": "the whole 10 s closed loop",
    }
    rows = [[labels[k], _ratio(v)] for k, v in results["time_vs_mpc"].items()]
    return _table(["FAT's time against a warm-started IPOPT MPC", "unicycle"], rows) + _footer(records, "mpc")


def noise(records: dict) -> str:
    check = records["noise"]["results"]["agreement"]
    rows = [
        [f"{r['threshold']:g}", f"{100 * r['fatjax']:.1f} %", f"{100 * r['reference']:.1f} %", f"{r['z']:+.2f}"]
        for r in check["rows"]
    ]
    header = [f"final error below (sigma {check['sigma']:g}, {check['n']:,} members)", "fatjax", "Euler-Maruyama", "z"]
    return _table(header, rows) + _footer(records, "noise")


# Block name -> (the records it reads, its rendering); a table of one record is named after it.
TABLES = {"speed": (("whole_process", "baselines", "gradients"), speed)} | {
    render.__name__.replace("_", "-"): ((render.__name__,), render)
    for render in (whole_process, baselines, work_precision, gradients, groups, mpc, noise)
}


def renderings(records: dict) -> dict[str, str]:
    """Every table whose records are all present (a run of some scripts renders some)."""
    return {name: render(records) for name, (needs, render) in TABLES.items() if set(needs) <= set(records)}
