"""argparse types of the files and folders a command writes: each checked while parsing (the
folder exists or can be made, it takes new files, the suffix names a format that can be
written), so that a bad one stops the command before any work."""

from __future__ import annotations

import argparse
import os
import tempfile

from ._errors import os_reason

TABLE_FORMATS = {"csv": (), "npz": (), "parquet": ("pandas", "pyarrow")}  # --table suffix -> packages it needs


def _nearest_existing(path: str) -> str:
    """`path` or its nearest ancestor that exists."""
    while not os.path.exists(path):
        parent = os.path.dirname(path)
        if parent == path:
            break
        path = parent
    return path


def _probe_folder(folder: str, text: str, verb: str) -> None:
    """Raise unless a new entry can be made in the existing folder `folder`."""
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".fatjax-probe-", dir=folder))
    except OSError as error:
        raise argparse.ArgumentTypeError(f"cannot {verb} {text!r} ({os_reason(error)})") from None


def output_dir(text: str) -> str:
    """argparse type: a folder to write into. It may exist (a folder we may write into) or
    not (it is made later, with its parents, so its nearest existing ancestor must be a
    folder we may write into)."""
    if not text:
        raise argparse.ArgumentTypeError("expected a folder, got ''")
    path = os.path.abspath(os.path.expanduser(text))
    if os.path.exists(path):
        if not os.path.isdir(path):
            raise argparse.ArgumentTypeError(f"{text!r} is a file, not a folder")
        _probe_folder(path, text, "write into folder")
        return text
    existing = _nearest_existing(path)
    if not os.path.isdir(existing):
        raise argparse.ArgumentTypeError(f"cannot create folder {text!r}: {existing!r} is a file")
    _probe_folder(existing, text, "create folder")
    return text


def plot_formats() -> dict[str, str]:
    """The file formats matplotlib can save (suffix -> name), without importing pyplot."""
    from matplotlib.backend_bases import FigureCanvasBase

    return FigureCanvasBase.get_supported_filetypes()


def missing_modules(names) -> list[str]:
    """Those of the top-level modules `names` that are not installed (none is imported)."""
    import importlib.util

    return [name for name in names if importlib.util.find_spec(name) is None]


class output_file:
    """argparse type: a file to write. Not a folder; its folder must exist (it is not made:
    a missing one is more often a typo than a wish) and take new files. `plot=True` also
    checks that matplotlib can write the format its suffix names. `formats={"csv": (),
    "parquet": ("pandas", "pyarrow")}` allows only those suffixes, each needing the
    packages named (checked installed, not imported)."""

    def __init__(self, plot: bool = False, formats: dict[str, tuple[str, ...]] | None = None):
        self.plot = plot
        self.formats = formats

    def __call__(self, text: str) -> str:
        if not text:
            raise argparse.ArgumentTypeError("expected a file name, got ''")
        path = os.path.abspath(os.path.expanduser(text))
        if self.formats is not None:
            suffix = os.path.splitext(path)[1].lower().lstrip(".")
            known = ", ".join(f".{name}" for name in self.formats)
            if suffix not in self.formats:
                what = f"suffix .{suffix}" if suffix else "no suffix"
                raise argparse.ArgumentTypeError(f"{text!r} has {what}: use one of {known}")
            missing = missing_modules(self.formats[suffix])
            if missing:
                raise argparse.ArgumentTypeError(
                    f"writing .{suffix} files ({text!r}) needs {' and '.join(missing)}: "
                    f'pip install {" ".join(missing)} (or pip install "fatjax[tables]")'
                )
        if self.plot:
            suffix = os.path.splitext(path)[1].lower().lstrip(".")
            formats = plot_formats()
            if not suffix:
                raise argparse.ArgumentTypeError(f"{text!r} has no suffix to name its format (e.g. {text}.png)")
            if suffix not in formats:
                raise argparse.ArgumentTypeError(
                    f"matplotlib cannot write .{suffix} files ({text!r}); use one of {', '.join(sorted(formats))}"
                )
        if os.path.isdir(path):
            raise argparse.ArgumentTypeError(f"{text!r} is a folder, not a file")
        folder = os.path.dirname(path)
        existing = _nearest_existing(folder)
        if not os.path.isdir(existing):
            raise argparse.ArgumentTypeError(f"cannot write {text!r}: {existing!r} is a file")
        if existing != folder:
            raise argparse.ArgumentTypeError(f"cannot write {text!r}: folder {os.path.dirname(text)!r} does not exist")
        if os.path.exists(path):
            try:
                with open(path, "ab"):
                    pass
            except OSError as error:
                raise argparse.ArgumentTypeError(f"cannot write {text!r} ({os_reason(error)})") from None
        else:
            _probe_folder(folder, text, "write")
        return text
