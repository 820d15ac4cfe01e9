"""Controllers: pure functions of `(t, x, z)`, where `z` is the controller's own state.

A controller gives the plant input `u`, the auxiliary input `u*`, the velocity it
commands (`G u`, or `P u*` where that is better behaved) and `z'`. The closed loop is
then `x' = velocity + xi(t, x)`, `z' = zdot`. For the FAT controller `z` is `dhat`,
shape `(N + 1, m)`, and the augmented state is the pytree `(x, dhat)`.
"""

from __future__ import annotations

import abc
import dataclasses
import operator
from collections.abc import Mapping
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check_nonnegative, check_positive, check_vector, concrete
from .basis import AbstractBasis, Polynomial, basis_tunables
from .constraints import SPD, NonNegative, Positive, Real, Tunable
from .gains import AbstractGain, ConstantGain, gain_tunables
from .robust import AbstractRobust, Sign, make_robust
from .systems import AbstractSystem

__all__ = [
    "AbstractController",
    "FATController",
    "Feedback",
    "check_tunable_names",
    "smooth",
    "tunable_table",
    "with_robust",
    "with_values",
]


class Feedback(NamedTuple):
    u: Float[Array, " n"]  # plant input, eq. (18)
    ustar: Float[Array, " m"]  # auxiliary input, eq. (12)
    xdot: Float[Array, " m"]  # commanded velocity G u (= P u*), without the disturbance
    zdot: Any  # derivative of the controller state


class AbstractController(eqx.Module):
    """The interface `simulate`, `montecarlo` and `tune` drive.

    `tunables`: the parameters `fatjax.tune` may move, name -> `fatjax.constraints.Tunable`
    (where the field lives, how it is constrained, the shape it is tuned in).
    """

    tunables: ClassVar[Mapping[str, Tunable]] = {}

    @abc.abstractmethod
    def init(self, system: AbstractSystem, x0: Float[Array, " m"]) -> Any:
        """The controller state at the initial time (a pytree of arrays)."""

    @abc.abstractmethod
    def __call__(self, t, x, z, system: AbstractSystem) -> Feedback:
        """Inputs and derivatives at `(t, x, z)`."""

    @abc.abstractmethod
    def check(self, system: AbstractSystem) -> None:
        """Raise `ValueError` if this controller's shapes do not fit `system`."""


def _as_float(value) -> Array:
    return jnp.asarray(value, dtype=jnp.result_type(float))


class FATController(AbstractController):
    """The function-approximation-technique controller, eqs. (2)-(3), (11)-(13), (15), (18).

    - `u* = -K(t) x - sum_i dhat_i psi_i(t, x) - delta * robust(x)` (eqs. 12, 13, 15);
    - `u = G* u*`, `G* = (G^T W G)^-1 G^T W` (eqs. 2, 3, 18);
    - `dhat_i' = Gamma x psi_i(t, x)` (eq. 11; the paper's `Gamma = 1`).

    Arguments:
    - `basis`: an `AbstractBasis` (default `Polynomial(order=2)`, eq. 19).
    - `gain`: an `AbstractGain` giving `diag K(t)`; a number or array means `ConstantGain`.
    - `delta`: robust-term bound, scalar or per state, `>= 0` (default 0, as in the paper).
    - `gamma`: adaptation gain, scalar or per state, `> 0` (default 1).
    - `robust`: the robust term's shape, a `fatjax.AbstractRobust`: `Sign()` (eq. 15, the
      default), `Saturation(width)` or `Tanh(width)` (boundary layers).
    - `weight`: the SPD matrix `W` of eq. (3); `None` means `I` and lets plants use their
      closed forms.
    - `dhat0`: initial `dhat`, shape `(basis.size, m)`; `None` means zeros.
    """

    basis: AbstractBasis
    gain: AbstractGain
    delta: Float[Array, "*m"]
    gamma: Float[Array, "*m"]
    robust: AbstractRobust
    weight: Float[Array, "m m"] | None
    dhat0: Float[Array, "size m"] | None

    tunables: ClassVar[Mapping[str, Tunable]] = {
        **gain_tunables(),
        **basis_tunables(),
        "gamma": Tunable(operator.attrgetter("gamma"), Positive()),
        "delta": Tunable(operator.attrgetter("delta"), NonNegative()),
        "width": Tunable(operator.attrgetter("robust.width"), Positive()),  # the robust term's boundary layer
        "weight": Tunable(operator.attrgetter("weight"), SPD(), "matrix"),
        "dhat0": Tunable(operator.attrgetter("dhat0"), Real(), "table"),
    }

    def __init__(
        self,
        basis: AbstractBasis | None = None,
        gain: AbstractGain | Any = 1.0,
        *,
        delta=0.0,
        gamma=1.0,
        robust: AbstractRobust | None = None,
        weight=None,
        dhat0=None,
    ):
        basis = Polynomial(order=2) if basis is None else basis
        if not isinstance(basis, AbstractBasis):
            raise TypeError(f"basis must be a fatjax basis (e.g. Polynomial(order=2)), got {basis!r}")
        if not isinstance(gain, AbstractGain):
            gain = ConstantGain(gain)
        robust = Sign() if robust is None else robust
        if not isinstance(robust, AbstractRobust):
            raise TypeError(
                "robust must be a fatjax robust term (fatjax.Sign(), fatjax.Saturation(width), "
                f"fatjax.Tanh(width)), got {robust!r}"
            )
        check_nonnegative("delta", delta)
        check_positive("gamma", gamma)
        if weight is not None:
            array = concrete(weight)
            if array is not None and (
                array.ndim != 2
                or array.shape[0] != array.shape[1]
                or not np.allclose(array, array.T)
                or np.any(np.linalg.eigvalsh(array) <= 0)
            ):
                raise ValueError("weight (W) must be a symmetric positive definite matrix")
            weight = _as_float(weight)
        self.basis = basis
        self.gain = gain
        self.delta, self.gamma = map(_as_float, (delta, gamma))
        self.robust = robust
        self.weight = weight
        self.dhat0 = None if dhat0 is None else _as_float(dhat0)

    def check(self, system):
        m = system.state_dim
        self.basis.check(m)
        gain_shape = eqx.filter_eval_shape(self.gain, 0.0).shape
        if gain_shape not in ((), (m,)):
            raise ValueError(
                f"gain gives diag K(t) of shape {gain_shape}, expected () or ({m},) for {type(system).__name__}"
            )
        for name, value in (("delta", self.delta), ("gamma", self.gamma), ("width", self.robust.width)):
            check_vector(name, value, m)
        if self.weight is not None and self.weight.shape != (m, m):
            raise ValueError(f"weight (W) must have shape ({m}, {m}), got {self.weight.shape}")
        if self.dhat0 is not None and self.dhat0.shape != (self.basis.size, m):
            raise ValueError(f"dhat0 must have shape ({self.basis.size}, {m}), got {self.dhat0.shape}")

    def init(self, system, x0):
        shape = (self.basis.size, system.state_dim)
        return jnp.zeros(shape, x0.dtype) if self.dhat0 is None else self.dhat0

    def __call__(self, t, x, dhat, system):
        psi = self.basis(t, x)
        ustar = -self.gain(t) * x - psi @ dhat - self.delta * self.robust(x)
        u = system.pseudoinverse(x, self.weight) @ ustar
        xdot = system.projector(x, self.weight) @ ustar
        dhat_dot = self.gamma * psi[:, None] * x[None, :]
        return Feedback(u=u, ustar=ustar, xdot=xdot, zdot=dhat_dot)


# Edits of a controller: new values in the same structure (no recompile), or another robust term.


def tunable_table(controller) -> Mapping[str, Tunable]:
    """`controller`'s table of tunable parameters (its class's `tunables`)."""
    table = type(controller).tunables if isinstance(controller, AbstractController) else {}
    if not table:
        raise TypeError(
            "controller must be a fatjax controller with tunable parameters (FATController, ProjectedFeedback, "
            f"PolarUnicycle, SamsonChained), got {controller!r}"
        )
    return table


def check_tunable_names(controller, names) -> tuple[str, ...]:
    """`names` (a comma-separated string or a sequence) as a tuple, each a parameter of
    `controller` (of its gain, only those of the gain class it has); `ValueError` otherwise."""
    fields = tunable_table(controller)
    if isinstance(names, str):
        names = tuple(n.strip() for n in names.split(",") if n.strip())
    names = tuple(names)
    known = ", ".join(fields)
    if not names:
        raise ValueError(f"names must name at least one of {known}")
    for name in names:
        if name not in fields:
            raise ValueError(f"cannot tune {name!r}: the parameters of {type(controller).__name__} are {known}")
        part = fields[name].part
        if part is not None and not isinstance(getattr(controller, part[0]), part[1]):
            owners = " or ".join(cls.__name__ for cls in (part[1] if isinstance(part[1], tuple) else (part[1],)))
            raise ValueError(
                f"{name!r} is a parameter of {owners}, but the "
                f"controller's {part[0]} is {type(getattr(controller, part[0])).__name__}"
            )
    if len(set(names)) != len(names):
        raise ValueError(f"names must not repeat, got {list(names)}")
    return names


def with_values(controller: AbstractController, values: Mapping[str, Any]) -> AbstractController:
    """`controller` with the named tunable parameters replaced (by `eqx.tree_at`; no recompile)."""
    names = check_tunable_names(controller, tuple(values))
    fields = [tunable_table(controller)[name].get for name in names]
    replace = [jnp.asarray(values[name]) for name in names]
    return eqx.tree_at(lambda c: [get(c) for get in fields], controller, replace, is_leaf=lambda v: v is None)


def with_robust(controller: FATController, robust: AbstractRobust | str) -> FATController:
    """`controller` with the robust term replaced: by a `fatjax.AbstractRobust`, or by the
    shape named (`"sign"`, `"saturation"`, `"tanh"`) with the current term's `width`."""
    if not isinstance(controller, FATController):
        raise TypeError(f"only a FATController has a robust term to reshape, got {type(controller).__name__}")
    if isinstance(robust, str):
        robust = make_robust(robust, controller.robust.width)
    return dataclasses.replace(controller, robust=robust)


def smooth(controller: AbstractController) -> AbstractController:
    """`controller` with the FAT sign robust term (eq. 15) replaced by `tanh` of the same
    width: a boundary-layer version whose gradient is informative (what tuning and the
    smooth objectives differentiate). Other controllers, and FAT with `saturation` or
    `tanh`, are returned as they are."""
    if isinstance(controller, FATController) and controller.robust.smooth() is not controller.robust:
        return with_robust(controller, controller.robust.smooth())
    return controller
