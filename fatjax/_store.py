"""A study's folder: `config.json` (the study's configuration and its hash) and one `.npz`
file per finished chunk, each written atomically (`fatjax._atomic`), so that a killed run
leaves only whole files. Read back without pickle; a chunk of another configuration is
refused by name, and a file that cannot be used is reported (`StudyFolderWarning`) and left
for the engine to compute again: chunks are derived data.
"""

from __future__ import annotations

import glob
import json
import os
import warnings
import zipfile

import numpy as np

from ._atomic import write_atomically

__all__ = ["Store", "StudyFolderWarning"]


class StudyFolderWarning(UserWarning):
    """A file in a study folder could not be used and is being computed again."""


class Store:
    """A study's folder: `config.json` and one `.npz` file per finished chunk, each written
    to a temporary name and renamed, so that a killed run leaves only whole files."""

    def __init__(self, folder: str, config: dict, config_hash: str, *, label: str = "out"):
        self.folder, self.config_hash = folder, config_hash
        if os.path.exists(folder) and not os.path.isdir(folder):
            raise ValueError(f"{label}={folder!r} is a file, not a folder: name a folder for the study")
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as error:
            raise ValueError(f"{label}={folder!r} cannot be created: {error.strerror or error}") from None
        if not os.access(folder, os.W_OK | os.X_OK):
            raise ValueError(f"{label}={folder!r} is not writable")
        path = os.path.join(folder, "config.json")
        if os.path.exists(path):
            try:
                with open(path, "rb") as file:
                    stored = json.loads(file.read().decode())
                stored_hash = stored["config_hash"]
            except (OSError, ValueError, KeyError, TypeError) as error:
                raise ValueError(
                    f"{path} is damaged ({type(error).__name__}): if you know the study's settings, delete "
                    "config.json and run them again to resume (chunk files of other settings are refused), "
                    f"or use a new folder; the chunk files in {folder!r} are kept"
                ) from None
            if stored_hash != config_hash:
                raise ValueError(
                    f"{label}={folder!r} holds a study with a different configuration "
                    f"(hash {str(stored_hash)[:12]}, this one {config_hash[:12]}); "
                    "use a new folder to start a new study, or the same settings to resume that one"
                )
        else:
            document = json.dumps({"config_hash": config_hash, "config": config}, indent=2).encode()
            write_atomically(path, lambda file: file.write(document))

    def save(self, stage: str, first: int, arrays: dict) -> None:
        path = os.path.join(self.folder, f"{stage}-{first:010d}.npz")
        write_atomically(path, lambda file: np.savez(file, config_hash=np.asarray(self.config_hash), **arrays))

    def load(self, stage: str, expected: dict[str, tuple[tuple, np.dtype]], n: int) -> list[dict]:
        """The chunks of `stage` that are whole and belong to this study. `expected` gives
        each array's per-member shape and dtype; a file that cannot be read or does not
        fit is reported (`StudyFolderWarning`) and left to be computed again."""
        chunks = []
        for path in sorted(glob.glob(os.path.join(self.folder, f"{stage}-*.npz"))):
            try:
                with np.load(path, allow_pickle=False) as data:
                    stored_hash = str(data["config_hash"])
                    if stored_hash == self.config_hash:
                        chunk = {name: data[name] for name in data.files if name != "config_hash"}
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as error:
                # ValueError: numpy refusing an object array (pickle) or a bad header.
                warnings.warn(f"{path} is unreadable ({_reason(error)}); computing it again", StudyFolderWarning)
                continue
            if stored_hash != self.config_hash:
                raise ValueError(
                    f"{path} belongs to a different study (configuration hash mismatch): "
                    "move it out of the folder, or use a new folder"
                )
            problem = _misfit(chunk, expected, n)
            if problem:
                warnings.warn(f"{path} is damaged ({problem}); computing it again", StudyFolderWarning)
                continue
            chunks.append(chunk)
        return chunks


def _reason(error: BaseException) -> str:
    text = str(error).splitlines()[0] if str(error) else ""
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def _misfit(chunk: dict, expected: dict, n: int) -> str:
    """What is wrong with a loaded chunk ('' if nothing)."""
    indices = chunk.get("indices")
    if indices is None or indices.ndim != 1 or not np.issubdtype(indices.dtype, np.integer):
        return "no member indices"
    if indices.size and (indices.min() < 0 or indices.max() >= n):
        return "member indices outside the study"
    for name, (shape, dtype) in expected.items():
        array = chunk.get(name)
        if array is None:
            return f"no {name!r}"
        if array.shape != (indices.size, *shape) or array.dtype != dtype:
            return f"{name!r} has shape {array.shape} {array.dtype}, expected {(indices.size, *shape)} {dtype}"
    return ""
