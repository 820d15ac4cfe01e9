"""Eager argument checks: clear `ValueError`/`TypeError`s before anything compiles.

Values can only be checked when they are concrete; under `jit`, `vmap` or `grad` they
are tracers and only their shapes are checked (the traced path is the user's own
composition, and a bad value there shows up in the result code instead).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def concrete(value) -> np.ndarray | None:
    """`value` as a numpy array, or None when it is (or holds) a tracer."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError) as error:
        if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(value)):
            return None
        raise TypeError(f"expected a number or an array of numbers, got {value!r}") from error


def _numeric(name: str, value) -> np.ndarray | None:
    try:
        return concrete(value)
    except TypeError:
        raise TypeError(f"{name} must be a number or an array of numbers, got {value!r}") from None


def check_finite(name: str, value) -> None:
    array = _numeric(name, value)
    if array is not None and not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array.tolist()}")


def check_positive(name: str, value) -> None:
    array = _numeric(name, value)
    if array is not None and not (np.all(np.isfinite(array)) and np.all(array > 0)):
        raise ValueError(f"{name} must be finite and > 0, got {array.tolist()}")


def check_nonnegative(name: str, value) -> None:
    array = _numeric(name, value)
    if array is not None and not (np.all(np.isfinite(array)) and np.all(array >= 0)):
        raise ValueError(f"{name} must be finite and >= 0, got {array.tolist()}")


def check_vector(name: str, value, size: int, *, allow_scalar: bool = True) -> None:
    """`value` must have shape `()` (when allowed) or `(size,)`."""
    shape = np.shape(value)
    allowed = [(size,)] + ([()] if allow_scalar else [])
    if shape not in allowed:
        expected = f"a scalar or shape ({size},)" if allow_scalar else f"shape ({size},)"
        raise ValueError(f"{name} must be {expected}, got shape {shape}")


def check_int(name: str, value, *, minimum: int) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")


def as_key(key, name: str = "key"):
    """A typed PRNG key from `jax.random.key(seed)` (or a raw `uint32[2]` `PRNGKey`): the
    one check of every `key=` argument."""
    if isinstance(key, jax.Array) and jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        typed = key
    elif isinstance(key, (jax.Array, np.ndarray)) and key.dtype == np.uint32 and key.shape[-1:] == (2,):
        typed = jax.random.wrap_key_data(key)
    else:
        raise TypeError(f"{name} must be a JAX PRNG key (jax.random.key(seed)), got {key!r}")
    if typed.shape != ():
        raise ValueError(f"{name} must be a single PRNG key, got a batch of shape {typed.shape}")
    return typed
