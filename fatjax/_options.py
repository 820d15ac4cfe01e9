"""`SolveOptions`: how a closed loop is integrated, as one object.

Every entry point (`simulate`, `simulate_batch`, `montecarlo`, `compare`, `Objective`,
`worst_case`) takes `options=SolveOptions(...)`. The object holds diffrax's own pieces (a
solver, a step-size controller, an adjoint) rather than loose tolerances, as
`diffrax.diffeqsolve` takes them, so anything diffrax offers can be passed through; the
defaults live here, once. A study that needs another default (a lower `max_steps` where
a whole batch waits for its slowest member) says so with `replace(max_steps=...)`.
"""

from __future__ import annotations

import dataclasses

import diffrax
import equinox as eqx

from . import _defaults
from ._adjoint import StoredStepsAdjoint
from ._checks import check_int, check_nonnegative, check_positive
from .solvers import Tsit5Unrolled, Unrolled

__all__ = ["COMPARE_OPTIONS", "MONTECARLO_OPTIONS", "OBJECTIVE_OPTIONS", "SolveOptions"]


class SolveOptions(eqx.Module):
    """Solver, step-size controller, adjoint, first step and step budget of one solve.

    - `solver`: default `fatjax.Tsit5Unrolled()` (diffrax's Tsit5, its stages unrolled;
      the same steps, faster on these small closed loops).
    - `stepsize_controller`: default `diffrax.PIDController(rtol=1e-6, atol=1e-8,
      pcoeff=0.4, icoeff=0.3)`, a PI controller (fewer steps than diffrax's integral
      controller on the stiff rolling ball, and more accurate on both paper plants; the
      benchmarks page has the measurement, docs/benchmarks.md). `rtol=`, `atol=`, `pcoeff=`, `icoeff=` are a shortcut
      for a PID controller with those fields (`pcoeff=0, icoeff=1`: diffrax's own default,
      the I controller).
    - `adjoint`: default `diffrax.RecursiveCheckpointAdjoint()` (memory bounded through
      `max_steps`); `fatjax.StoredStepsAdjoint()`, the same gradient for less time and
      `max_steps` states of memory (`fatjax.loss.Objective`'s default);
      `diffrax.ForwardMode()` for `jax.jacfwd`.
    - `dt0`: the first step (default: diffrax's heuristic).
    - `max_steps`: steps before a solve stops with `RESULTS.max_steps_reached`. Static:
      a new value compiles a new program.
    """

    solver: diffrax.AbstractSolver
    stepsize_controller: diffrax.AbstractStepSizeController
    adjoint: diffrax.AbstractAdjoint | StoredStepsAdjoint
    dt0: float | None
    max_steps: int = eqx.field(static=True)

    def __init__(
        self,
        solver: diffrax.AbstractSolver | None = None,
        stepsize_controller: diffrax.AbstractStepSizeController | None = None,
        adjoint: diffrax.AbstractAdjoint | StoredStepsAdjoint | None = None,
        *,
        rtol: float | None = None,
        atol: float | None = None,
        pcoeff: float | None = None,
        icoeff: float | None = None,
        dt0: float | None = None,
        max_steps: int = _defaults.MAX_STEPS,
    ):
        if solver is not None and not isinstance(solver, diffrax.AbstractSolver):
            raise TypeError(f"solver must be a diffrax solver (e.g. diffrax.Tsit5()), got {solver!r}")
        if stepsize_controller is not None and not isinstance(stepsize_controller, diffrax.AbstractStepSizeController):
            raise TypeError(
                "stepsize_controller must be a diffrax step-size controller "
                f"(e.g. diffrax.PIDController(rtol=1e-6, atol=1e-8)), got {stepsize_controller!r}"
            )
        if adjoint is not None and not isinstance(adjoint, (diffrax.AbstractAdjoint, StoredStepsAdjoint)):
            raise TypeError(
                "adjoint must be a diffrax adjoint (e.g. diffrax.ForwardMode()) or "
                f"fatjax.StoredStepsAdjoint(), got {adjoint!r}"
            )
        given = zip(_PID_FIELDS, (rtol, atol, pcoeff, icoeff), strict=True)
        shortcuts = {name: value for name, value in given if value is not None}
        if stepsize_controller is not None and shortcuts:
            raise ValueError(
                f"give either stepsize_controller or {'/'.join(_PID_FIELDS)} (a PID controller's), not both"
            )
        if stepsize_controller is None:
            controller = diffrax.PIDController(
                rtol=_defaults.RTOL, atol=_defaults.ATOL, pcoeff=_defaults.PCOEFF, icoeff=_defaults.ICOEFF
            )
            stepsize_controller = _with_pid_fields(controller, shortcuts)
        if dt0 is not None:
            check_positive("dt0", dt0)
        check_int("max_steps", max_steps, minimum=1)
        self.solver = Tsit5Unrolled() if solver is None else solver
        self.stepsize_controller = stepsize_controller
        self.adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
        self.dt0 = dt0
        self.max_steps = max_steps

    @property
    def implicit(self) -> bool:
        """Whether the solver is implicit (it solves a nonlinear system each step)."""
        return isinstance(self.solver, diffrax.AbstractImplicitSolver)

    def replace(self, **changes) -> SolveOptions:
        """A copy with some fields changed (`rtol=`, `atol=`, `pcoeff=`, `icoeff=` change
        the PID controller's)."""
        fields = {field.name: getattr(self, field.name) for field in dataclasses.fields(self)}
        shortcuts = {name: changes.pop(name) for name in _PID_FIELDS if name in changes}
        if shortcuts and "stepsize_controller" not in changes:
            controller = fields["stepsize_controller"]
            if not isinstance(controller, diffrax.PIDController):
                raise ValueError(
                    f"{'/'.join(shortcuts)}: fields of a PIDController; this options' controller is "
                    f"{type(controller).__name__}"
                )
            changes["stepsize_controller"] = _with_pid_fields(controller, shortcuts)
        fields |= changes
        return SolveOptions(**fields)

    @property
    def tolerances(self) -> tuple[float, float] | None:
        """`(rtol, atol)` of a PID controller, else None (what a study records)."""
        controller = self.stepsize_controller
        if isinstance(controller, diffrax.PIDController):
            return float(controller.rtol), float(controller.atol)
        return None

    def describe(self) -> dict:
        """Plain data naming these options (part of a study's configuration)."""
        tolerances = self.tolerances
        solver, controller = self.solver, self.stepsize_controller
        pid = isinstance(controller, diffrax.PIDController)
        return {
            # An unrolled method is named by its method ("Unrolled(Dopri8)").
            "solver": f"Unrolled({type(solver.method).__name__})"
            if isinstance(solver, Unrolled)
            else type(solver).__name__,
            "stepsize_controller": type(self.stepsize_controller).__name__,
            "rtol": None if tolerances is None else tolerances[0],
            "atol": None if tolerances is None else tolerances[1],
            # The step control, too: a PI controller takes other steps than an I one.
            "pcoeff": float(controller.pcoeff) if pid else None,
            "icoeff": float(controller.icoeff) if pid else None,
            "adjoint": type(self.adjoint).__name__,
            "max_steps": self.max_steps,
        }


# The fields of a `diffrax.PIDController` that `SolveOptions` and `replace` take by name:
# the tolerances and the step control's proportional and integral coefficients.
_PID_FIELDS = ("rtol", "atol", "pcoeff", "icoeff")


def _with_pid_fields(controller: diffrax.PIDController, fields: dict) -> diffrax.PIDController:
    """`controller` with the named fields (of `_PID_FIELDS`) set, each checked first: the
    tolerances and `icoeff` positive (without an integral term the step size never adapts
    to the error's level), `pcoeff` non-negative."""
    for name, value in fields.items():
        (check_nonnegative if name == "pcoeff" else check_positive)(name, value)
        controller = eqx.tree_at(lambda c: getattr(c, name), controller, float(value))
    return controller


# The options each use starts from (every one a `replace` away from another choice).
# A study's chunk runs as long as its slowest member: a lower step budget than `simulate`'s
# keeps one stuck member from holding a chunk for long (it fails, is listed, and a retry
# can run it again with more).
MONTECARLO_OPTIONS = SolveOptions(max_steps=_defaults.STUDY_MAX_STEPS)
# A comparison allows a slow controller its steps: simulate's budget.
COMPARE_OPTIONS = SolveOptions()
# A tuning batch's gradient waits for its slowest member, so a modest budget makes a stuck
# member fail (and be penalised); the stored-steps adjoint is the cheaper reverse pass here
# (benchmarks/gradients.py), its memory that budget's.
OBJECTIVE_OPTIONS = SolveOptions(
    adjoint=StoredStepsAdjoint(),
    pcoeff=_defaults.TUNING_PCOEFF,
    icoeff=_defaults.TUNING_ICOEFF,
    max_steps=_defaults.TUNING_MAX_STEPS,
)
