"""Argoverse 2 motion-forecasting scenario -> unified scenario (`av2-forecasting:<parquet or dir>`).

A scenario is one `scenario_<id>.parquet` file with one row per track per timestep:
`track_id, object_type, timestep (0..num_timestamps-1), position_x, position_y (m, city frame),
heading (rad), velocity_x, velocity_y (m/s), start_timestamp, end_timestamp (ns),
num_timestamps`, plus bookkeeping columns this adapter does not need (observed,
object_category, focal_track_id, city, ...). The timeline is start_timestamp + timestep times
the frame period (end - start) / (num_timestamps - 1): 10 Hz, 110 steps (11 s) in AV2.

Positions, headings and velocities come from AV2's own tracker and are used as recorded. The
file has no box sizes, so every class gets a typical one. The autonomous vehicle (track id
"AV") is the recording vehicle and becomes object 0; the other tracks follow in order of first
appearance. Static objects, background, construction and riderless bicycles are dropped (not
agents to forecast); every recorded car and bus may become a virtual IV.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vehicle_agent.scenario.arrow_tables import checked_table, numbers, strings
from vehicle_agent.scenario.conversion import FORD_FUSION_HYBRID_SIZE_M, ProgressFn, RawDataError, silent
from vehicle_agent.scenario.model import ObjectClass, Scenario
from vehicle_agent.scenario.tracks import RowIndex, appearance_rank
from vehicle_agent.scenario.urban import CLASS_SPECS
from vehicle_agent.scenario.virtual_ivs import DEFAULT_SELECTION, IvSelection, with_virtual_ivs

if TYPE_CHECKING:
    import pyarrow as pa

SCENARIO_GLOB = "scenario_*.parquet"
COLUMNS = (
    "track_id",
    "object_type",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "start_timestamp",
    "end_timestamp",
    "num_timestamps",
)
RECORDING_TRACK_ID = "AV"
RECORDING_VEHICLE_ID = 0
# Argo's fleet is Ford Fusion Hybrids (as in the sensor-log adapter).
RECORDING_VEHICLE_SIZE_M = FORD_FUSION_HYBRID_SIZE_M

OBJECT_TYPE_CLASSES: dict[str, ObjectClass] = {
    "vehicle": ObjectClass.CAR,
    "bus": ObjectClass.BUS,
    "motorcyclist": ObjectClass.CYCLIST,
    "cyclist": ObjectClass.CYCLIST,
    "pedestrian": ObjectClass.PEDESTRIAN,
}
IGNORED_OBJECT_TYPES = frozenset({"static", "background", "construction", "riderless_bicycle", "unknown"})
# Class-typical boxes (length, width, height in m; the procedural scenarios' sizes): the file carries none.
CLASS_SIZE_M: dict[ObjectClass, tuple[float, float, float]] = {
    c: CLASS_SPECS[c].size_m for c in (ObjectClass.CAR, ObjectClass.BUS, ObjectClass.CYCLIST, ObjectClass.PEDESTRIAN)
}


def scenario_file(path: Path) -> Path:
    """The parquet file `path` names: the file itself, or the one scenario_*.parquet in a directory.

    Raises:
        FileNotFoundError: nothing at `path`, or a directory without a scenario file.
        RawDataError: a directory with several scenario files (name one).
    """
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise FileNotFoundError(
            f"Argoverse 2 forecasting scenario {path} does not exist (expected a {SCENARIO_GLOB} file or a directory holding one)"
        )
    found = sorted(path.glob(SCENARIO_GLOB))
    if not found:
        raise FileNotFoundError(f"Argoverse 2 forecasting scenario directory {path} holds no {SCENARIO_GLOB} file")
    if len(found) > 1:
        names = ", ".join(p.name for p in found[:3]) + (", ..." if len(found) > 3 else "")
        raise RawDataError(f"{path} holds {len(found)} scenario files ({names}); name one of them")
    return found[0]


def load_av2_forecasting_scenario(path: Path, selection: IvSelection = DEFAULT_SELECTION, progress: ProgressFn = silent) -> Scenario:
    """Convert one AV2 motion-forecasting scenario into a `Scenario` named "av2-forecasting:<scenario file stem>".

    Args:
        path: the scenario's parquet file, or a directory holding exactly one.
        selection: how many IVs (the AV plus nearby vehicles) to make.
        progress: called with each stage and the fraction done.

    Raises:
        FileNotFoundError: no scenario file at `path`.
        RawDataError: an unreadable file, a missing column, no rows, unknown object types, bad
            timesteps or timestamps, a track twice at one timestep, or non-finite values.
    """
    file = scenario_file(path)
    progress(f"reading {file.name}", 0.0)
    table = _read_parquet(file)
    object_type = strings(table, "object_type", file)
    unknown = sorted(set(np.unique(object_type).tolist()) - set(OBJECT_TYPE_CLASSES) - IGNORED_OBJECT_TYPES)
    if unknown:
        raise RawDataError(f"{file}: column object_type has unknown Argoverse 2 object types {unknown}")

    progress("laying out the timeline", 0.3)
    timestep = numbers(table, "timestep", file, np.int64)
    n_steps = _single_value(numbers(table, "num_timestamps", file, np.int64), "num_timestamps", file)
    start_ns = _single_value(_timestamp_ns(numbers(table, "start_timestamp", file)), "start_timestamp", file)
    end_ns = _single_value(_timestamp_ns(numbers(table, "end_timestamp", file)), "end_timestamp", file)
    if n_steps < 2 or end_ns <= start_ns:
        raise RawDataError(
            f"{file}: needs num_timestamps >= 2 and end_timestamp after start_timestamp, got {n_steps} and {start_ns}..{end_ns}"
        )
    if timestep.min() < 0 or timestep.max() >= n_steps:
        bad = int(np.flatnonzero((timestep < 0) | (timestep >= n_steps))[0])
        raise RawDataError(f"{file}: column timestep must lie in 0..{n_steps - 1} (num_timestamps); row {bad} has {timestep[bad]}")
    period_ns = (end_ns - start_ns) / (n_steps - 1)
    timestamps_ns = start_ns + np.round(np.arange(n_steps) * period_ns).astype(np.int64)

    progress("indexing tracks", 0.5)
    rows = np.flatnonzero(np.isin(object_type, list(OBJECT_TYPE_CLASSES)))
    track_id = strings(table, "track_id", file)[rows]
    keys, track_of_row = np.unique(track_id, return_inverse=True)
    # The AV first (object 0, the recording vehicle), then by first appearance and track id.
    order, rank = appearance_rank(timestep[rows], track_of_row, keys, n_steps, first_key=keys != RECORDING_TRACK_ID)
    index = RowIndex(frame=timestep[rows], obj=rank[track_of_row], n_frames=n_steps, n_objects=keys.size)
    duplicates = index.duplicates()
    if duplicates.size:
        row = int(rows[duplicates[0]])
        raise RawDataError(f"{file}: track_id {track_id[duplicates[0]]} appears twice at timestep {timestep[row]} (row {row})")

    progress("reading positions and velocities", 0.7)
    xy_m = np.stack([numbers(table, c, file)[rows] for c in ("position_x", "position_y")], axis=1)
    velocity_mps = np.stack([numbers(table, c, file)[rows] for c in ("velocity_x", "velocity_y")], axis=1)
    heading_rad = numbers(table, "heading", file)[rows]
    valid = index.valid()
    sorted_keys = keys[order]
    names, type_of_row = np.unique(object_type[rows], return_inverse=True)
    # One class per track: the most frequent of its rows' object types.
    track_type = names[index.majority(type_of_row, names.size)]
    object_class = np.array([int(OBJECT_TYPE_CLASSES[name]) for name in track_type.tolist()], dtype=np.int64)
    size_m = np.array([CLASS_SIZE_M[ObjectClass(c)] for c in object_class.tolist()], dtype=np.float64).reshape(-1, 3)
    recording = sorted_keys == RECORDING_TRACK_ID
    size_m[recording] = RECORDING_VEHICLE_SIZE_M
    position_m = np.concatenate([index.scatter(xy_m), np.where(valid, 0.5 * size_m[None, :, 2], 0.0)[..., None]], axis=2)

    progress("choosing virtual IVs", 0.9)
    scenario = Scenario(
        name=f"av2-forecasting:{file.stem}",
        timestamps_ns=timestamps_ns,
        object_ids=np.arange(keys.size, dtype=np.int64),
        object_class=object_class,
        size_m=size_m,
        position_m=position_m,
        yaw_rad=index.scatter(heading_rad),
        velocity_mps=index.scatter(velocity_mps),
        valid=valid,
        iv_ids=(),
    )
    if not recording.any():  # a scenario without the AV: forecasting data only, no IV to run
        return scenario
    return with_virtual_ivs(scenario, RECORDING_VEHICLE_ID, selection)


def _read_parquet(path: Path) -> pa.Table:
    import pyarrow as pa
    from pyarrow import parquet

    try:
        table = parquet.read_table(path)
    except (pa.ArrowException, OSError) as error:
        raise RawDataError(f"{path} is not a readable Parquet file: {error}") from error
    return checked_table(table, COLUMNS, path)


def _timestamp_ns(values: np.ndarray) -> np.ndarray:
    """Integer ns of AV2's float64 timestamps, rounded to the microsecond: a double resolves only
    64 ns at ~3e17 ns, so the last digits are representation noise."""
    return np.round(values / 1e3).astype(np.int64) * 1000


def _single_value(values: np.ndarray, column: str, path: Path) -> int:
    """The one value a per-scenario column repeats on every row."""
    distinct = np.unique(values)
    if distinct.size != 1:
        raise RawDataError(f"{path}: column {column} must hold one value per scenario, found {distinct.size} ({distinct[:3].tolist()} ...)")
    return int(distinct[0])
