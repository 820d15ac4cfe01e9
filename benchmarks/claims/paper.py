"""The paper's own claims: its setups from its starts, over the basis order and the horizon,
and the accessibility rank of its section III."""

from __future__ import annotations

import tempfile

import numpy as np

from ._core import TOLERANCE, Claim, cli, close, fmt, in_process


def _paper() -> dict:
    report = cli("paper", "--out", tempfile.mkdtemp(prefix="claims-paper-"))
    return {
        name: {key: info[key] for key in ("state_names", "x0", "final_state")}
        | {"within_tol": [abs(value) < TOLERANCE for value in info["final_state"]], "num_steps": info["num_steps"]}
        for name, info in report.items()
    }


def _paper_render(published) -> str:
    rows = ["| system | state | x0 | x(t1) | within 1e-2 |", "| --- | --- | ---: | ---: | :---: |"]
    for system, info in published.items():
        for name, start, end, ok in zip(info["state_names"], info["x0"], info["final_state"], info["within_tol"]):
            start_text = "pi" if np.isclose(start, np.pi) else f"{start:g}"
            rows.append(f"| {system} | {name} | {start_text} | {end:.2e} | {'yes' if ok else '**no**'} |")
    return "\n".join(rows)


ORDERS, HORIZONS = range(5), (5.0, 10.0, 15.0)
BLOW_UP = 10.0  # a final error above this is a diverged loop: its size is not a result


def _order_horizon() -> dict:
    jax, fatjax = in_process()
    rows = {}
    for name, make in (("unicycle", fatjax.paper.unicycle), ("rolling-ball", fatjax.paper.rolling_ball)):
        for t1 in HORIZONS:
            for order in ORDERS:
                rollout = fatjax.simulate(*make(order=order, t1=t1), options=fatjax.SolveOptions(max_steps=200_000))
                final = np.abs(np.asarray(rollout.final_state))
                ok = bool(rollout.successful) and bool(np.all(np.isfinite(final)))
                rows[f"{name}/{t1:g}/{order}"] = {
                    "result": fatjax.result_name(rollout.result),
                    "within_tol": int(np.sum(final < TOLERANCE)) if ok else None,
                    "states": int(final.size),
                    "max_abs_final": float(final.max()) if ok else None,
                }
    return rows


def _order_horizon_check(published, measured) -> list[str]:
    problems = []
    for key, row in measured.items():
        was = dict(published[key])
        if was["max_abs_final"] is not None and row["max_abs_final"] is not None and was["max_abs_final"] > BLOW_UP:
            if row["max_abs_final"] <= BLOW_UP:
                problems.append(f"{key}: published a blow-up, measured {row['max_abs_final']:.3g}")
            was["max_abs_final"] = row["max_abs_final"]
        problems += close(was, row, rel=1e-2, atol=1e-6, where=key)
    return problems


def _order_horizon_render(published) -> str:
    header = "| system | t1 | " + " | ".join(f"N = {n}" for n in ORDERS) + " |"
    rows = [header, "| --- | --- | " + " | ".join("---" for _ in ORDERS) + " |"]
    for name in ("unicycle", "rolling-ball"):
        for t1 in HORIZONS:
            cells = []
            for order in ORDERS:
                row = published[f"{name}/{t1:g}/{order}"]
                if row["within_tol"] is None:
                    cells.append(row["result"].replace("_", " "))
                else:
                    largest = "blow-up (> 10)" if row["max_abs_final"] > BLOW_UP else fmt(row["max_abs_final"])
                    cells.append(f"{row['within_tol']}/{row['states']}, {largest}")
            rows.append(f"| {name.replace('-', ' ')} | {t1:g} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _accessibility() -> dict:
    return {
        "unicycle": cli("check", "unicycle")["rank"],
        "rolling-ball": cli("check", "rolling-ball")["rank"],
        "rolling-ball restructured": cli("check", "rolling-ball", "--restructured")["rank"],
    }


CLAIMS = (
    Claim(
        "paper", "fatjax paper --json", _paper, lambda p, m: close(p, m, rel=1e-3, atol=1e-9), _paper_render, quick=True
    ),
    Claim(
        "accessibility",
        "fatjax check unicycle; fatjax check rolling-ball [--restructured]",
        _accessibility,
        lambda published, measured: close(published, measured),
        quick=True,
    ),
    Claim(
        "order-horizon",
        "python benchmarks/claims --only order-horizon",
        _order_horizon,
        _order_horizon_check,
        _order_horizon_render,
    ),
)
