"""Lyft Level 5 (l5kit) zarr scene -> unified scenario (`l5kit:<zarr dir>`).

The zarr v2 group has three structured arrays: `scenes` (frame_index_interval), `frames`
(timestamp ns, agent_index_interval, ego_translation, ego_rotation 3x3, world frame) and
`agents` (centroid[2] world m, extent[3] full l/w/h, yaw rad, velocity[2] m/s, track_id,
label_probabilities[17] whose names are the group attribute `labels`). One scene is read.

The agents are the host vehicle's perception tracks, so the scene already shows only what
that one vehicle saw; its velocities are used as recorded. Each row's class is the argmax of
its label probabilities when that probability reaches `label_threshold` (l5kit's own default
filter is 0.5) and the label maps onto `ObjectClass`; other rows are dropped. An agent's class
is the majority over its kept rows. Agent ids are the track ids; the host becomes object 0
(l5kit track ids start at 1), with the box of its platform and velocities from finite
differences of its poses. Centroids are 2-D, so every box stands on a flat ground at z = 0.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vehicle_agent.scenario.conversion import (
    FORD_FUSION_HYBRID_SIZE_M,
    ProgressFn,
    RawDataError,
    require_columns,
    require_dir,
    require_finite,
    silent,
)
from vehicle_agent.scenario.model import ObjectClass, Scenario
from vehicle_agent.scenario.tracks import RowIndex, appearance_rank, finite_difference_velocity, rotation_yaw
from vehicle_agent.scenario.virtual_ivs import DEFAULT_SELECTION, IvSelection, with_virtual_ivs
from vehicle_agent.typing import NDArrayInt

SCENE_FIELDS = ("frame_index_interval",)
FRAME_FIELDS = ("timestamp", "agent_index_interval", "ego_translation", "ego_rotation")
AGENT_FIELDS = ("centroid", "extent", "yaw", "velocity", "track_id", "label_probabilities")

DEFAULT_LABEL_THRESHOLD = 0.5
RECORDING_VEHICLE_ID = 0
# Lyft's Level 5 fleet is Ford Fusion Hybrids.
RECORDING_VEHICLE_SIZE_M = FORD_FUSION_HYBRID_SIZE_M
# Perception tracks can report near-degenerate boxes; the model needs positive sizes.
MIN_EXTENT_M = 0.1

LABEL_CLASSES: dict[str, ObjectClass] = {
    "PERCEPTION_LABEL_CAR": ObjectClass.CAR,
    "PERCEPTION_LABEL_VAN": ObjectClass.VAN,
    "PERCEPTION_LABEL_TRAM": ObjectClass.BUS,
    "PERCEPTION_LABEL_BUS": ObjectClass.BUS,
    "PERCEPTION_LABEL_TRUCK": ObjectClass.TRUCK,
    "PERCEPTION_LABEL_EMERGENCY_VEHICLE": ObjectClass.CAR,  # mostly police cars and ambulances
    "PERCEPTION_LABEL_OTHER_VEHICLE": ObjectClass.CAR,
    "PERCEPTION_LABEL_BICYCLE": ObjectClass.CYCLIST,
    "PERCEPTION_LABEL_MOTORCYCLE": ObjectClass.CYCLIST,
    "PERCEPTION_LABEL_CYCLIST": ObjectClass.CYCLIST,
    "PERCEPTION_LABEL_MOTORCYCLIST": ObjectClass.CYCLIST,
    "PERCEPTION_LABEL_PEDESTRIAN": ObjectClass.PEDESTRIAN,
}
IGNORED_LABELS = frozenset(
    {
        "PERCEPTION_LABEL_NOT_SET",
        "PERCEPTION_LABEL_UNKNOWN",
        "PERCEPTION_LABEL_DONTCARE",
        "PERCEPTION_LABEL_ANIMAL",
        "AVRESEARCH_LABEL_DONTCARE",
    }
)


def find_zarr_group(path: Path) -> Path:
    """The zarr group at `path`, or the single `*.zarr` group inside the directory `path`."""
    path = require_dir(Path(path), "Lyft L5 zarr directory")
    if (path / ".zgroup").is_file():
        return path
    groups = sorted(p for p in path.glob("*.zarr") if (p / ".zgroup").is_file())
    if not groups:
        raise FileNotFoundError(f"{path} is neither a zarr v2 group (no .zgroup file) nor a directory holding one (*.zarr)")
    if len(groups) > 1:
        raise RawDataError(f"{path} holds several zarr groups ({', '.join(g.name for g in groups)}); name one of them")
    return groups[0]


def load_l5kit_scene(
    path: Path,
    scene_index: int = 0,
    selection: IvSelection = DEFAULT_SELECTION,
    label_threshold: float = DEFAULT_LABEL_THRESHOLD,
    progress: ProgressFn = silent,
) -> Scenario:
    """Convert one scene of an l5kit zarr dataset into a `Scenario` named "l5kit:<zarr name>/<scene>".

    Args:
        path: the zarr group directory, or a directory holding exactly one `*.zarr` group.
        scene_index: which scene of the group to convert.
        selection: how many IVs (the host vehicle plus nearby vehicles) to make.
        label_threshold: minimum label probability for a row to count as its argmax class.
        progress: called with each stage and the fraction done.

    Raises:
        FileNotFoundError: the directory or the group is missing.
        RawDataError: the group lacks an array, field or attribute, or holds bad values.
    """
    if not 0.0 <= label_threshold <= 1.0:
        raise ValueError(f"label_threshold must be in [0, 1], got {label_threshold}")
    group_path = find_zarr_group(path)
    progress(f"opening {group_path.name}", 0.0)
    group = _open_group(group_path)
    scenes = _structured(group, "scenes", SCENE_FIELDS, group_path)
    if not 0 <= scene_index < scenes.shape[0]:
        raise RawDataError(f"{group_path}/scenes has {scenes.shape[0]} scene(s); scene index {scene_index} does not exist")
    first_frame, end_frame = (int(i) for i in scenes[scene_index]["frame_index_interval"])
    frames_array = _structured(group, "frames", FRAME_FIELDS, group_path)
    if not 0 <= first_frame <= end_frame <= frames_array.shape[0]:
        raise RawDataError(
            f"{group_path}/scenes[{scene_index}]: frame_index_interval [{first_frame}, {end_frame}) "
            f"is outside frames (length {frames_array.shape[0]})"
        )
    if end_frame - first_frame < 2:
        raise RawDataError(f"{group_path}/scenes[{scene_index}] has {end_frame - first_frame} frame(s); a scenario needs at least 2")
    progress("reading frames", 0.1)
    frames = frames_array[first_frame:end_frame]
    timestamps_ns = frames["timestamp"].astype(np.int64)
    if np.any(np.diff(timestamps_ns) <= 0):
        raise RawDataError(f"{group_path}/frames: timestamp is not strictly increasing in scene {scene_index}")
    for field in ("ego_translation", "ego_rotation"):
        require_finite(frames[field], field, f"{group_path}/frames")
    intervals = frames["agent_index_interval"].astype(np.int64)
    agents_array = _structured(group, "agents", AGENT_FIELDS, group_path)
    if (
        np.any(intervals[:, 1] < intervals[:, 0])
        or np.any(intervals[1:, 0] != intervals[:-1, 1])
        or intervals[-1, 1] > agents_array.shape[0]
    ):
        raise RawDataError(
            f"{group_path}/frames: agent_index_interval must be contiguous, non-decreasing "
            f"and inside agents (length {agents_array.shape[0]})"
        )
    label_class = _label_classes(group, agents_array, group_path)

    progress("reading agents", 0.25)
    agents = agents_array[intervals[0, 0] : intervals[-1, 1]]
    frame_of_row = np.repeat(np.arange(timestamps_ns.size), intervals[:, 1] - intervals[:, 0])
    where = f"{group_path}/agents"
    for field in ("centroid", "extent", "yaw", "velocity", "label_probabilities"):
        require_finite(agents[field], field, where)

    progress("classifying agents", 0.45)
    probabilities = agents["label_probabilities"]
    best = probabilities.argmax(axis=1)
    row_class = label_class[best]
    rows = np.flatnonzero((probabilities.max(axis=1) >= label_threshold) & (row_class >= 0))
    track_id = agents["track_id"][rows].astype(np.int64)
    tracks, track_of_row = np.unique(track_id, return_inverse=True)
    order, rank = appearance_rank(frame_of_row[rows], track_of_row, tracks, timestamps_ns.size)
    # Column 0 is the host vehicle; agents follow in order of appearance.
    index = RowIndex(frame=frame_of_row[rows], obj=rank[track_of_row] + 1, n_frames=timestamps_ns.size, n_objects=tracks.size + 1)
    duplicates = index.duplicates()
    if duplicates.size:
        row = int(rows[duplicates[0]])
        raise RawDataError(
            f"{where}: track_id {track_id[duplicates[0]]} appears twice in frame {first_frame + int(frame_of_row[row])} "
            f"(agent row {intervals[0, 0] + row})"
        )

    progress("building tracks", 0.6)
    valid = index.valid()
    valid[:, 0] = True
    extent_m = np.maximum(agents["extent"][rows].astype(np.float64), MIN_EXTENT_M)
    size_m = index.median(extent_m)
    size_m[0] = RECORDING_VEHICLE_SIZE_M
    xy_m = index.scatter(agents["centroid"][rows])
    xy_m[:, 0] = frames["ego_translation"][:, :2]
    position_m = np.concatenate([xy_m, np.where(valid, 0.5 * size_m[None, :, 2], 0.0)[..., None]], axis=2)
    yaw_rad = index.scatter(agents["yaw"][rows])
    yaw_rad[:, 0] = rotation_yaw(frames["ego_rotation"].astype(np.float64))
    velocity_mps = index.scatter(agents["velocity"][rows])
    velocity_mps[:, 0] = finite_difference_velocity(xy_m[:, :1], valid[:, :1], timestamps_ns)[:, 0]
    object_class = np.concatenate([[int(ObjectClass.CAR)], index.majority(row_class[rows], len(ObjectClass))[1:]])
    host_id = RECORDING_VEHICLE_ID if RECORDING_VEHICLE_ID not in set(tracks.tolist()) else int(tracks.max()) + 1
    object_ids = np.concatenate([[host_id], tracks[order]]).astype(np.int64)

    progress("choosing virtual IVs", 0.85)
    scenario = Scenario(
        name=f"l5kit:{group_path.name}/{scene_index}",
        timestamps_ns=timestamps_ns,
        object_ids=object_ids,
        object_class=object_class.astype(np.int64),
        size_m=np.ascontiguousarray(size_m),
        position_m=np.ascontiguousarray(position_m),
        yaw_rad=yaw_rad,
        velocity_mps=velocity_mps,
        valid=valid,
        iv_ids=(host_id,),
    )
    return with_virtual_ivs(scenario, host_id, selection)


def _open_group(path: Path) -> Any:
    try:
        import zarr
    except ImportError as error:  # a declared dependency; say what to install if it went missing
        raise RawDataError(f"reading {path} needs the zarr package (zarr<3): {error}") from error
    try:
        return zarr.open_group(str(path), mode="r")
    except Exception as error:  # zarr raises assorted types for a broken store
        raise RawDataError(f"{path} is not a readable zarr v2 group: {error}") from error


def _structured(group: Any, name: str, fields: tuple[str, ...], path: Path) -> Any:
    """The structured zarr array `name` of the group, after checking it has `fields`."""
    if name not in group:
        raise RawDataError(f"{path} lacks the array {name!r}; it has: {', '.join(sorted(group.keys())) or 'nothing'}")
    array = group[name]
    names = array.dtype.names or ()
    require_columns(names, fields, f"{path}/{name}")
    return array


def _label_classes(group: Any, agents: Any, path: Path) -> NDArrayInt:
    """(L,) ObjectClass value of every label, -1 for labels that are dropped."""
    labels = group.attrs.get("labels")
    if not isinstance(labels, list) or not all(isinstance(label, str) for label in labels):
        raise RawDataError(f"{path}: the group attribute 'labels' (names of label_probabilities) is missing or not a list of names")
    width = agents.dtype["label_probabilities"].shape
    if width != (len(labels),):
        raise RawDataError(
            f"{path}/agents: label_probabilities has shape {width} per agent but the 'labels' attribute names {len(labels)} labels"
        )
    unknown = sorted(set(labels) - set(LABEL_CLASSES) - IGNORED_LABELS)
    if unknown:
        raise RawDataError(f"{path}: the 'labels' attribute has unknown l5kit labels {unknown}")
    return np.array([int(LABEL_CLASSES[label]) if label in LABEL_CLASSES else -1 for label in labels], dtype=np.int64)
