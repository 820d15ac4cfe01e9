"""Every name and default the library and the command line share, in one module that
imports nothing: the CLI builds its parser from it without JAX (`fatjax --help` answers at
once), and the library's registries and signatures read the same values, so that the two
cannot drift. Where a default was chosen by measurement, the documentation's defaults table says
how."""

# Names: what each registry holds (tests/test_cli.py checks every registry against its names).
SYSTEM_NAMES = ("brockett", "car", "chained", "rolling-ball", "trailer", "unicycle")  # fatjax.zoo.SETUPS
CONTROLLER_NAMES = ("fat", "plain", "polar", "samson")  # fatjax.zoo.controller
BASIS_NAMES = (
    "polynomial",
    "legendre",
    "chebyshev",
    "fourier",
    "bumps",
    "state-polynomial",
    "state-fourier",
    "radial",
)  # fatjax.make_basis
ROBUST_NAMES = ("sign", "saturation", "tanh")  # fatjax.make_robust
SOLVER_NAMES = ("tsit5", "dopri5", "dopri8", "bosh3")  # fatjax.solvers.make_solver: each unrolled

# The setups: what the paper leaves open.
ORDER = 2  # the basis order N: the smallest at which both paper setups come close to the origin
T1 = 10.0  # s: by then every state of the paper's setups has stopped moving
RADIUS = 1.0  # m: the rolling ball's, not given in the paper
WIDTH = 0.05  # the smooth robust terms' boundary layer

# Solving: tolerances, and the step budgets of a single rollout and of the batched uses, where
# a batch waits for its slowest member (a stuck one fails instead of holding the batch).
SOLVER = "tsit5"
RTOL, ATOL = 1e-6, 1e-8
# A PI step control (diffrax.PIDController's pcoeff, icoeff): of the methods and step controls
# on the work-precision diagram, of those at least as accurate as Tsit5 with the I controller
# on both paper plants, the one whose slower plant is fastest (0.89x the ball's time, 0.97x
# the unicycle's, paired).
PCOEFF, ICOEFF = 0.4, 0.3
# Tuning's gradient path keeps the I controller (pcoeff 0, icoeff 1): under PI a tuning step
# took 1.15x and 1.09x its time on the unicycle and the ball for 1-3 % fewer steps
# (benchmarks/gradients.py), so PI would buy nothing for the tuning results already measured.
TUNING_PCOEFF, TUNING_ICOEFF = 0.0, 1.0
MAX_STEPS = 100_000  # fatjax.simulate
STUDY_MAX_STEPS = 20_000  # fatjax.montecarlo, fatjax.worst_case
TUNING_MAX_STEPS = 4096  # fatjax.loss.Objective (its memory, with the stored-steps adjoint)
NOISE_DT = 1e-3  # s, fatjax.ProcessNoise's fixed step: stable for the paper's unicycle to t1 = 10

# Studies, comparisons and worst-case searches: what converged means (max_j |e_j(t1)| < TOL,
# the paper's figures' scale), the save grids, the members a device solves together (in
# lockstep, one group) and the search's rollouts.
TOL = 1e-2
N_POINTS = 101  # fatjax.montecarlo
COMPARE_N_POINTS = 201  # fatjax.compare: its trajectories are plotted
# Members a device solves together (`fatjax.Execution.chunk_size`; in lockstep one group,
# whose members' numbers depend on it): on a CPU a group whose working arrays stay in a
# core's L2 cache (256 against 1,024: 13 to 15 % less CPU time for the same study on both
# paper plants, benchmarks/groups.py); an accelerator wants wide batches.
CPU_CHUNK_SIZE = 256
ACCELERATOR_CHUNK_SIZE = 1024
WORST_CASE_BUDGET = 512

# Tuning: the horizon (past it the e^t gains make the loop stiff) and the restarts (one
# restart in three reached >= 95 % held out on the tuning guide's command, 12 of 36 tried:
# all of 8 miss about one time in 25, all of 4 one time in 5).
TUNING_T1 = 5.0
TUNING_RESTARTS = 8
TUNING_STEPS = 100
LEARNING_RATE = 0.05  # Adam's
CLIP = 1.0  # the gradient's global norm
SPREAD = 0.5  # the restarts' perturbations, in the unconstrained parameters
