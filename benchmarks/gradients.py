"""What a tuning step costs: `value_and_grad` of the batch loss against the forward
rollout of the same batch, and diffrax's adjoints against each other.

    python benchmarks/gradients.py [--quick | --smoke] [--out DIR]

For each of the paper's plants, at `fatjax tune`'s defaults (t1 = 5 s, batch 32, its default
parameters and cost; JAX started as `fatjax tune` starts it, one CPU device on one thread,
`fatjax.use_cpu_cores(1)`): the forward loss and `value_and_grad` (as `tune` steps with it:
per-member gradients, failed ones masked), each jit-compiled, compile time apart from the
median of repeats (each gradient timed in turn with the forward, round after round, its ratio
to the forward runs of its own rounds), and their ratio `time_vs_forward` (under the
objective's default adjoint, `fatjax.StoredStepsAdjoint`). Then the same gradient under each
adjoint (`StoredStepsAdjoint`; diffrax's `RecursiveCheckpointAdjoint`, the default of a plain
`SolveOptions`, whose memory is bounded through `max_steps`, also with 16 and 1,024
checkpoints; `BacksolveAdjoint`, which solves a second ODE backwards; `DirectAdjoint`;
`ForwardMode`, `jacfwd`), with the XLA peak temporary memory of each compiled program
(`memory_analysis()`) and its gradient's largest relative difference from the default's.
Last, the objective's step control (diffrax's integral controller) against the studies'
default, the PI controller: the default gradient under each, timed in turn, with their step
counts and how far their loss and gradient differ.
"""

from __future__ import annotations

import os
import statistics
import sys

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import numpy as np  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

import fatjax  # noqa: E402
from fatjax import tune as tuning  # noqa: E402
from fatjax._defaults import ICOEFF, PCOEFF, TUNING_T1  # noqa: E402
from fatjax._options import OBJECTIVE_OPTIONS  # noqa: E402
from fatjax.cli.tune import default_names  # noqa: E402
from fatjax.loss import Cost, Objective  # noqa: E402
from fatjax.samplers import default_box  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

_common.use_cpu_cores(1)  # as `fatjax tune` starts JAX: one CPU device

ADJOINTS = {
    "stored_steps": fatjax.StoredStepsAdjoint,  # the objective's default
    "recursive_checkpoint": diffrax.RecursiveCheckpointAdjoint,
    "recursive_checkpoint_16": lambda: diffrax.RecursiveCheckpointAdjoint(checkpoints=16),
    "recursive_checkpoint_1024": lambda: diffrax.RecursiveCheckpointAdjoint(checkpoints=1024),
    "backsolve": diffrax.BacksolveAdjoint,
    "direct": diffrax.DirectAdjoint,
    "forward": diffrax.ForwardMode,  # jacfwd: one tangent per tuned parameter
}


def _compile(jitted, args) -> dict:
    """Compile (lowering included), timed; the first run's value (that run also
    allocates, so it is not timed); the compiled program's peak temporary memory."""
    compiled, compile_s = _common.timed(lambda: jitted.lower(*args).compile())
    value, _ = _common.timed(lambda: compiled(*args))
    memory = compiled.memory_analysis()
    temp_mib = None if memory is None else memory.temp_size_in_bytes / 2**20
    return {"program": lambda: compiled(*args), "value": value, "compile_s": compile_s, "temp_mib": temp_mib}


def _time_pair(forward: dict, gradient: dict, repeats: int) -> dict:
    """Time `repeats` runs of the forward loss and of one gradient, in turn, so that a slow
    spell of the machine falls on both alike; the gradient's ratio is to the forward runs of
    its own pair, whose figures are returned. Pairs, not rounds of every program: a forward
    run right after a large program starts with cold caches, which flatters every ratio."""
    spread = lambda s: {"run_ms_median": 1e3 * statistics.median(s), "run_ms_spread": 1e3 * (max(s) - min(s))}
    forward_s, gradient_s = [], []
    for _ in range(repeats):
        forward_s.append(_common.timed(forward["program"])[1])
        gradient_s.append(_common.timed(gradient["program"])[1])
    del gradient["program"]
    gradient.update(spread(gradient_s))
    paired = spread(forward_s)
    gradient["time_vs_forward"] = gradient["run_ms_median"] / paired["run_ms_median"]
    return paired


def _case(name: str, make, batch: int, repeats: int, adjoints) -> dict:
    setup = make(t1=TUNING_T1)
    controller = fatjax.smooth(setup.controller)
    names = default_names(name, "fat", controller)
    start = tuning.tunable_values(controller, setup.system, names)
    theta = tuning.unconstrain(start, controller)
    x0s = fatjax.box_batches(*default_box(setup.system), batch)(jax.random.PRNGKey(0))
    cost = Cost(1.0, 0.01, 10.0)
    objective = lambda **changes: Objective(setup.system, cost, TUNING_T1, options=OBJECTIVE_OPTIONS.replace(**changes))
    parameterise = lambda theta: fatjax.with_values(controller, tuning.constrain(theta, start, controller))
    args = (theta, x0s)
    forward = _compile(jax.jit(lambda theta, x0s: objective()(parameterise(theta), x0s)), args)
    step = lambda **changes: jax.jit(lambda theta, x0s: objective(**changes).value_and_grad(parameterise, theta, x0s))
    gradients = {adjoint: _compile(step(adjoint=ADJOINTS[adjoint]()), args) for adjoint in adjoints}
    # The objective's step control (the integral controller) against the studies' default
    # (the PI controller): the default gradient under each, timed in turn.
    pi = _compile(step(pcoeff=PCOEFF, icoeff=ICOEFF), args)
    _time_pair(gradients["stored_steps"], pi, repeats)
    # The forward's figures are those of the headline (the first) adjoint's pair.
    paired = [_time_pair(forward, measured, repeats) for measured in gradients.values()]
    forward.update(paired[0])
    del forward["program"]
    loss, members = forward.pop("value")
    row = {
        "system": name,
        "tuned": names,
        "batch": batch,
        "t1": TUNING_T1,
        "loss": float(loss),
        "solver_steps_mean": float(np.mean(members.num_steps)),
        "solver_steps_max": int(np.max(members.num_steps)),
        "forward": forward,
        "adjoints": {},
    }
    flat = lambda grads: np.asarray(ravel_pytree(grads)[0])
    reference = flat(gradients["stored_steps"]["value"][1])  # the default adjoint's
    for adjoint_name, measured in gradients.items():
        (_, grad_members), grads = measured.pop("value")
        measured["grad_rel_diff"] = float(np.max(np.abs(flat(grads) - reference)) / np.max(np.abs(reference)))
        measured["failed"] = int(np.sum(grad_members.failed))
        row["adjoints"][adjoint_name] = measured
    row["time_vs_forward"] = row["adjoints"]["stored_steps"]["time_vs_forward"]
    (pi_loss, pi_members), pi_grads = pi.pop("value")
    row["pi_control"] = {
        "pcoeff": PCOEFF,
        "icoeff": ICOEFF,
        "run_ms_median": pi["run_ms_median"],
        "time_vs_integral": pi["time_vs_forward"],  # its time over the objective's (integral) gradient's
        "solver_steps_mean": float(np.mean(pi_members.num_steps)),
        "loss_rel_diff": abs(float(pi_loss) - row["loss"]) / abs(row["loss"]),
        "grad_rel_diff": float(np.max(np.abs(flat(pi_grads) - reference)) / np.max(np.abs(reference))),
    }
    return row


def run(quick: bool = False, smoke: bool = False, out: str | None = None) -> dict:
    repeats, batch = (1, 4) if smoke else (2, 8) if quick else (5, 32)
    adjoints = ("stored_steps",) if smoke else ("stored_steps", "recursive_checkpoint") if quick else tuple(ADJOINTS)
    cases = (("unicycle", fatjax.paper.unicycle), ("rolling-ball", fatjax.paper.rolling_ball))
    return {name: _case(name, make, batch, repeats, adjoints) for name, make in cases}


if __name__ == "__main__":
    _common.script_main(__doc__, run, "gradients")
