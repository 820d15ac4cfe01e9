"""What `fatjax tune` reports: one JSON object (`--json`; the parameter file keeps its
held-out part), the text drawn from it, and the figure of the loss and the held-out final
errors (`--plot`)."""

from __future__ import annotations

import numpy as np


def info(args, result, evaluations, restarts, tune_seconds) -> dict:
    """The JSON report (`--json`; the text report is drawn from it)."""
    return {
        "system": args.system,
        "controller": args.controller,
        "t1": args.t1,
        "objective": args.objective,
        "tol": args.tol,
        "tuned": list(result.values),
        "steps": result.steps,
        "best_step": result.best_step,
        "stopped_early": result.stopped_early,
        "skipped_steps": result.skipped_steps,
        "initial_loss": result.initial_loss,
        "final_loss": result.final_loss,
        "loss_history": result.loss_history,
        "failed_history": result.failed_history,
        "params": result.values,
        "tune_seconds": tune_seconds,
        "restarts": restarts,
        "winner": result.winner,
        "chosen_on": "validation" if result.validated else "training",
        "validation_members": args.validation,
        "heldout_members": args.heldout,
        "seed": args.seed,
        "heldout": {name: summary(e) for name, e in evaluations.items()},
    }


def summary(evaluation: dict) -> dict:
    """An evaluation without its per-member errors (for the JSON and the parameter file)."""
    return {key: value for key, value in evaluation.items() if key != "final_errors"}


def figure(path, result, evaluations):
    """The loss curve beside the held-out final errors of the start and the tuned values."""
    import matplotlib.pyplot as plt

    from .. import plot

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    plot.loss_curve(result.loss_history, ax=left)
    plot.final_errors(
        {"start": evaluations["start"]["final_errors"], "tuned": evaluations["tuned"]["final_errors"]},
        tol=evaluations["tuned"]["tol"],
        ax=right,
    )
    fig.savefig(path, dpi=120)
    plt.close(fig)


def text(info) -> str:
    """The report as text, from the JSON object."""
    lines = [
        f"{info['system']}, {info['controller']}: tuned {', '.join(info['tuned'])} "
        f"over {info['steps']} steps in {info['tune_seconds']:.1f} s "
        f"(best at step {info['best_step']}{', stopped early' if info['stopped_early'] else ''})",
        f"  training loss ({info['objective']}): {info['initial_loss']:.4g} -> {info['final_loss']:.4g}",
    ]
    for name, value in info["params"].items():
        lines.append(f"  {name:>6} = {np.array2string(np.asarray(value), precision=4, max_line_width=120)}")
    if len(info["restarts"]) > 1:
        lines.append(
            f"  {len(info['restarts'])} restarts, chosen on {info['validation_members']} validation starts "
            f"(restart {info['winner']} won):"
        )
        for index, run in enumerate(info["restarts"]):
            v = run["validation"]
            low, high = v["converged_fraction_ci95"]
            lines.append(
                f"    restart {index}: training loss {run['best_loss']:.4g}, validation loss {v['loss']:.4g}, "
                f"< {v['tol']:g}: {v['converged_fraction']:.3f} [{low:.3f}, {high:.3f}]"
            )
    lines.append(
        f"  held-out: {info['heldout_members']} initial states (t1 = {info['t1']:g} s) drawn from --seed "
        f"{info['seed']}'s held-out key, apart from the training and validation starts; 95 % Wilson intervals:"
    )
    tol = info["heldout"]["start"]["tol"]
    lines.append(
        f"    {'':<11} {'loss':>10} {f'< {tol:g}':>10} {'95 % CI':>15} {'failed':>7} "
        f"{'err q50':>10} {'err q90':>10} {'peak |u|':>10}"
    )
    for name, e in info["heldout"].items():
        q = e["final_error_quantiles"]
        peak = e["peak_input"]["max"] if e["peak_input"] else float("nan")
        low, high = e["converged_fraction_ci95"]
        lines.append(
            f"    {name:<11} {e['loss']:>10.4g} {e['converged_fraction']:>10.3f} {f'[{low:.3f}, {high:.3f}]':>15} "
            f"{e['failed']:>7d} {q['0.5']:>10.3g} {q['0.9']:>10.3g} {peak:>10.3g}"
        )
    return "\n".join(lines)
