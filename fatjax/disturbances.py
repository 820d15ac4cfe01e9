"""Bounded disturbances `xi(t, x)` of eq. (1), as modules a plant's `disturbance` takes.

Their parameters are arrays, so a batch of plants with different disturbances (one per
Monte-Carlo member, say) is one `vmap` away and changing them never recompiles.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._checks import check_finite, check_nonnegative

__all__ = ["AbstractDisturbance", "ConstantBias", "Sinusoid", "Sum"]


def _as_float(value) -> Array:
    return jnp.asarray(value, dtype=jnp.result_type(float))


class AbstractDisturbance(eqx.Module):
    """A disturbance `xi(t, x)` (eq. 1): shape `()` (every state alike) or `(m,)`."""

    @abc.abstractmethod
    def __call__(self, t, x: Float[Array, " m"]) -> Float[Array, "*m"]:
        """`xi` at `(t, x)`."""


class ConstantBias(AbstractDisturbance):
    """`xi = bias`, constant; `|xi_j| = |bias_j|`."""

    bias: Float[Array, "*m"]

    def __init__(self, bias):
        check_finite("bias", bias)
        self.bias = _as_float(bias)

    def __call__(self, t, x):
        return self.bias.astype(x.dtype)


class Sinusoid(AbstractDisturbance):
    """`xi = amplitude sin(2 pi frequency t + phase)` (frequency in Hz); `|xi_j| <= |amplitude_j|`."""

    amplitude: Float[Array, "*m"]
    frequency: Float[Array, "*m"]
    phase: Float[Array, "*m"]

    def __init__(self, amplitude, frequency=1.0, phase=0.0):
        check_finite("amplitude", amplitude)
        check_nonnegative("frequency", frequency)
        check_finite("phase", phase)
        self.amplitude, self.frequency, self.phase = map(_as_float, (amplitude, frequency, phase))

    def __call__(self, t, x):
        dtype = x.dtype
        t = jnp.asarray(t, dtype)
        return self.amplitude.astype(dtype) * jnp.sin(2 * jnp.pi * self.frequency.astype(dtype) * t + self.phase.astype(dtype))


class Sum(AbstractDisturbance):
    """`xi = sum of terms`: several disturbances acting at once."""

    terms: tuple

    def __init__(self, *terms):
        if not terms or not all(callable(term) for term in terms):
            raise TypeError(f"Sum takes one or more disturbances (functions (t, x) -> xi), got {terms!r}")
        self.terms = terms

    def __call__(self, t, x):
        return sum((jnp.broadcast_to(term(t, x), x.shape).astype(x.dtype) for term in self.terms), jnp.zeros_like(x))
