"""fatjax: the FAT adaptive controller for nonholonomic robots, in JAX.

The public names are loaded on first use (PEP 562), so that `import fatjax` (and the
`fatjax` command's `--help`) does not pay for JAX, diffrax and optax until something
needs them. Implementation modules are private (`fatjax._simulate`, ...) where a public
function has the concept's name (`fatjax.simulate`, `fatjax.montecarlo`, ...)."""

from __future__ import annotations

import importlib
import sys
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# Public name -> the submodule that defines it.
_NAMES = {
    "_adjoint": ("StoredStepsAdjoint",),
    "analysis": ("Accessibility", "accessibility", "accessibility_rank", "bracket_words", "lie_bracket"),
    "baselines": ("PolarUnicycle", "ProjectedFeedback", "SamsonChained"),
    "basis": (
        "BASIS_NAMES",
        "AbstractBasis",
        "Chebyshev",
        "Custom",
        "Fourier",
        "GaussianBumps",
        "Legendre",
        "Polynomial",
        "Radial",
        "StateFourier",
        "StateProduct",
        "make_basis",
    ),
    "_compare": ("Summary", "compare", "summarize"),
    "controller": ("AbstractController", "FATController", "Feedback", "smooth", "with_robust", "with_values"),
    "devices": ("cpu_cores", "use_cpu_cores"),
    "disturbances": ("AbstractDisturbance", "BandLimitedNoise", "ConstantBias", "Sinusoid", "Sum"),
    "gains": ("AbstractGain", "ConstantGain", "ExponentialGain"),
    "noise": ("ProcessNoise",),
    "loss": ("Cost", "Objective"),
    "_montecarlo": ("MonteCarloResult", "montecarlo"),
    "samplers": (
        "AbstractPerturbation",
        "AbstractSampler",
        "Box",
        "Gaussian",
        "Grid",
        "InitialStates",
        "RandomBias",
        "RandomSinusoid",
        "ScaleParameter",
        "box_batches",
        "default_box",
        "initial_states",
    ),
    "_options": ("COMPARE_OPTIONS", "MONTECARLO_OPTIONS", "OBJECTIVE_OPTIONS", "SolveOptions"),
    "_settings": (
        "AbstractSolving",
        "AbstractStoppingRule",
        "Execution",
        "FixedSize",
        "Independent",
        "Lockstep",
        "UntilInterval",
    ),
    "_results": ("RESULTS", "result_name"),
    "robust": ("ROBUST_NAMES", "AbstractRobust", "Saturation", "Sign", "Tanh", "make_robust"),
    "_simulate": ("Rollout", "closed_loop", "simulate", "simulate_batch"),
    "solvers": ("Tsit5Unrolled", "Unrolled"),
    "systems": ("AbstractSystem", "ControlAffine", "weighted_pseudoinverse", "wrap_angle", "wrap_angles"),
    "_plants": ("BrockettIntegrator", "ChainedForm", "KinematicCar", "RollingBall", "Unicycle", "UnicycleTrailer"),
    "_worst_case": ("WorstCaseResult", "worst_case"),
    "_rare_event": ("RareEventResult", "rare_event"),
}
# Public as modules: fatjax.paper.unicycle(), ...
_MODULES = ("constraints", "export", "loss", "paper", "statistics", "tune", "zoo")
_WHERE = {name: module for module, names in _NAMES.items() for name in names}
__all__ = sorted([*_WHERE, *_MODULES])


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    elif name in _MODULES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    setattr(sys.modules[__name__], name, value)
    return value


def __dir__():
    return sorted({*globals(), *__all__})


if TYPE_CHECKING:  # what static tools see: the eager imports the table above stands for
    from . import constraints, export, loss, paper, statistics, tune, zoo
    from ._adjoint import StoredStepsAdjoint
    from ._compare import Summary, compare, summarize
    from ._montecarlo import MonteCarloResult, montecarlo
    from ._options import COMPARE_OPTIONS, MONTECARLO_OPTIONS, OBJECTIVE_OPTIONS, SolveOptions
    from ._plants import BrockettIntegrator, ChainedForm, KinematicCar, RollingBall, Unicycle, UnicycleTrailer
    from ._rare_event import RareEventResult, rare_event
    from ._results import RESULTS, result_name
    from ._settings import (
        AbstractSolving,
        AbstractStoppingRule,
        Execution,
        FixedSize,
        Independent,
        Lockstep,
        UntilInterval,
    )
    from ._simulate import Rollout, closed_loop, simulate, simulate_batch
    from ._worst_case import WorstCaseResult, worst_case
    from .analysis import Accessibility, accessibility, accessibility_rank, bracket_words, lie_bracket
    from .baselines import PolarUnicycle, ProjectedFeedback, SamsonChained
    from .basis import (
        BASIS_NAMES,
        AbstractBasis,
        Chebyshev,
        Custom,
        Fourier,
        GaussianBumps,
        Legendre,
        Polynomial,
        Radial,
        StateFourier,
        StateProduct,
        make_basis,
    )
    from .controller import AbstractController, FATController, Feedback, smooth, with_robust, with_values
    from .devices import cpu_cores, use_cpu_cores
    from .disturbances import AbstractDisturbance, BandLimitedNoise, ConstantBias, Sinusoid, Sum
    from .gains import AbstractGain, ConstantGain, ExponentialGain
    from .loss import Cost, Objective
    from .noise import ProcessNoise
    from .robust import ROBUST_NAMES, AbstractRobust, Saturation, Sign, Tanh, make_robust
    from .samplers import (
        AbstractPerturbation,
        AbstractSampler,
        Box,
        Gaussian,
        Grid,
        InitialStates,
        RandomBias,
        RandomSinusoid,
        ScaleParameter,
        box_batches,
        default_box,
        initial_states,
    )
    from .solvers import Tsit5Unrolled, Unrolled
    from .systems import AbstractSystem, ControlAffine, weighted_pseudoinverse, wrap_angle, wrap_angles
