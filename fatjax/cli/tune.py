"""`fatjax tune SYSTEM [--controller NAME] ...`: tune a controller's gains by gradient
descent on a closed-loop cost, then compare them with the starting ones on a held-out
batch.

Defaults, and why:
- `--t1 5`: the paper's gains grow like `e^t`, so past ~5 s the closed loop is stiff,
  each rollout needs thousands of steps and the cost is dominated by a tail that no
  gain choice changes much; 5 s keeps the solves short and the landscape smooth.
- `--tune`: the parameters that matter and stay well conditioned. FAT on the unicycle:
  the constant position gains `a`, the heading gain's scale `b` and the adaptation gains
  `gamma`; on the ball: the gain scales `b`, growth rates `rate` and `gamma`; on the
  other plants (constant `K`): `k` and `gamma`. (Tuning the unicycle's `rate` too lets
  Adam walk into gains so stiff that every solve runs out of steps; that shows up as
  failed members.) `--controller plain`: the same gains without `gamma`; `polar` and
  `samson`: all of their (scalar) parameters.
- The cost: `Q = I`, `R = 0.01 I`, `Q_f = 10 I`: a small input weight so that faster
  convergence is not bought with unbounded inputs.
- `--objective running`: that quadratic cost. It rewards getting close fast, not ending
  exact: at `--t1 10 --tol 0.01` tuning it lowers the cost while the held-out fraction
  within `1e-2` falls. `terminal` (the log of the final error, each decade alike) and
  `converged` (a smooth count of the members within `--tol`, `--scale 1`: a sigmoid in
  the log error one factor `e` wide, fixed rather than annealed so that members far from
  `--tol` keep a gradient) aim at what a study measures. The held-out report gives the
  fraction within `--tol` at `--t1` with its 95 % Wilson interval whatever the objective.
- With `terminal` or `converged`, FAT on the unicycle also tunes `dhat0`, the initial
  estimates `dhat(0)` (the paper's are 0). With `dhat(0) = 0` the heading loop is closed
  on itself, `theta(t) = theta0 f(t)` for every start, and starts heading along `x` can
  never move sideways: no gain removes that band (notebook 06). A tuned `dhat(0)` gives the
  heading one start-independent turn that does, and it is what takes the held-out
  fraction within `1e-2` at `t1 = 10` to 100 % (the tuning guide).
- `--restarts`: optimisations from the starting values and from random perturbations of
  them, side by side in one compiled program; the winner is the one with the lowest loss
  on a validation batch of other starts. One optimisation path can land in a poor basin by
  accident (rounding-level changes to the code moved the unicycle's held-out fraction at
  1e-2 from 100 % to 77 % with one start); the tuning guide has the measured default.
- Keys: `--seed` is turned into one key here, split into the training batches', the
  validation batch's, the held-out batch's and the restarts' keys, so the three batches
  never share a start.
- Initial states uniform in the Monte-Carlo studies' default box
  (`fatjax.samplers.default_box`): unicycle `x, y` in `[-5, 5]` m, `theta` in
  `[-pi, pi]`; ball `u_b, v_b` in `[-1, 1]` m, angles in `[-pi, pi]`.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from .. import _defaults
from .. import tune as tuning
from .._options import OBJECTIVE_OPTIONS
from ..controller import FATController, with_robust, with_values
from ..loss import OBJECTIVES, Cost, Objective
from ..samplers import box_batches, default_box
from ._common import (
    UsageError,
    add_setup_arguments,
    add_solve_arguments,
    nonnegative_float,
    output_file,
    positive_float,
    positive_int,
    print_json,
    setup_from_args,
    solve_options,
)

# What of the paper's exponential gains to tune; the other setups have a constant K.
PAPER_GAINS = {"unicycle": "a,b", "rolling-ball": "b,rate"}
# FAT with an objective that measures the final error: also the initial estimates dhat(0),
# where that is what lets the objective be met (unicycle: see the module docstring).
FINAL_ERROR_EXTRA = {"unicycle": ",dhat0"}


def default_names(system: str, controller_name: str, controller, objective: str = "running") -> str:
    """The parameters `fatjax tune` tunes when `--tune` is not given (see the module docstring)."""
    if controller_name not in ("fat", "plain"):
        return ",".join(tuning.tunable(controller))
    gains = PAPER_GAINS.get(system, "k")
    if controller_name == "plain":
        return gains
    extra = FINAL_ERROR_EXTRA.get(system, "") if objective != "running" else ""
    return gains + ",gamma" + extra


def add_parser(subparsers):
    parser = subparsers.add_parser("tune", help="tune a controller's gains by gradient descent on a closed-loop cost")
    add_setup_arguments(parser, x0=False)
    add_solve_arguments(parser, pcoeff=_defaults.TUNING_PCOEFF, icoeff=_defaults.TUNING_ICOEFF)
    # One start is one device's program, so `start_jax` makes one device for it; restarts
    # are split over a device per core.
    parser.set_defaults(t1=_defaults.TUNING_T1, devices=lambda args: 1 if args.restarts == 1 else None)
    parser.add_argument(
        "--tune",
        metavar="NAMES",
        help="comma-separated parameters to tune, of "
        + "; ".join(f"{cls}: {','.join(names)}" for cls, names in tuning.TUNABLE.items())
        + ". Default: fat a,b,gamma (unicycle; a,b,gamma,dhat0 with --objective terminal or converged), "
        "b,rate,gamma (rolling-ball), k,gamma (others); plain the same without gamma; polar, samson all of theirs",
    )
    _add_optimiser_arguments(parser)
    _add_objective_arguments(parser)
    _add_output_arguments(parser)


def _add_optimiser_arguments(parser):
    """The optimisation: steps, batches, Adam, early stopping, restarts, the seed."""
    parser.add_argument(
        "--steps", type=positive_int, default=_defaults.TUNING_STEPS, help="optimiser steps (default %(default)s)"
    )
    parser.add_argument("--batch", type=positive_int, default=32, help="initial states per step (default %(default)s)")
    parser.add_argument(
        "--heldout", type=positive_int, default=256, help="held-out initial states (default %(default)s)"
    )
    parser.add_argument(
        "--lr", type=positive_float, default=_defaults.LEARNING_RATE, help="Adam learning rate (default %(default)s)"
    )
    parser.add_argument(
        "--clip",
        type=positive_float,
        default=_defaults.CLIP,
        help="gradient clipping, global norm (default %(default)s)",
    )
    parser.add_argument(
        "--patience",
        type=positive_int,
        default=25,
        help="stop after this many steps without improvement (default %(default)s)",
    )
    parser.add_argument("--resample", action="store_true", help="a fresh batch each step (default: one fixed batch)")
    parser.add_argument(
        "--restarts",
        type=positive_int,
        default=_defaults.TUNING_RESTARTS,
        help="optimisations side by side, from the starting values and perturbations of them; "
        "the winner is chosen on a validation batch (default %(default)s)",
    )
    parser.add_argument(
        "--spread",
        type=positive_float,
        default=_defaults.SPREAD,
        help="the restarts' perturbations: standard deviation in the unconstrained parameters "
        "(log of a positive one) (default %(default)s)",
    )
    parser.add_argument(
        "--validation",
        type=positive_int,
        default=256,
        help="validation initial states, on which the winning restart is chosen (default %(default)s)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="random seed of the batches and the restarts (default %(default)s)"
    )
    parser.add_argument(
        "--bias",
        type=nonnegative_float,
        default=0.0,
        help="constant disturbances uniform in [-BIAS, BIAS] per state (default 0: none)",
    )


def _add_objective_arguments(parser):
    """What is minimised: the objective, its weights and tolerance, the rollouts' step budget."""
    parser.add_argument(
        "--state-weight", type=nonnegative_float, default=1.0, help="Q = this * I (default %(default)s)"
    )
    parser.add_argument(
        "--input-weight", type=nonnegative_float, default=0.01, help="R = this * I (default %(default)s)"
    )
    parser.add_argument(
        "--terminal-weight", type=nonnegative_float, default=10.0, help="Q_f = this * I (default %(default)s)"
    )
    parser.add_argument(
        "--peak-weight", type=nonnegative_float, default=0.0, help="weight of the peak input (default %(default)s)"
    )
    parser.add_argument(
        "--max-steps",
        type=positive_int,
        default=_defaults.TUNING_MAX_STEPS,
        help="solver steps per rollout before it counts as failed (default %(default)s)",
    )
    parser.add_argument(
        "--tol", type=positive_float, default=0.05, help="converged: max_j |x_j(t1)| < TOL (default %(default)s)"
    )
    parser.add_argument(
        "--objective",
        choices=OBJECTIVES,
        default="running",
        help="what to minimise: running (the quadratic cost, default), terminal (log of the final error), "
        "converged (a smooth count of the members not within --tol)",
    )
    parser.add_argument(
        "--scale",
        type=positive_float,
        default=1.0,
        help="converged objective: sigmoid width in log(error) (default %(default)s: a factor e)",
    )


def _add_output_arguments(parser):
    """Where the result goes: parameter file, checkpoint, plot, JSON."""
    parser.add_argument(
        "--out",
        type=output_file(),
        metavar="FILE",
        help="write the tuned parameters here (JSON; load with --params FILE)",
    )
    parser.add_argument(
        "--checkpoint", type=output_file(), metavar="FILE", help="keep the best parameters so far here (JSON)"
    )
    parser.add_argument("--resume", action="store_true", help="start from --checkpoint's values")
    parser.add_argument(
        "--plot",
        type=output_file(plot=True),
        metavar="FILE",
        help="write the loss curve and the held-out final errors (PNG, PDF, ...)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args):
    if args.resume and not args.checkpoint:
        raise UsageError("--resume needs --checkpoint FILE")
    setup = setup_from_args(args)
    names = args.tune or default_names(args.system, args.controller, setup.controller, args.objective)
    objective = _objective(args, setup.system)
    batches, validation, heldout, restart_key = _batches(args, setup.system)
    start = time.perf_counter()
    result = tuning.tune(
        objective,
        setup.controller,
        names,
        batches,
        steps=args.steps,
        learning_rate=args.lr,
        clip=args.clip,
        key=restart_key,
        restarts=args.restarts,
        spread=args.spread,
        validation=validation if args.restarts > 1 else None,
        callbacks=[tuning.EarlyStopping(args.patience)]
        + ([tuning.Checkpoint(args.checkpoint, resume=args.resume)] if args.checkpoint else []),
        progress=not (args.quiet or args.json),
    )
    tune_seconds = time.perf_counter() - start
    evaluations = _heldout(args, objective, setup.controller, result.controller, heldout)
    info = _info(args, result, evaluations, _restarts(args, objective, result, validation), tune_seconds)
    if args.out:
        robust = getattr(getattr(result.controller, "robust", None), "name", None)  # its name, e.g. "tanh"
        tuning.save_params(
            args.out,
            result.values,
            controller=type(result.controller).__name__,
            system=args.system,
            t1=args.t1,
            robust=robust,
            loss=result.final_loss,
            heldout=info["heldout"],
        )
    if args.plot:
        _plot(args.plot, result, evaluations)
    if args.json:
        print_json(info)
        return 0
    print(_report(info))
    return 0


def _objective(args, system) -> Objective:
    cost = Cost(
        args.state_weight,
        args.input_weight,
        args.terminal_weight,
        peak_weight=args.peak_weight,
        kind=args.objective,
        tol=args.tol,
        scale=args.scale,
    )
    options = solve_options(args, OBJECTIVE_OPTIONS.replace(max_steps=args.max_steps))
    return Objective(system, cost, args.t1, options=options)


def _batches(args, system):
    """The training batches (one fixed batch, or a source of fresh ones with --resample),
    the validation and held-out starts, and the restarts' key."""
    low, high = default_box(system)
    sampler = box_batches(low, high, args.batch, args.bias)
    # The one place --seed becomes keys: training, validation and held-out starts from
    # keys of their own (never a start in two of them), and the restarts' perturbations.
    train_key, validation_key, heldout_key, restart_key = jax.random.split(jax.random.key(args.seed), 4)
    validation = box_batches(low, high, args.validation, args.bias)(validation_key)
    heldout = box_batches(low, high, args.heldout, args.bias)(heldout_key)
    return (sampler if args.resample else sampler(train_key)), validation, heldout, restart_key


def _heldout(args, objective, start, tuned, heldout) -> dict:
    """The held-out evaluations: the starting controller, the tuned one, and for FAT (tuned
    as tanh) the tuned one with the exact sign term."""
    evaluations = {
        "start": tuning.evaluate(objective, start, heldout, tol=args.tol),
        "tuned": tuning.evaluate(objective, tuned, heldout, tol=args.tol),
    }
    if isinstance(tuned, FATController):
        evaluations["tuned_sign"] = tuning.evaluate(objective, with_robust(tuned, "sign"), heldout, tol=args.tol)
    return evaluations


def _restarts(args, objective, result, validation) -> list[dict]:
    """Every restart's values, best loss and validation score."""
    return [
        {
            "params": run.values,
            "best_loss": run.best_loss,
            "best_step": run.best_step,
            "skipped_steps": run.skipped_steps,
            "validation": _summary(
                tuning.evaluate(objective, with_values(result.controller, run.values), validation, tol=args.tol)
            ),
        }
        for run in result.restarts
    ]


def _info(args, result, evaluations, restarts, tune_seconds) -> dict:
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
        "heldout": {name: _summary(e) for name, e in evaluations.items()},
    }


def _summary(evaluation: dict) -> dict:
    """An evaluation without its per-member errors (for the JSON and the parameter file)."""
    return {key: value for key, value in evaluation.items() if key != "final_errors"}


def _plot(path, result, evaluations):
    import matplotlib.pyplot as plt

    from .. import plot

    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    plot.loss_curve(result.loss_history, ax=left)
    plot.final_errors(
        {"start": evaluations["start"]["final_errors"], "tuned": evaluations["tuned"]["final_errors"]},
        tol=evaluations["tuned"]["tol"],
        ax=right,
    )
    figure.savefig(path, dpi=120)
    plt.close(figure)


def _report(info) -> str:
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
