"""Parameter files: tuned values as JSON (`fatjax tune --out`, a checkpoint), read back and
put into a controller of the class and structure they were tuned for."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp
import numpy as np

from .._atomic import write_atomically
from ..controller import AbstractController, check_tunable_names, tunable_table, with_values
from ..export import jsonable
from ..systems import AbstractSystem
from ._params import tuned_shape

_FORMAT = "fatjax-params"


def save_params(path: str | os.PathLike, values: Mapping[str, Any], **meta) -> None:
    """Write parameter values (and JSON-able `meta`) to `path` as JSON, atomically: a
    temporary file in the same folder, then a rename, so a reader never sees half a file.
    A non-finite number in `meta` (a failed member's inf final error) is written as null;
    a non-finite parameter value raises `ValueError`."""
    document = {"format": _FORMAT, "version": 1, "params": {name: np.asarray(v).tolist() for name, v in values.items()}}
    document.update(jsonable(meta))
    text = json.dumps(document, indent=2, allow_nan=False)
    write_atomically(os.fspath(path), lambda file: file.write(text.encode()))


def read_params(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """`(values by name, the rest of the document)` from a file `save_params` wrote."""
    try:
        with open(path) as file:
            document = json.load(file)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"cannot read parameters from {os.fspath(path)!r}: {error}") from None
    if (
        not isinstance(document, dict)
        or document.get("format") != _FORMAT
        or not isinstance(document.get("params"), dict)
    ):
        raise ValueError(f"{os.fspath(path)!r} is not a fatjax parameter file (written by fatjax tune --out)")
    values = {}
    for name, value in document.pop("params").items():
        try:
            values[name] = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{os.fspath(path)!r}: parameter {name!r} must be numbers, got {value!r}") from None
    return values, document


def load_params(path: str | os.PathLike, controller: AbstractController, system: AbstractSystem) -> AbstractController:
    """`controller` with the parameter values saved in `path` (by `fatjax tune --out`).
    A file that says which controller class it was tuned for loads only into that class."""
    values, meta = read_params(path)
    where = os.fspath(path)
    saved_for = meta.get("controller", type(controller).__name__)
    if saved_for != type(controller).__name__:
        raise ValueError(f"{where!r} holds parameters of a {saved_for}, not of a {type(controller).__name__}")
    try:
        check_tunable_names(controller, tuple(values))
    except ValueError as error:
        raise ValueError(f"{where!r}: {error}") from None
    fields = tunable_table(controller)
    for name, value in values.items():
        field = fields[name]
        expected = tuned_shape(field, controller, system)
        allowed = (expected, ()) if field.shape == "state" else (expected,)
        if value.shape not in allowed:
            raise ValueError(
                f"{where!r}: parameter {name!r} must have shape {expected} "
                f"for {type(system).__name__}, got {value.shape}"
            )
        problem = field.constraint.problem(value)
        if problem is not None:
            raise ValueError(f"{where!r}: parameter {name!r} {problem}")
    dtype = jnp.result_type(float)
    return with_values(controller, {name: jnp.asarray(value, dtype) for name, value in values.items()})
