"""A Monte-Carlo study's members, or a rare-event estimate's samples, as a table: columns of
numpy arrays, a pandas frame, or a file (CSV, numpy's `.npz`, Parquet). A study: one row per
member, with index, `x0` and final state per named state, final error, converged, settling
time, peak input and `dhat`, steps, result name, retried, and each perturbation's drawn
parameters (`bias_x`, ...; numbered, `bias1_x`, when a kind appears twice). A rare-event
estimate (`fatjax.rare_event`): one row per sample of every level, with its level, `x0` per
named state, final error (inf where the rollout failed) and whether it ends above the
threshold."""

from __future__ import annotations

import csv
import math
import os

import numpy as np

from ._atomic import write_atomically

__all__ = ["table", "to_pandas", "write_table"]


def table(result) -> dict[str, np.ndarray]:
    """A `fatjax.MonteCarloResult`'s members, or a `fatjax.RareEventResult`'s samples, as
    columns of plain numpy arrays (the module docstring lists them)."""
    from ._rare_event import RareEventResult
    from ._results import result_name

    if isinstance(result, RareEventResult):
        columns = {"level": result.samples_level}
        columns |= {f"x0_{name}": result.samples_x0[:, j] for j, name in enumerate(result.state_names)}
        return columns | {
            "final_error": result.samples_final_error,
            "above": result.samples_final_error > result.threshold,
        }

    columns = {"index": np.arange(result.n)}
    columns |= {f"x0_{name}": result.x0[:, j] for j, name in enumerate(result.state_names)}
    columns |= {f"final_{name}": result.final_state[:, j] for j, name in enumerate(result.state_names)}
    with np.errstate(invalid="ignore"):
        columns["final_error"] = np.where(result.successful, np.max(result.final_error, axis=1), np.nan)
    columns |= {
        "converged": result.converged,
        "settling_time": result.settling_time,
        "peak_input": result.peak_input,
        "peak_dhat": result.peak_dhat,
        "num_steps": result.num_steps,
        "result": np.array([result_name(code) for code in result.result], dtype=object),
        "retried": result.retried,
    }
    columns |= result.perturbation
    return columns


def to_pandas(result):
    """`table(result)` as a pandas DataFrame (`pip install "fatjax[tables]"`)."""
    try:
        import pandas as pd
    except ImportError:
        raise ImportError('to_pandas needs pandas: pip install "fatjax[tables]"') from None
    return pd.DataFrame(table(result))


def write_table(result, path: str) -> None:
    """`table(result)` to `path`: `.csv` with the standard library (booleans as 1/0, a
    missing number, such as a failed member's final error, as an empty field, `inf` as
    inf), `.npz` with numpy (one array a column, the exact values, `np.load(path)` reads
    it back; far faster to write than a CSV, whose time is nearly all formatting each
    number), `.parquet` through pandas and pyarrow (`pip install "fatjax[tables]"`).
    Written atomically (`fatjax._atomic`): a reader sees the old table or the new one."""
    columns = table(result)
    suffix = os.path.splitext(path)[1].lower()
    if suffix == ".parquet":
        import pandas as pd

        frame = pd.DataFrame(columns)
        write_atomically(path, lambda file: frame.to_parquet(file, index=False))
    elif suffix == ".npz":
        # Result names as fixed-width text, so that reading needs no pickle. Written to an
        # open file: `np.savez` appends .npz to a name without it.
        arrays = {name: column.astype(str) if column.dtype == object else column for name, column in columns.items()}
        write_atomically(path, lambda file: np.savez(file, **arrays))
    else:
        write_atomically(path, lambda file: _write_csv(file, columns), text=True)


def _write_csv(file, columns: dict[str, np.ndarray]) -> None:
    writer = csv.writer(file)
    writer.writerow(columns)
    # A column at a time, not cell by cell: the formatting is most of a large table's time.
    writer.writerows(zip(*(_csv_cells(np.asarray(column)) for column in columns.values()), strict=True))


def _csv_cells(column: np.ndarray) -> list:
    """A column's CSV fields: booleans as 1/0, numbers as `repr` (nan as an empty field)."""
    if column.dtype == bool:
        return ["1" if value else "0" for value in column.tolist()]
    if np.issubdtype(column.dtype, np.floating):
        return ["" if value != value else repr(value) for value in column.tolist()]
    return column.tolist()


def jsonable(value):
    """Arrays to lists; non-finite floats to None (JSON has no inf or nan)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (np.ndarray, np.generic)) or hasattr(value, "__array__"):
        return jsonable(np.asarray(value).tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
