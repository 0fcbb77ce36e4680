"""V2X-Seq (DAIR-V2X-Seq) trajectory-forecasting scene -> unified scenario (`v2x-seq:<dir>?scene=<id>`).

Layout. The cooperative part of V2X-Seq-TFD is one folder `cooperative-vehicle-infrastructure`
holding, per split (`train`, `val`, ...), three csv files of every 10 s scene:

    cooperative-trajectories/<split>/data/<scene>.csv     reference (fused) tracks
    vehicle-trajectories/<split>/data/<scene>.csv         the ego vehicle's own tracker
    infrastructure-trajectories/<split>/data/<scene>.csv  the roadside unit's own tracker

`<dir>` is that folder or the dataset root holding it (e.g. V2X-Seq-TFD-Example); every split
is searched for `<scene>` (`scene=<split>/<id>` picks the copy in one split, should an id be in
several). The `scene` option may be left out only when there is one scene.

Columns. Each side file has `city, timestamp, id, type, sub_type, tag, x, y, z, length, width,
height, theta, v_x, v_y, intersect_id`, one row per (timestamp, id): timestamp in Unix seconds
(float), x/y in metres in a UTM-like city frame (right-handed, x east, y north; float64 keeps
~1e-9 m at 4.7e6 m, so nothing is subtracted), z the ground height (0.0 in the published
files, so the box centre is z + half the object's height), full box sizes in metres, theta the
heading in radians, v_x/v_y in m/s; `tag` is AV (the ego vehicle), TARGET_AGENT, AGENT_2..5 or
OTHERS. The ego's rows have empty sizes and sub_type. The cooperative file adds `vic_tag, from_side,
car_side_id, road_side_id`, written by DAIR-V2X-Seq's trajectory fusion (tools/trajectory_fusion):
per row, `from_side` is 1 when the box is the vehicle side's (matched to an infrastructure track
or vehicle-only) and 2 when only the infrastructure tracked it, `car_side_id` / `road_side_id`
the object's id in the vehicle / infrastructure file at that time (-1: that side had no matched
track then). `vic_tag` ("car", empty for the ego) is not used. The maintainers call the file
"for reference" (DAIR-V2X-Seq issue #18): it is the best available ground truth.

Conversion decisions:
- Objects and boxes are the cooperative file's tracks, ids as recorded (they must be >= 0); the
  timeline is its distinct timestamps (10 Hz). Timestamps are rounded to the nearest millisecond
  before conversion to int ns (float seconds near 1.66e9 carry ~2e-7 s of error, the data's
  resolution is 0.1 s), and used as the GPS-time axis as they are (Unix time).
- The side files may start and end at other times and their timestamps may differ from the
  cooperative ones by a few ms: each side row goes to the nearest cooperative frame if it lies
  within (strictly less than) half the median frame period, else it is dropped. Rows are never
  aligned by their order in a file.
- Classes: `sub_type` when present, else `type` (see LABEL_CLASSES). Traffic cones, fences and
  unknown (static) objects are dropped; any other label is a RawDataError.
- Sizes: the per-object median of its rows' finite sizes; an object without any (the ego)
  gets the class-typical box of the procedural scenarios. Velocities: v_x/v_y where both are
  finite, else finite differences of the positions.
- Parties: the ego vehicle (the cooperative id tagged AV) and the infrastructure side. The
  infrastructure becomes an IV with id max(cooperative ids) + 1 that stands still (velocity 0,
  yaw 0) as a pole-like box (0.5 x 0.5 x 4.0 m) of class CAR: the ObjectClass list cannot grow
  (learned checkpoints depend on it) and IVs are never scored as targets, so the class only
  matters as an occluder. The csv files carry no pose of the roadside sensors, so the pole
  stands at the centroid of the infrastructure file's track positions: an approximation, used
  only as the viewpoint for range and ray casting.
- Views (`Scenario.views`, replayed by the `dataset` detector) are each side's OWN tracks: a side
  id is linked to the cooperative id it is named with in most cooperative rows (car_side_id for
  the vehicle, road_side_id for the infrastructure; ties: the lower cooperative id), and
  seen[t, v, n] holds where the side's file has a row of an id linked to object n at frame t
  while object n is valid there (also at frames whose cooperative row names no id of that side:
  the fusion did not match it then, but the side did track it). Two rows for one cell: the one
  whose id the cooperative row names, else the lower id. views.position_m / yaw_rad are that
  row's own box (x, y, z + half the object's height, theta). Side ids the cooperative file never
  names, and the vehicle file's own AV rows, are not in the views; the infrastructure may see
  the ego.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vehicle_agent.scenario.arrow_tables import checked_table, numbers, strings
from vehicle_agent.scenario.conversion import (
    ProgressFn,
    RawDataError,
    require_columns,
    require_dir,
    require_file,
    require_positive,
    silent,
)
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, PartyViews, Scenario
from vehicle_agent.scenario.tracks import RowIndex, appearance_rank, finite_difference_velocity
from vehicle_agent.scenario.urban import CLASS_SPECS
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

if TYPE_CHECKING:
    import pyarrow as pa

ROOT_DIR = "cooperative-vehicle-infrastructure"
COOPERATIVE_DIR = "cooperative-trajectories"
VEHICLE_DIR = "vehicle-trajectories"
INFRASTRUCTURE_DIR = "infrastructure-trajectories"

SIDE_COLUMNS = (
    "city",
    "timestamp",
    "id",
    "type",
    "sub_type",
    "tag",
    "x",
    "y",
    "z",
    "length",
    "width",
    "height",
    "theta",
    "v_x",
    "v_y",
    "intersect_id",
)
COOPERATIVE_COLUMNS = (*SIDE_COLUMNS, "vic_tag", "from_side", "car_side_id", "road_side_id")
# Columns that may be empty: the ego's sizes and sub_type, velocities, bookkeeping strings.
NULLABLE_COLUMNS = frozenset({"city", "sub_type", "length", "width", "height", "v_x", "v_y", "intersect_id", "vic_tag"})
FLOAT_COLUMNS = ("timestamp", "x", "y", "z", "length", "width", "height", "theta", "v_x", "v_y")
INT_COLUMNS = ("id", "from_side", "car_side_id", "road_side_id")
STRING_COLUMNS = ("city", "type", "sub_type", "tag", "intersect_id", "vic_tag")

EGO_TAG = "AV"
NO_SIDE_ID = -1  # car_side_id / road_side_id of a row that side did not track
FROM_SIDES = (1, 2)  # 1: the vehicle side's box, 2: the infrastructure side's only

# sub_type (or type, where sub_type is empty) -> class; names from DAIR-V2X-Seq's fusion tool.
LABEL_CLASSES: dict[str, ObjectClass] = {
    "VEHICLE": ObjectClass.CAR,  # type of the ego's rows, which have no sub_type
    "CAR": ObjectClass.CAR,
    "VAN": ObjectClass.VAN,
    "TRUCK": ObjectClass.TRUCK,
    "BUS": ObjectClass.BUS,
    "BICYCLE": ObjectClass.CYCLIST,
    "CYCLIST": ObjectClass.CYCLIST,
    "TRICYCLIST": ObjectClass.CYCLIST,
    "MOTORCYCLIST": ObjectClass.CYCLIST,
    "BARROWLIST": ObjectClass.PEDESTRIAN,  # a person pushing a cart, at walking speed
    "PEDESTRIAN": ObjectClass.PEDESTRIAN,
}
IGNORED_LABELS = frozenset({"TRAFFICCONE", "TRAFFICCONE_DOWN", "FENCE", "UNKNOWN_UNMOVABLE", "UNKNOWN"})

INFRASTRUCTURE_SIZE_M = (0.5, 0.5, 4.0)  # a pole: only an occluder and a viewpoint
VIEWS_SOURCE = "V2X-Seq: each side's own tracks (vehicle-/infrastructure-trajectories csv), linked by car_side_id/road_side_id"


def scene_files(path: Path, scene: str | None) -> tuple[str, Path, Path, Path]:
    """(scene id, cooperative, vehicle, infrastructure csv) of `scene` under `path`.

    `path` is the `cooperative-vehicle-infrastructure` folder or a folder holding it; every split
    is searched. `scene` may be None only where there is exactly one scene.

    Raises:
        FileNotFoundError: the folder, or one of the scene's three files, is missing.
        RawDataError: no scene, an unknown or ambiguous scene id, or several scenes and none chosen.
    """
    path = require_dir(Path(path), "V2X-Seq folder")
    root = path if (path / COOPERATIVE_DIR).is_dir() else path / ROOT_DIR
    require_dir(root / COOPERATIVE_DIR, f"V2X-Seq {COOPERATIVE_DIR} folder (in {path} or its {ROOT_DIR})")
    splits: dict[str, list[str]] = {}
    for csv in sorted(root.glob(f"{COOPERATIVE_DIR}/*/data/*.csv")):
        splits.setdefault(csv.stem, []).append(csv.parent.parent.name)
    if not splits:
        raise RawDataError(f"{root / COOPERATIVE_DIR} holds no <split>/data/<scene>.csv file")
    available = sorted(splits, key=lambda s: (len(s), s))
    some = ", ".join(available[:10]) + (f", ... ({len(available)} scenes)" if len(available) > 10 else "")
    if scene is None:
        if len(available) > 1:
            raise RawDataError(f"{root} holds {len(available)} scenes; choose one with ?scene=<id> (available: {some})")
        scene = available[0]
    wanted_split, _, scene = scene.rpartition("/")  # "val/10000": the copy in that split
    if scene not in splits or (wanted_split and wanted_split not in splits[scene]):
        raise RawDataError(f"{root}: no scene {scene!r} in {COOPERATIVE_DIR}/{wanted_split or '*'}/data (available: {some})")
    if not wanted_split and len(splits[scene]) > 1:
        raise RawDataError(
            f"{root}: scene {scene!r} is in several splits ({', '.join(splits[scene])}); name one, e.g. ?scene={splits[scene][0]}/{scene}"
        )
    split = wanted_split or splits[scene][0]
    files = tuple(
        require_file(root / kind / split / "data" / f"{scene}.csv", f"V2X-Seq {kind} file")
        for kind in (COOPERATIVE_DIR, VEHICLE_DIR, INFRASTRUCTURE_DIR)
    )
    return scene, files[0], files[1], files[2]


def load_v2x_seq_scenario(path: Path, scene: str | None = None, progress: ProgressFn = silent) -> Scenario:
    """Convert one V2X-Seq-TFD cooperative scene into a `Scenario` named "v2x-seq:<scene>".

    Args:
        path: the `cooperative-vehicle-infrastructure` folder or the dataset root holding it.
        scene: the scene id (csv file stem), or "<split>/<id>"; may be None where the folder holds one scene.
        progress: called with each stage and the fraction done.

    Raises:
        FileNotFoundError: the folder or one of the scene's three csv files is missing.
        RawDataError: a file is unreadable, lacks a column, or holds bad values (the message names
            the file and the column).
    """
    scene, cooperative_path, vehicle_path, infrastructure_path = scene_files(Path(path), scene)

    progress(f"reading {COOPERATIVE_DIR}/{cooperative_path.name}", 0.0)
    coop = _read_csv(cooperative_path, COOPERATIVE_COLUMNS)
    coop_ns = _timestamps_ns(coop, cooperative_path)
    timestamps_ns = np.unique(coop_ns)
    if timestamps_ns.size < 2:
        raise RawDataError(f"{cooperative_path}: needs rows at two or more timestamps, found {timestamps_ns.size}")
    coop_ids = numbers(coop, "id", cooperative_path, np.int64)
    if np.any(coop_ids < 0):
        first = int(np.flatnonzero(coop_ids < 0)[0])
        raise RawDataError(f"{cooperative_path}: column id must be >= 0 (object ids), found {coop_ids[first]} at row {first}")
    from_side = numbers(coop, "from_side", cooperative_path, np.int64)
    bad_side = ~np.isin(from_side, FROM_SIDES)
    if np.any(bad_side):
        first = int(np.flatnonzero(bad_side)[0])
        raise RawDataError(
            f"{cooperative_path}: column from_side must be 1 (vehicle) or 2 (infrastructure), found {from_side[first]} at row {first}"
        )
    tags = strings(coop, "tag", cooperative_path)
    ego_ids = np.unique(coop_ids[tags == EGO_TAG])
    if ego_ids.size != 1:
        raise RawDataError(
            f"{cooperative_path}: column tag marks {ego_ids.size} ids {ego_ids.tolist()} as {EGO_TAG}, expected exactly one ego vehicle"
        )
    ego_id = int(ego_ids[0])

    progress("indexing the cooperative tracks", 0.2)
    keys, object_of_row = np.unique(coop_ids, return_inverse=True)
    frame_of_row = np.searchsorted(timestamps_ns, coop_ns)
    every = RowIndex(frame=frame_of_row, obj=object_of_row, n_frames=timestamps_ns.size, n_objects=keys.size)
    _reject_duplicates(every, coop_ids, coop_ns, cooperative_path)
    label_names, label_of_row = np.unique(_labels(coop, cooperative_path), return_inverse=True)
    key_label = label_names[every.majority(label_of_row, label_names.size)]
    kept_key = ~np.isin(key_label, list(IGNORED_LABELS)) | (keys == ego_id)
    rows = np.flatnonzero(kept_key[object_of_row])
    kept_keys = keys[kept_key]
    _, rank = appearance_rank(frame_of_row[rows], np.searchsorted(kept_keys, coop_ids[rows]), kept_keys, timestamps_ns.size)
    n_tracks = kept_keys.size
    column_of_key = np.full(keys.size, -1, dtype=np.int64)
    column_of_key[kept_key] = rank
    column_of_row = column_of_key[object_of_row]  # (R,) column of every row, -1 where dropped
    # The infrastructure IV is the last column.
    index = RowIndex(frame=frame_of_row[rows], obj=column_of_row[rows], n_frames=timestamps_ns.size, n_objects=n_tracks + 1)
    object_ids = np.empty(n_tracks + 1, dtype=np.int64)
    object_ids[rank] = kept_keys
    infrastructure_id = int(keys[-1]) + 1
    object_ids[-1] = infrastructure_id

    progress("reference boxes", 0.35)
    object_class = np.full(n_tracks + 1, int(ObjectClass.CAR), dtype=np.int64)
    # The ego is kept whatever its label (a car unless labelled otherwise).
    object_class[rank] = [int(LABEL_CLASSES.get(name, ObjectClass.CAR)) for name in key_label[kept_key].tolist()]
    size_m = _object_sizes(coop, rows, index, object_class, cooperative_path)
    valid = index.valid()
    xy_m = np.stack([numbers(coop, c, cooperative_path)[rows] for c in ("x", "y")], axis=1)
    ground_m = numbers(coop, "z", cooperative_path)[rows]
    position_m = index.scatter(np.column_stack([xy_m, ground_m + 0.5 * size_m[index.obj, 2]]))
    yaw_rad = index.scatter(numbers(coop, "theta", cooperative_path)[rows])
    velocity_mps = _velocities(coop, rows, index, position_m, valid, timestamps_ns)

    progress(f"reading {VEHICLE_DIR}/{vehicle_path.name}", 0.5)
    ego_column = int(rank[np.searchsorted(kept_keys, ego_id)])
    grid = _Grid(timestamps_ns, object_ids, column_of_row, frame_of_row, valid, size_m)
    car_side_id = numbers(coop, "car_side_id", cooperative_path, np.int64)
    vehicle = _side_views(vehicle_path, car_side_id, grid, own_column=ego_column, own_tag=EGO_TAG)
    progress(f"reading {INFRASTRUCTURE_DIR}/{infrastructure_path.name}", 0.7)
    road_side_id = numbers(coop, "road_side_id", cooperative_path, np.int64)
    infrastructure = _side_views(infrastructure_path, road_side_id, grid, own_column=n_tracks, own_tag=None)

    progress("placing the infrastructure", 0.9)
    position_m[:, -1] = infrastructure.pole_position_m
    valid[:, -1] = True
    size_m[-1] = INFRASTRUCTURE_SIZE_M
    views = PartyViews(
        party_ids=np.array([ego_id, infrastructure_id], dtype=np.int64),
        seen=np.stack([vehicle.seen, infrastructure.seen], axis=1),
        position_m=np.stack([vehicle.position_m, infrastructure.position_m], axis=1),
        yaw_rad=np.stack([vehicle.yaw_rad, infrastructure.yaw_rad], axis=1),
        source=VIEWS_SOURCE,
    )
    return Scenario(
        name=f"v2x-seq:{scene}",
        timestamps_ns=timestamps_ns.astype(np.int64),
        object_ids=object_ids,
        object_class=object_class,
        size_m=size_m,
        position_m=np.where(valid[..., None], position_m, 0.0),
        yaw_rad=np.where(valid, yaw_rad, 0.0),
        velocity_mps=np.where(valid[..., None], velocity_mps, 0.0),
        valid=valid,
        iv_ids=(ego_id, infrastructure_id),
        views=views,
    )


@dataclasses.dataclass(frozen=True, eq=False)
class _SideViews:
    """One side's views and the place of its pole (the centroid of its track positions)."""

    seen: NDArrayBool  # (T, N)
    position_m: NDArrayFloat  # (T, N, 3), NaN where not seen
    yaw_rad: NDArrayFloat  # (T, N), NaN where not seen
    pole_position_m: NDArrayFloat  # (3,)


@dataclasses.dataclass(frozen=True, eq=False)
class _Grid:
    """The cooperative file's (T, N) grid that the side rows are mapped onto."""

    timestamps_ns: NDArrayInt  # (T,)
    object_ids: NDArrayInt  # (N,) id of every column
    column_of_row: NDArrayInt  # (R,) column of every cooperative row, -1 where the object is dropped
    frame_of_row: NDArrayInt  # (R,)
    valid: NDArrayBool  # (T, N)
    size_m: NDArrayFloat  # (N, 3)


def _side_views(path: Path, side_id_of_coop_row: NDArrayInt, grid: _Grid, own_column: int, own_tag: str | None) -> _SideViews:
    """The views of the side whose file is `path` (see the module docstring).

    Args:
        side_id_of_coop_row: (R,) the cooperative file's car_side_id or road_side_id column.
        own_column: the side's own column (it never sees itself).
        own_tag: the tag of the side's own rows in its file (the vehicle's AV), or None.
    """
    table = _read_csv(path, SIDE_COLUMNS)
    side_ns = _timestamps_ns(table, path)
    side_ids = numbers(table, "id", path, np.int64)
    xyz = np.stack([numbers(table, c, path) for c in ("x", "y", "z")], axis=1)
    theta = numbers(table, "theta", path)
    _reject_side_duplicates(side_ids, side_ns, path)
    t, n = grid.valid.shape

    # The nearest cooperative frame, if strictly within half a period.
    times = grid.timestamps_ns
    right = np.clip(np.searchsorted(times, side_ns), 0, t - 1)
    left = np.clip(right - 1, 0, t - 1)
    frame = np.where(np.abs(side_ns - times[left]) < np.abs(side_ns - times[right]), left, right)
    aligned = 2 * np.abs(side_ns - times[frame]) < int(np.median(np.diff(times)))

    named = (side_id_of_coop_row != NO_SIDE_ID) & (grid.column_of_row >= 0)
    link_side, link_column = _majority_links(side_id_of_coop_row[named], grid.column_of_row[named], grid.object_ids)
    column = np.full(side_ids.size, -1, dtype=np.int64)
    if link_side.size:
        at = np.clip(np.searchsorted(link_side, side_ids), 0, link_side.size - 1)
        column = np.where(link_side[at] == side_ids, link_column[at], -1)
    own = column == own_column
    if own_tag is not None:
        own |= strings(table, "tag", path) == own_tag  # the side's own pose, not a perception
    keep = aligned & (column >= 0) & ~own
    keep[keep] = grid.valid[frame[keep], column[keep]]
    rows = np.flatnonzero(keep)

    # Two rows for one cell: the id the cooperative row names there first, then the lower id.
    named_grid = np.full((t, n), NO_SIDE_ID, dtype=np.int64)
    named_grid[grid.frame_of_row[named], grid.column_of_row[named]] = side_id_of_coop_row[named]
    cell = frame[rows] * n + column[rows]
    is_named = side_ids[rows] == named_grid[frame[rows], column[rows]]
    order = np.lexsort((side_ids[rows], ~is_named, cell))
    chosen = rows[order[np.concatenate([[True], cell[order][1:] != cell[order][:-1]])]] if rows.size else rows

    seen = np.zeros((t, n), dtype=np.bool_)
    position_m = np.full((t, n, 3), np.nan)
    yaw_rad = np.full((t, n), np.nan)
    f, c = frame[chosen], column[chosen]
    seen[f, c] = True
    position_m[f, c] = xyz[chosen] + np.outer(0.5 * grid.size_m[c, 2], [0.0, 0.0, 1.0])
    yaw_rad[f, c] = theta[chosen]
    pole_m = np.array([xyz[:, 0].mean(), xyz[:, 1].mean(), float(np.median(xyz[:, 2])) + 0.5 * INFRASTRUCTURE_SIZE_M[2]])
    return _SideViews(seen, position_m, yaw_rad, pole_m)


def _majority_links(side_ids: NDArrayInt, columns: NDArrayInt, object_ids: NDArrayInt) -> tuple[NDArrayInt, NDArrayInt]:
    """(sorted unique side ids, the column each is named with in most rows; ties: the lower object id)."""
    if side_ids.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    pairs, counts = np.unique(np.column_stack([side_ids, columns]), axis=0, return_counts=True)
    order = np.lexsort((object_ids[pairs[:, 1]], -counts, pairs[:, 0]))
    pairs = pairs[order]
    first = np.concatenate([[True], pairs[1:, 0] != pairs[:-1, 0]])
    return pairs[first, 0], pairs[first, 1]


def _read_csv(path: Path, columns: tuple[str, ...]) -> pa.Table:
    """The csv as a table with every one of `columns`, typed, at least one row, nulls only where allowed."""
    import pyarrow as pa
    from pyarrow import csv

    types = {c: pa.float64() for c in FLOAT_COLUMNS} | {c: pa.int64() for c in INT_COLUMNS} | {c: pa.string() for c in STRING_COLUMNS}
    try:
        table = csv.read_csv(path, convert_options=csv.ConvertOptions(column_types=types, strings_can_be_null=False))
    except (pa.ArrowException, OSError) as error:
        raise RawDataError(f"{path} is not a readable V2X-Seq csv: {error}") from error
    require_columns(table.column_names, columns, str(path))
    return checked_table(table, tuple(c for c in columns if c not in NULLABLE_COLUMNS), path)


def _timestamps_ns(table: pa.Table, path: Path) -> NDArrayInt:
    """int ns of the float-second `timestamp` column, rounded to the millisecond first."""
    seconds = numbers(table, "timestamp", path)
    return np.rint(seconds * 1e3).astype(np.int64) * (NS_PER_S // 1000)


def _labels(table: pa.Table, path: Path) -> np.ndarray:
    """(R,) sub_type where present, else type, upper case; RawDataError for a label outside LABEL_CLASSES/IGNORED_LABELS."""
    sub_type = np.char.upper(np.char.strip(strings(table, "sub_type", path)))
    kind = np.char.upper(np.char.strip(strings(table, "type", path)))
    labels = np.where(sub_type != "", sub_type, kind)
    unknown = sorted(set(np.unique(labels).tolist()) - set(LABEL_CLASSES) - IGNORED_LABELS)
    if unknown:
        known = ", ".join(sorted(LABEL_CLASSES)) + "; dropped: " + ", ".join(sorted(IGNORED_LABELS))
        raise RawDataError(f"{path}: columns sub_type/type hold unknown V2X-Seq labels {unknown}; known: {known}")
    return labels


def _reject_duplicates(index: RowIndex, ids: NDArrayInt, times_ns: NDArrayInt, path: Path) -> None:
    duplicates = index.duplicates()
    if duplicates.size:
        row = int(duplicates[0])
        raise RawDataError(f"{path}: id {ids[row]} has two rows at timestamp {times_ns[row] / NS_PER_S:.3f} s (row {row})")


def _reject_side_duplicates(ids: NDArrayInt, times_ns: NDArrayInt, path: Path) -> None:
    order = np.lexsort((ids, times_ns))
    repeat = (ids[order][1:] == ids[order][:-1]) & (times_ns[order][1:] == times_ns[order][:-1])
    if np.any(repeat):
        row = int(np.max(order[np.flatnonzero(repeat)[0] : np.flatnonzero(repeat)[0] + 2]))
        raise RawDataError(f"{path}: id {ids[row]} has two rows at timestamp {times_ns[row] / NS_PER_S:.3f} s (row {row})")


def _object_sizes(table: pa.Table, rows: NDArrayInt, index: RowIndex, object_class: NDArrayInt, path: Path) -> NDArrayFloat:
    """(N, 3) median finite length/width/height per object; class-typical where an object has none."""
    raw = np.stack([table.column(c).to_numpy().astype(np.float64)[rows] for c in ("length", "width", "height")], axis=1)
    present = np.isfinite(raw)
    require_positive(np.where(present, raw, 1.0), "length/width/height", str(path))
    size_m = index.median(np.where(present, raw, np.nan))
    typical = np.array([CLASS_SPECS[ObjectClass(c)].size_m for c in object_class.tolist()], dtype=np.float64)
    return np.ascontiguousarray(np.where(np.isfinite(size_m), size_m, typical), dtype=np.float64)


def _velocities(
    table: pa.Table, rows: NDArrayInt, index: RowIndex, position_m: NDArrayFloat, valid: NDArrayBool, timestamps_ns: NDArrayInt
) -> NDArrayFloat:
    """(T, N, 2) recorded v_x/v_y where both are finite, finite differences of the positions elsewhere."""
    recorded = index.scatter(np.stack([table.column(c).to_numpy().astype(np.float64)[rows] for c in ("v_x", "v_y")], axis=1), fill=np.nan)
    derived = finite_difference_velocity(position_m[..., :2], valid, timestamps_ns)
    return np.where(np.isfinite(recorded).all(axis=-1, keepdims=True), recorded, derived)
