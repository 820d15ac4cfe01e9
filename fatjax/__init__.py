"""fatjax: the FAT adaptive controller for nonholonomic robots, in JAX."""

from . import loss, paper, tune, zoo
from .analysis import Accessibility, accessibility, accessibility_rank, bracket_words, lie_bracket
from .baselines import PolarUnicycle, ProjectedFeedback, SamsonChained
from .basis import BASIS_NAMES, AbstractBasis, Chebyshev, Fourier, GaussianBumps, Legendre, Polynomial, make_basis
from .compare import Summary, compare, summarize
from .controller import AbstractController, FATController, Feedback
from .disturbances import AbstractDisturbance, BandLimitedNoise, ConstantBias, Sinusoid, Sum
from .gains import AbstractGain, ConstantGain, ExponentialGain
from .loss import Cost, Objective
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
)
from .simulate import Rollout, closed_loop, default_solver, result_name, simulate, simulate_batch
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

__version__ = "0.1.0"
