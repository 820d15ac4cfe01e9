"""fatjax: the FAT adaptive controller for nonholonomic robots, in JAX.

The public names are loaded on first use (PEP 562), so that `import fatjax` (and the
`fatjax` command's `--help`) does not pay for JAX, diffrax and optax until something
needs them."""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# Public name -> the submodule that defines it.
_NAMES = {
    "analysis": ("Accessibility", "accessibility", "accessibility_rank", "bracket_words", "lie_bracket"),
    "baselines": ("PolarUnicycle", "ProjectedFeedback", "SamsonChained"),
    "basis": (
        "BASIS_NAMES",
        "AbstractBasis",
        "Chebyshev",
        "Fourier",
        "GaussianBumps",
        "Legendre",
        "Polynomial",
        "make_basis",
    ),
    "compare": ("Summary", "compare", "summarize"),
    "controller": ("AbstractController", "FATController", "Feedback"),
    "devices": ("cpu_cores", "use_cpu_cores"),
    "disturbances": ("AbstractDisturbance", "BandLimitedNoise", "ConstantBias", "Sinusoid", "Sum"),
    "gains": ("AbstractGain", "ConstantGain", "ExponentialGain"),
    "loss": ("Cost", "Objective"),
    "montecarlo": ("MonteCarloResult", "montecarlo"),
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
        "default_box",
    ),
    "_options": ("SolveOptions",),
    "_results": ("RESULTS", "result_name"),
    "robust": ("ROBUST_NAMES", "AbstractRobust", "Saturation", "Sign", "Tanh", "make_robust"),
    "simulate": ("Rollout", "closed_loop", "simulate", "simulate_batch"),
    "solvers": ("Tsit5Unrolled",),
    "systems": (
        "AbstractSystem",
        "BrockettIntegrator",
        "ChainedForm",
        "ControlAffine",
        "KinematicCar",
        "RollingBall",
        "Unicycle",
        "UnicycleTrailer",
        "weighted_pseudoinverse",
        "wrap_angle",
        "wrap_angles",
    ),
    "worst_case": ("WorstCaseResult", "worst_case"),
}
_MODULES = ("loss", "paper", "statistics", "tune", "zoo")  # public as modules: fatjax.paper.unicycle(), ...
_WHERE = {name: module for module, names in _NAMES.items() for name in names}
# Where a public function has its submodule's name (fatjax.simulate, .compare, .montecarlo),
# the function wins, however the submodule came to be imported.
_SHADOWED = frozenset(name for name in _WHERE if name in _NAMES)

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


class _Package(types.ModuleType):
    def __setattr__(self, name, value):
        # The import system binds `fatjax.simulate` to the submodule once it is loaded;
        # keep the public function there instead.
        if name in _SHADOWED and isinstance(value, types.ModuleType):
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package

if TYPE_CHECKING:  # what static tools see: the eager imports the table above stands for
    from . import loss, paper, statistics, tune, zoo
    from ._options import SolveOptions
    from ._results import RESULTS, result_name
    from .analysis import Accessibility, accessibility, accessibility_rank, bracket_words, lie_bracket
    from .baselines import PolarUnicycle, ProjectedFeedback, SamsonChained
    from .basis import (
        BASIS_NAMES,
        AbstractBasis,
        Chebyshev,
        Fourier,
        GaussianBumps,
        Legendre,
        Polynomial,
        make_basis,
    )
    from .compare import Summary, compare, summarize
    from .controller import AbstractController, FATController, Feedback
    from .devices import cpu_cores, use_cpu_cores
    from .disturbances import AbstractDisturbance, BandLimitedNoise, ConstantBias, Sinusoid, Sum
    from .gains import AbstractGain, ConstantGain, ExponentialGain
    from .loss import Cost, Objective
    from .montecarlo import MonteCarloResult, montecarlo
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
        default_box,
    )
    from .simulate import Rollout, closed_loop, simulate, simulate_batch
    from .solvers import Tsit5Unrolled
    from .systems import (
        AbstractSystem,
        BrockettIntegrator,
        ChainedForm,
        ControlAffine,
        KinematicCar,
        RollingBall,
        Unicycle,
        UnicycleTrailer,
        weighted_pseudoinverse,
        wrap_angle,
        wrap_angles,
    )
    from .worst_case import WorstCaseResult, worst_case
