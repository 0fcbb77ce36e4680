"""Checked column access to Arrow tables (AV2 Feather and Parquet files): every defect is a RawDataError naming the file and column."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vehicle_agent.scenario.conversion import RawDataError, require_columns, require_finite

if TYPE_CHECKING:
    import pyarrow as pa


def checked_table(table: pa.Table, columns: tuple[str, ...], path: Path) -> pa.Table:
    """`table` once it has every one of `columns`, at least one row and no missing values in them."""
    require_columns(table.column_names, columns, str(path))
    if table.num_rows == 0:
        raise RawDataError(f"{path} has no rows")
    for name in columns:
        if table.column(name).null_count:
            raise RawDataError(f"{path}: column {name} has {table.column(name).null_count} missing (null) value(s)")
    return table


def numbers(table: pa.Table, column: str, path: Path, dtype: type = np.float64) -> np.ndarray:
    """A numeric column as `dtype`, all values finite."""
    import pyarrow as pa

    chunked = table.column(column)
    if not (pa.types.is_integer(chunked.type) or pa.types.is_floating(chunked.type)):
        raise RawDataError(f"{path}: column {column} must be numeric, it is {chunked.type}")
    values = chunked.to_numpy()
    require_finite(values.astype(np.float64), column, str(path))
    return values.astype(dtype)


def strings(table: pa.Table, column: str, path: Path) -> np.ndarray:
    """A string (or dictionary-encoded string) column as a numpy str array."""
    import pyarrow as pa

    chunked = table.column(column)
    if not (pa.types.is_string(chunked.type) or pa.types.is_large_string(chunked.type) or pa.types.is_dictionary(chunked.type)):
        raise RawDataError(f"{path}: column {column} must hold strings, it is {chunked.type}")
    return np.asarray(chunked.to_pylist() if pa.types.is_dictionary(chunked.type) else chunked.to_numpy(zero_copy_only=False), dtype=str)
