"""Shared plumbing of the raw-dataset adapters: input errors that name what was wrong, and progress.

Every adapter (av2, l5kit, eth_ucy) raises `RawDataError` (a ValueError) for input it cannot
convert, with a message naming the file and the column or field, and FileNotFoundError for
a file or folder that is not there. Adapters report their stages through a `ProgressFn`, so a
command line can draw a progress bar without the adapters knowing about terminals.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from vehicle_agent.typing import NDArrayBool

# (what is being done now, fraction of the conversion done so far in [0, 1]) -> None
ProgressFn = Callable[[str, float], None]

# The recording platform of both Argoverse 2 and Lyft Level 5: manufacturer length, width
# (without mirrors), height in m.
FORD_FUSION_HYBRID_SIZE_M = (4.87, 1.85, 1.48)


class RawDataError(ValueError):
    """Raw dataset input that cannot be converted; the message names the file and the field."""


def silent(stage: str, fraction: float) -> None:
    """A `ProgressFn` that reports nothing."""


def require_file(path: Path, what: str) -> Path:
    """`path` if it is a file, else FileNotFoundError saying which input it should have been."""
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist")
    return path


def require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise FileNotFoundError(f"{what} {path} does not exist or is not a directory")
    return path


def require_columns(available: Iterable[str], required: Iterable[str], where: str) -> None:
    """Raise RawDataError listing every required column (or field) missing from `where`."""
    present = list(available)
    missing = [name for name in required if name not in present]
    if missing:
        raise RawDataError(f"{where} lacks column(s) {', '.join(missing)}; it has: {', '.join(present) or 'nothing'}")


def require_finite(values: np.ndarray, column: str, where: str, rows: NDArrayBool | None = None) -> None:
    """Raise RawDataError naming the column and the first offending row if any value is NaN or inf."""
    bad = ~np.isfinite(values)
    if bad.ndim > 1:
        bad = bad.reshape(bad.shape[0], -1).any(axis=1)
    if rows is not None:
        bad &= rows
    if np.any(bad):
        first = int(np.flatnonzero(bad)[0])
        raise RawDataError(f"{where}: column {column} has {int(bad.sum())} non-finite value(s), the first at row {first}")


def require_positive(values: np.ndarray, column: str, where: str) -> None:
    bad = ~(values > 0.0)
    if np.any(bad):
        first = int(np.flatnonzero(bad.reshape(bad.shape[0], -1).any(axis=1))[0])
        raise RawDataError(f"{where}: column {column} has {int(bad.sum())} value(s) that are not positive, the first at row {first}")
