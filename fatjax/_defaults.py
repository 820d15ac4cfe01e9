"""Every name and default the library and the command line share, in one module that
imports nothing: the CLI builds its parser from it without JAX (`fatjax --help` answers at
once), and the library's registries and signatures read the same values, so that the two
cannot drift. Every default of a command-line option is here too: the library's, or, where
the CLI means to differ from the library or the library has none, the CLI's own, with why
(its --help says so as well). Where a default was chosen by measurement, the documentation's
defaults table says how."""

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
# on both paper plants, the one whose slower plant is fastest (the benchmarks page has the
# measurement).
PCOEFF, ICOEFF = 0.4, 0.3
# Tuning's gradient path keeps the I controller (pcoeff 0, icoeff 1): PI does not make a
# tuning step cheaper on the paper's plants (the benchmarks page has the measurement), and
# the published tuning results were measured with the I controller.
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
# core's L2 cache, which takes less CPU time for the same study on both paper plants (the
# benchmarks page has the measurement); an accelerator wants wide batches.
CPU_CHUNK_SIZE = 256
ACCELERATOR_CHUNK_SIZE = 1024
WORST_CASE_BUDGET = 512

# Rare events (subset simulation): a tenth of each level seeds the next, the share Au and
# Beck found to balance the levels' count against each level's spread; the samples a level
# are what keeps the interval narrow at the depth of the tail the users ask about
# (one in a million: six levels); past `max_levels` a probability is below 1e-10 anyway.
RARE_EVENT_N = 3000
RARE_EVENT_P0 = 0.1
RARE_EVENT_MAX_LEVELS = 10

# Tuning: the horizon (past it the e^t gains make the loop stiff) and the restarts: enough
# that all of them rarely land in a poor basin at once on the tuning guide's command (the
# site's defaults guide has the measurement).
TUNING_T1 = 5.0
TUNING_RESTARTS = 8
TUNING_STEPS = 100
LEARNING_RATE = 0.05  # Adam's
CLIP = 1.0  # the gradient's global norm
SPREAD = 0.5  # the restarts' perturbations, in the unconstrained parameters

# The cost `fatjax tune` minimises, where it means to differ from `fatjax.loss.Cost()` (a
# plain state cost, `Q = I`, nothing else); its --help says so. A running cost without an
# input weight lets the optimiser buy a faster transient with ever larger inputs: a small R
# prices them. The integral weighs the first seconds' transient most, whatever happens at
# the end: Q_f weighs where the state is at t1 as if it stayed there for twice TUNING_T1.
TUNING_INPUT_WEIGHT = 0.01
TUNING_TERMINAL_WEIGHT = 10.0
# What converged means in tuning's reports (`fatjax tune`'s held-out and validation tables,
# `fatjax.tune.evaluate`) and for `--objective converged`: tuning's horizon, half the
# studies', leaves the loops half the time to converge, before the paper's e^t gains have
# grown, so its target is looser than the studies' TOL. The tuning guide's gain-tuning table
# is measured at it; tuning for what a study measures names both (`--t1 10 --tol 0.01`, the
# tuning table's runs).
TUNING_TOL = 0.05
# `fatjax tune`'s batches, which the library takes as data: the training batch each step's
# gradient averages over, and the validation (the restarts' winner) and held-out (the report)
# starts, each drawn from a key of its own; enough held-out starts that a fraction's 95 %
# interval tells a tuned controller from its start.
TUNING_BATCH = 32
TUNING_VALIDATION = 256
TUNING_HELDOUT = 256
TUNING_PATIENCE = 25  # early stopping: a quarter of TUNING_STEPS without a better loss
# `fatjax.loss.Cost`'s own defaults, which `fatjax tune` keeps (tests/test_cli.py checks them).
STATE_WEIGHT = 1.0  # Q = I
OBJECTIVE = "running"  # fatjax.loss.OBJECTIVES
SCALE = 1.0  # the converged objective's sigmoid width, in natural log units: a factor e

# The command line's other defaults, each the library's where it has one.
PEAK_WEIGHT = 0.0  # fatjax.loss.Cost's: the peak input not weighed
BIAS = 0.0  # fatjax.box_batches's: no constant disturbance
SAMPLER = "box"  # fatjax montecarlo --sampler: uniform on the default box (fatjax.Box.default)
GRID_STATES = (0, 1)  # the two states fatjax.Grid.default spans: the plane of the paper's figures
PAPER_FOLDER = "fatjax-paper"  # fatjax paper --out
SEED = 0  # every command's --seed, and fatjax.tune.tune's key: a run is repeatable as given
CONTROLLER = "fat"  # the setups' own (fatjax.zoo.controller)
BASIS = "polynomial"  # the paper's t^i, the setups' Polynomial(ORDER)
ROBUST = "sign"  # the paper's eq. 15, FATController's Sign()
DELTA = 0.0  # the paper's robust-term bound, FATController's
# fatjax.accessibility's bracket depth: the deepest that the registry's four-state plants (the
# chain, the car, the trailer) need for full rank at the origin.
BRACKET_DEPTH = 3
# `fatjax compare --n`: a look at every controller from the same starts in seconds (the plants
# guide's comparison is at this size); a study-sized comparison names --n.
COMPARE_MEMBERS = 32
# `fatjax montecarlo --sampler gauss`'s std, as a fraction of the default box's width: a
# neighbourhood of the setup's x0, small beside the box the box sampler covers.
GAUSS_SPREAD = 0.1
