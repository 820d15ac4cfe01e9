"""fatjax: the FAT adaptive controller for nonholonomic robots, in JAX."""

from . import paper
from .basis import BASIS_NAMES, AbstractBasis, Chebyshev, Fourier, GaussianBumps, Legendre, Polynomial, make_basis
from .controller import AbstractController, Feedback, FATController
from .disturbances import AbstractDisturbance, ConstantBias, Sinusoid, Sum
from .gains import AbstractGain, ConstantGain, ExponentialGain
from .montecarlo import MonteCarloResult, montecarlo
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
    register_default_box,
)
from .simulate import Rollout, closed_loop, default_solver, result_name, simulate
from .systems import AbstractSystem, ControlAffine, RollingBall, Unicycle, weighted_pseudoinverse

__version__ = "0.1.0"
