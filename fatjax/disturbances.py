"""Bounded disturbances `xi(t, x)` of eq. (1), as modules a plant's `disturbance` takes.

Their parameters are arrays, so a batch of plants with different disturbances (one per
Monte-Carlo member, say) is one `vmap` away and changing them never recompiles.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._checks import check_finite, check_int, check_nonnegative

__all__ = ["AbstractDisturbance", "BandLimitedNoise", "ConstantBias", "Sinusoid", "Sum", "add_disturbance", "with_bias"]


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
        return self.amplitude.astype(dtype) * jnp.sin(
            2 * jnp.pi * self.frequency.astype(dtype) * t + self.phase.astype(dtype)
        )


class BandLimitedNoise(AbstractDisturbance):
    """Smooth random noise below `cutoff` Hz with the hard bound `|xi_j| <= bound_j`:

        xi_j(t) = (bound_j / K) sum_k cos(2 pi f_kj t + phi_kj),   k = 1..K,

    with `f_kj` uniform in the `k`-th of `K` equal bands of `[0, cutoff]` (so the spectrum
    covers the band evenly) and `phi_kj` uniform in `[0, 2 pi)`, all drawn from `key`.
    The amplitudes sum to `bound_j`, which is what makes the bound hold at every `t`; the
    price is an RMS of `bound_j / sqrt(2 K)`, well below the bound. A deterministic,
    smooth function of `t` once drawn, so adaptive solvers and gradients see an ordinary
    vector field; `vmap` over keys gives one noise per Monte-Carlo member.
    """

    bound: Float[Array, " m"]
    frequencies: Float[Array, "K m"]
    phases: Float[Array, "K m"]

    def __init__(self, bound, cutoff=1.0, *, key, state_dim: int, components: int = 16):
        check_nonnegative("bound", bound)
        check_nonnegative("cutoff", cutoff)
        check_int("state_dim", state_dim, minimum=1)
        check_int("components", components, minimum=1)
        bound = _as_float(bound)
        if bound.shape not in ((), (state_dim,)):
            raise ValueError(f"bound must be a scalar or of shape ({state_dim},), got shape {bound.shape}")
        dtype = bound.dtype
        band_key, phase_key = jax.random.split(key)
        offsets = jax.random.uniform(band_key, (components, state_dim), dtype)
        bands = jnp.arange(components, dtype=dtype)[:, None]
        self.bound = jnp.broadcast_to(bound, (state_dim,))
        self.frequencies = _as_float(cutoff) * (bands + offsets) / components
        self.phases = jax.random.uniform(phase_key, (components, state_dim), dtype, 0.0, 2 * jnp.pi)

    def __call__(self, t, x):
        dtype = x.dtype
        t = jnp.asarray(t, dtype)
        waves = jnp.cos(2 * jnp.pi * self.frequencies.astype(dtype) * t + self.phases.astype(dtype))
        return self.bound.astype(dtype) * jnp.mean(waves, axis=0)


class Sum(AbstractDisturbance):
    """`xi = sum of terms`: several disturbances acting at once."""

    terms: tuple

    def __init__(self, *terms):
        if not terms or not all(callable(term) for term in terms):
            raise TypeError(f"Sum takes one or more disturbances (functions (t, x) -> xi), got {terms!r}")
        self.terms = terms

    def __call__(self, t, x):
        return sum((jnp.broadcast_to(term(t, x), x.shape).astype(x.dtype) for term in self.terms), jnp.zeros_like(x))


def add_disturbance(system, xi):
    """`system` with the disturbance `xi` added to the one it already has (eq. 1): the one
    meaning of a disturbance put on a plant, in studies (perturbations), tuning (`bias`)
    and the worst-case search alike."""
    new = xi if system.disturbance is None else Sum(system.disturbance, xi)
    return eqx.tree_at(lambda s: s.disturbance, system, new, is_leaf=lambda node: node is None)


def with_bias(system, bias):
    """`system` with a constant disturbance `bias` added to its own (`add_disturbance`)."""
    return add_disturbance(system, ConstantBias(bias))
