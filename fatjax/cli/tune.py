"""`fatjax tune SYSTEM [--controller NAME] ...`: tune a controller's gains by gradient
descent on a closed-loop cost, then compare them with the starting ones on a held-out
batch.

Defaults, and why (`fatjax._defaults` holds each value, and says why where the command
differs from the library):
- `--t1 5`: the paper's gains grow like `e^t`, so past that the closed loop is stiff,
  each rollout needs thousands of steps and the cost is dominated by a tail that no
  gain choice changes much; the shorter horizon keeps the solves short and the landscape
  smooth. `--tol` follows it: converged at tuning's horizon is looser than at a study's.
- `--tune`: the parameters that matter and stay well conditioned. FAT on the unicycle:
  the constant position gains `a`, the heading gain's scale `b` and the adaptation gains
  `gamma`; on the ball: the gain scales `b`, growth rates `rate` and `gamma`; on the
  other plants (constant `K`): `k` and `gamma`. (Tuning the unicycle's `rate` too lets
  Adam walk into gains so stiff that every solve runs out of steps; that shows up as
  failed members.) `--controller plain`: the same gains without `gamma`; `polar` and
  `samson`: all of their (scalar) parameters.
- The cost: `Q = I` as `fatjax.loss.Cost()`'s, and, unlike it, a small input weight `R`
  so that faster convergence is not bought with unbounded inputs, and a terminal weight
  `Q_f` so that where the state ends counts beside the transient.
- `--objective running`: that quadratic cost. It rewards getting close fast, not ending
  exact: at the studies' horizon and tolerance, tuning it lowers the cost while the
  held-out fraction within the tolerance falls. `terminal` (the log of the final error,
  each decade alike) and `converged` (a smooth count of the members within `--tol`,
  `--scale 1`: a sigmoid in the log error one factor `e` wide, fixed rather than annealed
  so that members far from `--tol` keep a gradient) aim at what a study measures. The
  held-out report gives the fraction within `--tol` at `--t1` with its 95 % Wilson
  interval whatever the objective.
- With `terminal` or `converged`, FAT on the unicycle also tunes `dhat0`, the initial
  estimates `dhat(0)` (the paper's are 0). With `dhat(0) = 0` the heading loop is closed
  on itself, `theta(t) = theta0 f(t)` for every start, and starts heading along `x` can
  never move sideways: no gain removes that band (notebook 06). A tuned `dhat(0)` gives the
  heading one start-independent turn that does, and it is what takes the held-out
  fraction within the studies' tolerance at their horizon to all of it (the tuning guide).
- `--restarts`: optimisations from the starting values and from random perturbations of
  them, side by side in one compiled program; the winner is the one with the lowest loss
  on a validation batch of other starts. One optimisation path can land in a poor basin by
  accident (a change of the code at rounding level can move one start's held-out fraction
  far); the tuning guide has the measured default.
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

from .. import _defaults
from .. import tune as tuning
from .._defaults import (
    BIAS,
    OBJECTIVE,
    PEAK_WEIGHT,
    SCALE,
    SEED,
    STATE_WEIGHT,
    TUNING_BATCH,
    TUNING_HELDOUT,
    TUNING_INPUT_WEIGHT,
    TUNING_PATIENCE,
    TUNING_TERMINAL_WEIGHT,
    TUNING_TOL,
    TUNING_VALIDATION,
)
from .._options import OBJECTIVE_OPTIONS
from ..controller import FATController, with_robust, with_values
from ..loss import OBJECTIVES, Cost, Objective
from ..samplers import box_batches, default_box
from . import _tune_report as report
from ._errors import UsageError
from ._output import print_json
from ._paths import output_file
from ._setup import add_setup_arguments, add_solve_arguments, setup_from_args, solve_options
from ._types import nonnegative_float, positive_float, positive_int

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
    add_setup_arguments(
        parser,
        x0=False,
        t1=_defaults.TUNING_T1,
        t1_why="shorter than the studies': past it the e^t gains make the loop stiff and the solves long",
    )
    add_solve_arguments(
        parser,
        pcoeff=_defaults.TUNING_PCOEFF,
        icoeff=_defaults.TUNING_ICOEFF,
        step_control_why="tuning keeps diffrax's integral controller: PI makes a tuning step no cheaper, and "
        "tuning's published results were measured with it",
    )
    # One start is one device's program, so `start_jax` makes one device for it; restarts
    # are split over a device per core.
    parser.set_defaults(devices=lambda args: 1 if args.restarts == 1 else None)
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
    parser.add_argument(
        "--batch", type=positive_int, default=TUNING_BATCH, help="initial states per step (default %(default)s)"
    )
    parser.add_argument(
        "--heldout", type=positive_int, default=TUNING_HELDOUT, help="held-out initial states (default %(default)s)"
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
        default=TUNING_PATIENCE,
        help="stop after this many steps without improvement (default %(default)s)",
    )
    parser.add_argument("--resample", action="store_true", help="a fresh batch each step (default: one fixed batch)")
    parser.add_argument(
        "--restarts",
        type=positive_int,
        default=_defaults.TUNING_RESTARTS,
        help="optimisations side by side, from the starting values and perturbations of them; "
        "the winner is chosen on a validation batch (default %(default)s, where fatjax.tune.tune runs one unless "
        "asked: one optimisation path can land in a poor basin by accident)",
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
        default=TUNING_VALIDATION,
        help="validation initial states, on which the winning restart is chosen (default %(default)s)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=SEED,
        help="random seed of the batches and the restarts (default %(default)s)",
    )
    parser.add_argument(
        "--bias",
        type=nonnegative_float,
        default=BIAS,
        help="constant disturbances uniform in [-BIAS, BIAS] per state (default 0: none)",
    )


def _add_objective_arguments(parser):
    """What is minimised: the objective, its weights and tolerance, the rollouts' step budget."""
    parser.add_argument(
        "--state-weight",
        type=nonnegative_float,
        default=STATE_WEIGHT,
        help="Q = this * I (default %(default)s)",
    )
    parser.add_argument(
        "--input-weight",
        type=nonnegative_float,
        default=TUNING_INPUT_WEIGHT,
        help="R = this * I (default %(default)s, where fatjax.loss.Cost has none: without it the optimiser buys a "
        "faster transient with ever larger inputs)",
    )
    parser.add_argument(
        "--terminal-weight",
        type=nonnegative_float,
        default=TUNING_TERMINAL_WEIGHT,
        help="Q_f = this * I (default %(default)s, where fatjax.loss.Cost has none: the running cost weighs the "
        "transient, this where the state ends at t1)",
    )
    parser.add_argument(
        "--peak-weight",
        type=nonnegative_float,
        default=PEAK_WEIGHT,
        help="weight of the peak input (default %(default)s)",
    )
    parser.add_argument(
        "--max-steps",
        type=positive_int,
        default=_defaults.TUNING_MAX_STEPS,
        help="solver steps per rollout before it counts as failed (default %(default)s)",
    )
    parser.add_argument(
        "--tol",
        type=positive_float,
        default=TUNING_TOL,
        help="converged: max_j |x_j(t1)| < TOL (default %(default)s, looser than the studies' "
        f"{_defaults.TOL}: tuning's horizon leaves the loop half their time to converge; the report and "
        "--objective converged use it)",
    )
    parser.add_argument(
        "--objective",
        choices=OBJECTIVES,
        default=OBJECTIVE,
        help="what to minimise: running (the quadratic cost, default), terminal (log of the final error), "
        "converged (a smooth count of the members not within --tol)",
    )
    parser.add_argument(
        "--scale",
        type=positive_float,
        default=SCALE,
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
    info = report.info(args, result, evaluations, _restarts(args, objective, result, validation), tune_seconds)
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
        report.figure(args.plot, result, evaluations)
    if args.json:
        print_json(info)
        return 0
    print(report.text(info))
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
            "validation": report.summary(
                tuning.evaluate(objective, with_values(result.controller, run.values), validation, tol=args.tol)
            ),
        }
        for run in result.restarts
    ]
