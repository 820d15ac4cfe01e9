"""Files written whole or not at all: a temporary file beside the target, flushed to disk,
then renamed over it.

Every file fatjax writes for later use goes through here: a study folder's chunks and
`config.json`, the chunk programs kept across processes, tuning's parameter files and
checkpoints, and the tables of `fatjax.export`. A reader (a resumed study, a second
process, a user's script) then sees the old file or the new one, never half of one, and
a write that is interrupted (Ctrl-C, SIGTERM) or fails (a full disk) leaves the old file
as it was and no temporary file behind. `os.replace` is atomic within one file system,
which a temporary file in the target's own folder is on.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import IO, Any

__all__ = ["write_atomically"]


def write_atomically(path: str | os.PathLike, writer: Callable[[IO[Any]], object], *, text: bool = False) -> None:
    """Call `writer(file)` on a temporary file beside `path`, then rename it to `path`.

    `file` is opened in binary mode, or with `text=True` in text mode with universal
    newlines off (`newline=""`, as `csv` wants). Its contents reach the disk (`fsync`)
    before the rename, so that a crash after it cannot leave a named but empty file.
    Whatever `writer` raises (or an interruption while it runs) is raised again after the
    temporary file is removed; `path` is then untouched."""
    path = os.fspath(path)
    temporary = f"{path}.{os.getpid()}.tmp"
    try:
        with open(temporary, "w" if text else "wb", **({"newline": ""} if text else {})) as file:
            writer(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise
