"""A controller's tunable parameters: which it has, their values in the shape they are
tuned in, and the maps to and from the unconstrained space the optimiser moves in (each
parameter's `fatjax.constraints` constraint, read from its class's `tunables` table)."""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp

from ..constraints import Tunable
from ..controller import AbstractController, check_tunable_names, tunable_table
from ..systems import AbstractSystem


def tunable(controller: AbstractController) -> tuple[str, ...]:
    """The names of `controller`'s parameters that `tune` can move (of its gain's and its
    basis's, those of the class it has: `k` for a `ConstantGain`, `a, b, rate` for an
    `ExponentialGain`, `period` for a `Fourier` basis)."""
    return tuple(
        name
        for name, field in tunable_table(controller).items()
        if field.part is None or isinstance(getattr(controller, field.part[0]), field.part[1])
    )


def tuned_shape(field: Tunable, controller: AbstractController, system: AbstractSystem) -> tuple[int, ...]:
    """The shape a parameter is tuned (and saved) in."""
    m = system.state_dim
    if field.shape == "table":
        return (controller.basis.size, m)
    if field.shape == "own":
        return tuple(jnp.shape(field.get(controller)))
    return {"state": (m,), "scalar": (), "matrix": (m, m)}[field.shape]


def tunable_values(controller: AbstractController, system: AbstractSystem, names) -> dict[str, jax.Array]:
    """The current values of the named parameters: per-state ones broadcast to `(m,)`,
    scalar ones `()`, `W` `(m, m)`, `dhat0` `(N + 1, m)`, with `None` fields filled in
    (`W = I`, `dhat0 = 0`)."""
    names = check_tunable_names(controller, names)
    fields, dtype = tunable_table(controller), jnp.result_type(float)
    values = {}
    for name in names:
        field = fields[name]
        shape = tuned_shape(field, controller, system)
        value = field.get(controller)
        if value is None:  # only W and dhat0 default to None
            value = field.constraint.default(shape, dtype)
        value = jnp.broadcast_to(jnp.asarray(value, dtype), shape)
        field.constraint.check_start(name, value)
        values[name] = value
    return values


def unconstrain(values: Mapping[str, jax.Array], controller: AbstractController) -> dict[str, jax.Array]:
    """The unconstrained parameters that `constrain` maps back to `values` (parameters of
    `controller`, whose class says how each is constrained)."""
    fields = tunable_table(controller)
    return {name: fields[name].constraint.unconstrain(value) for name, value in values.items()}


def constrain(
    theta: Mapping[str, jax.Array], start: Mapping[str, jax.Array], controller: AbstractController
) -> dict[str, jax.Array]:
    """Parameter values of `controller` from unconstrained `theta`; `start` (the values
    tuning began from) says where the structural zeros of `a`, `b`, `delta` are."""
    fields = tunable_table(controller)
    return {name: fields[name].constraint.constrain(value, start.get(name)) for name, value in theta.items()}
