"""Gradient-based gain tuning: optax steps on `jax.value_and_grad` of a closed-loop cost.

The paper picks `K(t)`, `Gamma`, `delta` by hand. Here a named subset of a controller's
parameters (`tunable(controller)`: the FAT controller's, and the baselines' own, so that a
comparison can put tuned against tuned) is moved by an optax optimiser to lower the batch
cost of `fatjax.loss.Objective`; everything else stays as given.

- Each controller class declares what may be tuned (its `tunables` table, of
  `fatjax.constraints.Tunable`); the constraint objects map each parameter to and
  from an unconstrained space. Parameters live in that space: positive ones (`k`, `gamma`, `width`, the
  baselines' gains, and the entries of `a`, `b`, `delta` that start positive) through
  `log`, `W` through a Cholesky factor with a log-diagonal (so it stays symmetric
  positive definite), the gains' `rate` and `dhat0` as they are. Entries of `a`, `b`,
  `delta` that start at exactly 0 are kept at 0 (a structural zero, as in the paper's
  `K`); start them small and positive to tune them.
- The optimised pytree is only the dict of named parameters; the rest of the
  controller is closed over, and `eqx.tree_at` puts the values back in.
- One `jit`-compiled step computes `value_and_grad` over the batch and applies the
  update; a fresh batch per step does not recompile.
- The sign robust term (eq. 15) has a zero derivative almost everywhere, so tuning
  replaces it by its smooth `tanh` version; `evaluate` reports both.

Tuned values are saved as JSON (`save_params`) and put into any controller of the same
class and structure with `load_params`.

Each piece is a private module of this package, one concept each (the parameters, their
files, the callbacks, the compiled step, the loop, the evaluation, the registry); this
module only re-exports their public names.
"""

from ._callbacks import AbstractCallback, Checkpoint, EarlyStopping, TuningRun
from ._evaluate import evaluate
from ._files import load_params, read_params, save_params
from ._loop import Restart, TuneResult, tune
from ._params import constrain, tunable, tunable_values, unconstrain
from ._registry import TUNABLE

__all__ = [
    "TUNABLE",
    "AbstractCallback",
    "Checkpoint",
    "EarlyStopping",
    "TuningRun",
    "Restart",
    "TuneResult",
    "constrain",
    "evaluate",
    "load_params",
    "read_params",
    "save_params",
    "tunable_values",
    "tunable",
    "tune",
    "unconstrain",
]
