"""Files written whole or not at all (`fatjax._atomic`): a write that fails or is interrupted
leaves the old file as it was and no temporary file; the tables of `fatjax.export`, the
study folder's chunks and tuning's parameter files all go that way."""

import csv
import os

import numpy as np
import pytest

import fatjax
from fatjax import export
from fatjax._atomic import write_atomically

from .test_compare import _study


class _Failed(Exception):
    pass


def _half_then(error):
    """A writer that writes part of a file, then raises `error`."""

    def writer(file):
        file.write(b"half of a new file")
        raise error

    return writer


@pytest.mark.parametrize("error", [_Failed("disk full"), KeyboardInterrupt()])
def test_a_failed_or_interrupted_write_leaves_the_old_file_and_no_temporary(tmp_path, error):
    path = tmp_path / "file.bin"
    path.write_bytes(b"the old file")
    with pytest.raises(type(error)):
        write_atomically(path, _half_then(error))
    assert path.read_bytes() == b"the old file"
    assert os.listdir(tmp_path) == ["file.bin"]


def test_a_failed_first_write_leaves_nothing(tmp_path):
    with pytest.raises(_Failed):
        write_atomically(tmp_path / "new.bin", _half_then(_Failed()))
    assert os.listdir(tmp_path) == []


def test_the_old_file_stays_readable_while_the_new_one_is_written(tmp_path):
    path = tmp_path / "file.txt"
    path.write_text("old")
    seen = []

    def writer(file):
        file.write("new,\n")
        file.flush()
        seen.append(path.read_text())  # what a reader sees meanwhile

    write_atomically(path, writer, text=True)
    assert seen == ["old"] and path.read_text() == "new,\n"
    assert os.listdir(tmp_path) == ["file.txt"]


def _result(n=3) -> fatjax.MonteCarloResult:
    """A hand-made unicycle study of `n` members (no solve needed for a table)."""
    return _study(
        final_state=np.arange(3.0 * n).reshape(n, 3),
        result=np.zeros(n, int),
        num_steps=np.arange(n),
        settling_time=np.full(n, 2.0),
        peak_input=np.ones(n),
    )


@pytest.mark.parametrize("suffix", ["csv", "npz"])
def test_a_table_is_written_atomically(tmp_path, monkeypatch, suffix):
    path = tmp_path / f"members.{suffix}"
    export.write_table(_result(3), str(path))
    before = path.read_bytes()
    # The next table's write fails part-way (after its first rows, for the CSV).
    if suffix == "csv":
        cells = export._csv_cells
        calls = []

        def failing(column):
            calls.append(column)
            if len(calls) > 2:
                raise _Failed("disk full")
            return cells(column)

        monkeypatch.setattr(export, "_csv_cells", failing)
    else:
        monkeypatch.setattr(export.np, "savez", lambda file, **arrays: _half_then(_Failed())(file))
    with pytest.raises(_Failed):
        export.write_table(_result(5), str(path))
    assert path.read_bytes() == before and os.listdir(tmp_path) == [path.name]
    monkeypatch.undo()
    export.write_table(_result(5), str(path))
    if suffix == "csv":
        with open(path, newline="") as file:
            rows = list(csv.reader(file))
        assert len(rows) == 1 + 5 and rows[0][:2] == ["index", "x0_x"]
    else:
        with np.load(path, allow_pickle=False) as data:
            np.testing.assert_array_equal(data["final_y"], _result(5).final_state[:, 1])
    assert os.listdir(tmp_path) == [path.name]


def test_tuning_parameters_are_written_atomically(tmp_path, monkeypatch):
    path = tmp_path / "params.json"
    fatjax.tune.save_params(path, {"gain": np.array([1.0, 2.0])})
    before = path.read_bytes()

    def no_rename(source, target):
        raise _Failed("the rename failed")

    monkeypatch.setattr(os, "replace", no_rename)
    with pytest.raises(_Failed):
        fatjax.tune.save_params(path, {"gain": np.array([3.0, 4.0])})
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["params.json"]
    monkeypatch.undo()
    values, _ = fatjax.tune.read_params(path)
    np.testing.assert_array_equal(values["gain"], [1.0, 2.0])
