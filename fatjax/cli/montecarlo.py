"""`fatjax montecarlo SYSTEM --n N ...`: a Monte-Carlo stability study, as a table or JSON,
and a figure."""

from __future__ import annotations

import argparse
import math

from .. import _defaults
from .._defaults import SEED
from ._errors import UsageError
from ._machine import add_machine_arguments
from ._output import print_json
from ._paths import TABLE_FORMATS, output_dir, output_file
from ._samplers import add_sampler_arguments, random_sampler
from ._setup import add_setup_arguments, add_solve_arguments, setup_from_args, solve_options
from ._types import finite_float, integer, nonnegative_float, nonnegative_int, positive_float, positive_int


def half_width(text: str) -> float:
    """argparse type of --until-ci: a 95 % interval's half-width, in (0, 0.5)."""
    value = finite_float(text)
    if not 0 < value < 0.5:
        raise argparse.ArgumentTypeError(f"expected a half-width in (0, 0.5) (e.g. 0.01), got {text!r}")
    return value


def add_parser(subparsers):
    parser = subparsers.add_parser("montecarlo", help="a Monte-Carlo stability study over many initial conditions")
    add_setup_arguments(parser, x0=False)
    _add_size_arguments(parser)
    _add_solving_arguments(parser)
    _add_sampling_arguments(parser)
    _add_output_arguments(parser)
    add_machine_arguments(parser)


def _add_size_arguments(parser):
    """How many members, from which seed, in which chunks, judged against which tolerance."""
    parser.add_argument(
        "--n",
        type=positive_int,
        required=True,
        help="number of members (for --sampler grid, a square: 1681 = 41^2); with --until-ci, the most to use",
    )
    parser.add_argument(
        "--until-ci",
        type=half_width,
        metavar="H",
        help="a sequential study: add members (a chunk at a time) until the converged fraction's 95 %% "
        "interval has half-width <= H, --n at most; the result is the fixed-size study of the size it stopped at",
    )
    parser.add_argument("--seed", type=nonnegative_int, default=SEED, help="root random seed (default %(default)s)")
    parser.add_argument(
        "--chunk",
        type=positive_int,
        default=None,
        help="members a device solves per compiled chunk, in lockstep one group (default "
        f"{_defaults.CPU_CHUNK_SIZE} on a CPU, {_defaults.ACCELERATOR_CHUNK_SIZE} on an accelerator)",
    )
    parser.add_argument(
        "--tol",
        type=positive_float,
        default=_defaults.TOL,
        help="converged means max_j |x_j(t1)| < tol (default %(default)s)",
    )


def _add_solving_arguments(parser):
    """How each member is solved: the method and tolerances, the save grid, the step budget,
    lockstep, the retry."""
    add_solve_arguments(parser)
    parser.add_argument(
        "--n-points",
        type=integer(2),
        default=_defaults.N_POINTS,
        help="save times over [0, t1] for settling time and peaks (default %(default)s)",
    )
    parser.add_argument(
        "--max-steps",
        type=positive_int,
        default=_defaults.STUDY_MAX_STEPS,
        help="solver steps per member before it counts as failed (default %(default)s)",
    )
    parser.add_argument(
        "--lockstep",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="--lockstep (the default): solve each group of --chunk members as one ODE with one step size, "
        "the solver's bookkeeping paid once a step for the group; a member's numbers then depend on --chunk within "
        "the solver's tolerance, "
        "not on the device count. --no-lockstep: solve each member on its own, "
        "bitwise independent of --chunk and of the devices",
    )
    parser.add_argument("--retry", action="store_true", help="re-run failed members with Kvaerno5 and 10x --max-steps")


def _add_sampling_arguments(parser):
    """Where the members start, and what perturbs their plants."""
    add_sampler_arguments(parser, grid=True)
    parser.add_argument(
        "--bias",
        type=nonnegative_float,
        metavar="B",
        help="add a constant disturbance, uniform in [-B, B] per state and member",
    )
    parser.add_argument(
        "--sinusoid",
        type=nonnegative_float,
        metavar="A",
        help="add a 1 Hz sinusoidal disturbance of amplitude A and random phase",
    )
    parser.add_argument(
        "--radius-spread",
        type=nonnegative_float,
        metavar="S",
        help="rolling-ball: scale the radius by a factor uniform in [1-S, 1+S]",
    )
    parser.add_argument(
        "--noise",
        type=nonnegative_float,
        metavar="SIGMA",
        help="process noise: dx = (G u + xi) dt + SIGMA dW, one Brownian path per member; members are then "
        "solved one by one with fixed steps (--noise-dt) by diffrax's ShARK",
    )
    parser.add_argument(
        "--noise-dt",
        type=positive_float,
        default=_defaults.NOISE_DT,
        metavar="DT",
        help="--noise: the fixed step in s (default %(default)s; stable while DT times the largest gain is below ~2)",
    )


def _add_output_arguments(parser):
    """Where the study goes: its folder, a figure, a table, JSON."""
    parser.add_argument(
        "--out",
        type=output_dir,
        metavar="DIR",
        help="write each finished chunk to DIR (made if missing); resume a study found there",
    )
    parser.add_argument(
        "--plot", type=output_file(plot=True), metavar="FILE", help="write an overview figure (PNG, PDF, ...)"
    )
    parser.add_argument(
        "--table",
        type=output_file(formats=TABLE_FORMATS),
        metavar="FILE",
        help="write one row per member (x0, final state and error, converged, settling time, peaks, steps, "
        "result, and any --bias/--sinusoid/--radius-spread draws) to FILE.csv, FILE.npz (numpy's, one array "
        'a column), or FILE.parquet (needs pandas and pyarrow: pip install "fatjax[tables]")',
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object (and no progress bar)")


def _sampler(args, setup):
    if args.sampler != "grid":
        return random_sampler(args, setup)
    from ..samplers import Grid

    m = setup.system.state_dim
    if args.until_ci is not None:
        raise UsageError("--until-ci needs a random --sampler (box or gauss): a grid's first members are not a sample")
    side = math.isqrt(args.n)
    if side * side != args.n:
        raise UsageError(
            f"--sampler grid needs --n to be a square number (e.g. {side * side} or {(side + 1) ** 2}), got {args.n}"
        )
    if max(args.grid_states) >= m or args.grid_states[0] == args.grid_states[1]:
        raise UsageError(f"--grid-states takes two different state indices below {m} for {args.system}")
    return Grid.default(setup.system, setup.x0, states=args.grid_states, shape=(side, side))


def _perturbations(args):
    from ..samplers import RandomBias, RandomSinusoid, ScaleParameter

    perturbations = []
    if args.bias is not None:
        perturbations.append(RandomBias(args.bias))
    if args.sinusoid is not None:
        perturbations.append(RandomSinusoid(args.sinusoid, 1.0))
    if args.radius_spread is not None:
        if args.system != "rolling-ball":
            raise UsageError("--radius-spread applies only to rolling-ball")
        if args.radius_spread >= 1:
            raise UsageError(f"--radius-spread must be below 1, got {args.radius_spread}")
        perturbations.append(ScaleParameter("radius", args.radius_spread))
    return perturbations


def _percent(fraction: float) -> str:
    return "nan" if fraction is None or not math.isfinite(fraction) else f"{100 * fraction:.2f}"


def _interval(ci) -> str:
    return f"95 % interval {_percent(ci[0])} to {_percent(ci[1])} %"


def _table(info: dict) -> str:
    lines = [
        f"{info['system']}: {info['n']} members, t1 = {info['t1']:g} "
        f"s, tol = {info['tol']:g}, sampler {info['sampler']}"
        + ("" if info["noise"] is None else f", process noise sigma = {info['noise']:g}"),
    ]
    if info["until_ci"] is not None:
        ci = info["converged_fraction_ci95"]
        half = (ci[1] - ci[0]) / 2 if all(c is not None and math.isfinite(c) for c in ci) else float("nan")
        reached = "reached" if half <= info["until_ci"] else "not reached"
        lines.append(
            f"  sequential: {info['n']} of at most {info['cap']} members; "
            f"interval half-width {_percent(half)} % (asked <= {_percent(info['until_ci'])} %: {reached})"
        )
    lines += [
        f"  failed: {info['n_failed']} "
        f"({', '.join(f'{k} {v}' for k, v in info['failures'].items()) or 'none'}), retried: {info['n_retried']}; "
        f"{_percent(info['n_failed'] / info['n'])} % of all members, {_interval(info['failed_fraction_ci95'])}",
        f"  every state within tol at t1: {info['n_converged']} of {info['n'] - info['n_failed']} successful members "
        f"({_percent(info['converged_fraction'])} %, {_interval(info['converged_fraction_ci95'])})",
        f"  {'state':>8} {'p50 |x(t1)|':>12} {'p90':>12} {'p99':>12}",
    ]
    for name, q in info["final_abs_quantiles"].items():
        lines.append(f"  {name:>8} {q['p50']:>12.3e} {q['p90']:>12.3e} {q['p99']:>12.3e}")
    st = info["settling_time_quantiles"]
    lines.append(
        f"  settling time [s]: p50 {st['p50']:.3g}, p90 {st['p90']:.3g}, "
        f"p99 {st['p99']:.3g} (inf: never within tol to t1)"
    )
    lines.append(
        f"  {info['computed']} simulated on {info['devices']} device(s) in {info['seconds']:.1f} s "
        f"(compile {info['compile_seconds']:.1f} s): {info['throughput_traj_per_s']:.0f} trajectories/s"
    )
    return "\n".join(lines)


def run(args):
    setup = setup_from_args(args)
    sampler = _sampler(args, setup)
    perturbations = _perturbations(args)

    import diffrax
    import jax

    from .._montecarlo import montecarlo
    from .._options import MONTECARLO_OPTIONS, SolveOptions
    from .._settings import Execution, FixedSize, Independent, Lockstep, UntilInterval
    from ..export import write_table
    from ..noise import ProcessNoise
    from ..statistics import summary

    retry = SolveOptions(diffrax.Kvaerno5(), max_steps=10 * args.max_steps) if args.retry else None
    noise = None if args.noise is None else ProcessNoise(args.noise, dt=args.noise_dt)
    lockstep = args.lockstep and noise is None  # noisy members are solved one by one
    result = montecarlo(
        setup.system,
        setup.controller,
        sampler,
        args.n,
        key=jax.random.key(args.seed),
        t1=setup.t1,
        tol=args.tol,
        n_points=args.n_points,
        perturbations=perturbations,
        options=solve_options(args, MONTECARLO_OPTIONS.replace(max_steps=args.max_steps)),
        solving=(Lockstep if lockstep else Independent)(retry=retry),
        stop=FixedSize() if args.until_ci is None else UntilInterval(args.until_ci),
        execution=Execution(chunk_size=args.chunk, out=args.out, progress=not args.json),
        noise=noise,
    )
    info = {
        "system": args.system,
        "sampler": args.sampler,
        "seed": args.seed,
        "order": args.order,
        "basis": args.basis,
        "delta": args.delta,
    }
    info |= summary(result)
    info["cap"] = args.n  # with --until-ci, "n" is the members used
    info["lockstep"] = lockstep
    info["noise"] = args.noise
    if args.table and jax.process_index() == 0:  # one writer when several processes share the study
        write_table(result, args.table)
    if args.plot:
        from .. import plot

        shape = sampler.shape if args.sampler == "grid" else None
        states = tuple(args.grid_states) if args.sampler == "grid" else (0, 1)
        plot.study_overview(result, states=states, shape=shape).savefig(args.plot, dpi=120)
    if args.json:
        print_json(info)
    else:
        print(_table(info))
    return 0
