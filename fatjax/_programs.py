"""Chunk programs kept across processes, so that a command run again skips tracing.

JAX's persistent compilation cache saves the compile, but it is keyed by the lowered
program: every process still traces the study first, and tracing a diffrax solve is most
of what a warm `fatjax montecarlo` spends before its first step (docs/benchmarks.md).
Here a traced chunk program is also exported (`jax.export`, StableHLO) next to JAX's
cache, under a key computed without tracing, and a later process with the same key
calls the stored program instead (its compile then comes from JAX's cache as before).

The key must change whenever the program would, so it is built only from what is known
to be stable: fatjax's own source, the versions of the libraries that trace it, JAX's
configuration and the equinox settings read at import, the devices, and the study's
structure, with every class and function named by module and qualified name and every
static value by its `repr`. A study that holds anything else (a function or class of the
user's, a lambda, an object whose `repr` is an address) gets no key and is traced as
always. Programs with host callbacks cannot be exported (equinox's raising checks, the
library's default; the command line turns them into NaNs): a marker file says so, and
those are traced as always too. A stored program that cannot be read is traced again and
replaced.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import sys
import types

import jax

from ._atomic import write_atomically

# Packages whose classes and functions may appear in a stored program's key: their
# versions are in the key, so that a name stands for the same code.
_PACKAGES = ("fatjax", "diffrax", "equinox", "lineax", "optimistix", "jax", "jaxlib", "numpy", "builtins")
_VERSIONED = ("jax", "jaxlib", "diffrax", "equinox", "lineax", "optimistix", "numpy")
FOLDER = "fatjax-programs"  # inside JAX's compilation cache folder


class _Unstable(Exception):
    """A value that cannot be named stably across processes."""


@functools.cache
def _environment() -> str:
    """What the key shares across every study of this process: fatjax's source, the
    libraries' versions and the Python version."""
    digest = hashlib.sha256(sys.version.encode())
    for name in _VERSIONED:
        digest.update(f"{name}={importlib.metadata.version(name)};".encode())
    root = os.path.dirname(os.path.abspath(__file__))
    for folder, _, names in sorted(os.walk(root)):
        for name in sorted(n for n in names if n.endswith(".py")):
            path = os.path.join(folder, name)
            digest.update(os.path.relpath(path, root).encode())
            with open(path, "rb") as file:
                digest.update(file.read())
    return digest.hexdigest()


def _named(value) -> str:
    """`module.qualname` of a module-level class or function of an allowed package."""
    module, qualname = getattr(value, "__module__", None) or "", getattr(value, "__qualname__", "")
    if module.split(".")[0] not in _PACKAGES or not qualname or "<" in qualname:
        raise _Unstable(value)
    return f"{module}.{qualname}"


def _plain(value) -> str:
    """A stable text for a static value (`_Unstable` if there is none)."""
    if value is None or isinstance(value, (bool, int, float, complex, str, bytes)):
        return f"{type(value).__name__}:{value!r}"
    if isinstance(value, (tuple, list)):
        return f"{type(value).__name__}(" + ",".join(_plain(v) for v in value) + ")"
    if isinstance(value, dict):
        return "dict(" + ",".join(f"{_plain(k)}:{_plain(v)}" for k, v in sorted(value.items(), key=repr)) + ")"
    if isinstance(value, (type, types.FunctionType, types.BuiltinFunctionType)):
        return _named(value)
    if isinstance(value, functools.partial):
        return f"partial({_plain(value.func)},{_plain(value.args)},{_plain(value.keywords)})"
    text = repr(value)
    # A sentinel or enum of an allowed package (equinox's `Missing`, a dtype): its repr
    # names it; an object whose repr is its address does not.
    if " at 0x" in text or type(value).__module__.split(".")[0] not in _PACKAGES:
        raise _Unstable(value)
    return f"{_named(type(value))}:{text}"


def _structure(treedef) -> str:
    """Every node of a pytree structure: its type, by name, and its static data."""
    data = treedef.node_data()
    if data is None:
        return "*"
    kind, aux = data
    return f"{_named(kind)}[{_plain(aux)}](" + ",".join(_structure(c) for c in treedef.children()) + ")"


def key(members, problem, study_key, chunk: int, devices, split_by_device: bool) -> str | None:
    """The stored program's name for this chunk program, or None if it has none."""
    if jax.config.jax_compilation_cache_dir is None or jax.process_count() > 1:
        return None
    leaves, treedef = jax.tree_util.tree_flatten(problem)
    try:
        parts = [
            _environment(),
            _named(members),
            _structure(treedef),
            *(
                f"{leaf.dtype}{leaf.shape}{getattr(leaf, 'weak_type', False)}"
                if hasattr(leaf, "shape") and hasattr(leaf, "dtype")
                else _plain(leaf)
                for leaf in leaves
            ),
        ]
    except _Unstable:
        return None
    settings = {name: value for name, value in jax.config.values.items() if "cache" not in name}
    equinox = {name: value for name, value in os.environ.items() if name.startswith("EQX_")}
    parts += [
        repr(sorted(settings.items(), key=lambda item: item[0])),
        repr(sorted(equinox.items())),
        f"{study_key.dtype}{study_key.shape}",
        f"{chunk}",
        repr([(d.platform, d.device_kind, d.id) for d in devices]),
        f"{split_by_device}",
    ]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def _path(name: str, suffix: str = ".jax") -> str:
    return os.path.join(jax.config.jax_compilation_cache_dir, FOLDER, name + suffix)


def load(name: str | None):
    """The stored `jax.export.Exported` called `name`: False if the program cannot be
    stored (a marker says so), None if there is none or it cannot be read."""
    if name is None:
        return None
    if os.path.exists(_path(name, ".none")):
        return False
    try:
        with open(_path(name), "rb") as file:
            return jax.export.deserialize(bytearray(file.read()))
    except Exception:  # noqa: BLE001 - none, damaged or foreign: traced again and replaced
        return None


def save(name: str | None, jitted, *args):
    """Export `jitted` at `args`, store it as `name` and return it (what this process then
    compiles, so that the next one finds that compile in JAX's cache too). False for a
    study with no name, and for a program that cannot be exported (host callbacks, or
    anything else export refuses: the study is then traced as always), which leaves a
    marker; a folder that cannot be written stores nothing."""
    if name is None:
        return False
    try:
        exported = jax.export.export(jitted)(*args)
    except Exception:  # noqa: BLE001 - host callbacks ("not yet implemented"), or anything export refuses
        exported = False
    try:
        os.makedirs(os.path.dirname(_path(name)), exist_ok=True)
        if exported:
            blob = exported.serialize()
            write_atomically(_path(name), lambda file: file.write(blob))
        else:
            write_atomically(_path(name, ".none"), lambda file: None)
    except OSError:  # a read-only or full cache folder: this process still uses the program
        pass
    return exported
