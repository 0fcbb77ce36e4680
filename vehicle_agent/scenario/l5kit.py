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

These tracks are no ground truth in the annotated sense: their box centres jitter by ~0.1-0.2 m
per frame and jump (~0.5 m RMS along the box's length axis) whenever the perceived box length
changes, more so far from the host. l5kit itself therefore picks prediction targets only among
agent states that pass its `select_agents` filters (`AgentSelection`): by default (`agents=near`)
rows 50 m or more from the host are dropped, as there; `agents=stretches` also cuts a track
into separate objects (fresh ids after its first stretch) wherever l5kit's agents mask cuts
it (a missing frame, a >= 30 degree heading change or a >= 1.1 footprint-area ratio between
consecutive rows), at the cost of many short objects (coasting tracks of an ended stretch count
as false positives); `agents=all` keeps every labelled row. The virtual IVs are chosen on the
whole tracks first and stay whole: an IV is a sensor, never a scored target.
"""

from __future__ import annotations

import dataclasses
import math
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
from vehicle_agent.scenario.tracks import RowIndex, appearance_rank, finite_difference_velocity, rotation_yaw, white_noise_std_m
from vehicle_agent.scenario.virtual_ivs import DEFAULT_SELECTION, IvSelection, choose_virtual_ivs
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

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


@dataclasses.dataclass(frozen=True)
class AgentSelection:
    """l5kit's own filters of agent states (its `select_agents` script, which writes the
    `agents_mask` that its AgentDataset picks prediction targets from), with its default thresholds.

    Always: a row `max_host_distance_m` or farther from the host is dropped (the host's perception
    is no ground truth out there). With `split_stretches`, a track is also cut into separate
    objects where l5kit's agents mask cuts it: a missing frame, a heading change of at least
    `max_yaw_change_rad` or a footprint-area ratio (larger / smaller) of at least
    `max_area_ratio` between consecutive rows, or a footprint under `min_area_m2`.
    """

    max_host_distance_m: float = 50.0
    split_stretches: bool = False
    max_yaw_change_rad: float = math.radians(30.0)
    max_area_ratio: float = 1.1
    min_area_m2: float = 0.01  # l5kit: "clearly errors"

    def __post_init__(self) -> None:
        for name in ("max_host_distance_m", "max_yaw_change_rad", "min_area_m2"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"AgentSelection.{name} must be positive, got {getattr(self, name)}")
        if not self.max_area_ratio > 1.0:
            raise ValueError(f"AgentSelection.max_area_ratio must exceed 1, got {self.max_area_ratio}")

    def stretches(
        self,
        frame: NDArrayInt,
        track_id: NDArrayInt,
        centroid_m: NDArrayFloat,
        host_xy_m: NDArrayFloat,
        yaw_rad: NDArrayFloat,
        extent_m: NDArrayFloat,
    ) -> tuple[NDArrayBool, NDArrayInt]:
        """(R,) rows kept and (R,) number of each row's stretch within its track (0, 1, ...; 0 where
        dropped, and everywhere without `split_stretches`)."""
        keep = np.linalg.norm(centroid_m - host_xy_m, axis=1) < self.max_host_distance_m
        stretch = np.zeros(frame.size, dtype=np.int64)
        kept = np.flatnonzero(keep)
        if not self.split_stretches or kept.size == 0:
            return keep, stretch
        kept = kept[np.lexsort((frame[kept], track_id[kept]))]
        area_m2 = extent_m[kept, 0].astype(np.float64) * extent_m[kept, 1]
        smaller, larger = np.minimum(area_m2[1:], area_m2[:-1]), np.maximum(area_m2[1:], area_m2[:-1])
        turn_rad = np.abs(np.angle(np.exp(1j * (yaw_rad[kept][1:].astype(np.float64) - yaw_rad[kept][:-1]))))
        same_track = track_id[kept][1:] == track_id[kept][:-1]
        continues = (
            same_track
            & (np.diff(frame[kept]) == 1)
            & (turn_rad < self.max_yaw_change_rad)
            & (smaller >= self.min_area_m2)
            & (larger < self.max_area_ratio * smaller)
        )
        count = np.cumsum(np.concatenate([[True], ~continues]))  # stretches so far, over all tracks
        track_first = np.maximum.accumulate(np.where(np.concatenate([[True], ~same_track]), count, 0))
        stretch[kept] = count - track_first
        return keep, stretch


# Spec option `agents=`: l5kit's distance filter (the default), also its stretches, or every state.
AGENT_SELECTIONS: dict[str, AgentSelection | None] = {
    "near": AgentSelection(),
    "stretches": AgentSelection(split_stretches=True),
    "all": None,
}
DEFAULT_AGENT_SELECTION = AGENT_SELECTIONS["near"]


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
    agent_selection: AgentSelection | None = DEFAULT_AGENT_SELECTION,
) -> Scenario:
    """Convert one scene of an l5kit zarr dataset into a `Scenario` named "l5kit:<zarr name>/<scene>".

    Args:
        path: the zarr group directory, or a directory holding exactly one `*.zarr` group.
        scene_index: which scene of the group to convert.
        selection: how many IVs (the host vehicle plus nearby vehicles) to make.
        label_threshold: minimum label probability for a row to count as its argmax class.
        progress: called with each stage and the fraction done.
        agent_selection: l5kit's filters of agent states (`AgentSelection`), or None to keep
            every labelled row; the IVs' own tracks are exempt.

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
    row_class = label_class[probabilities.argmax(axis=1)]
    rows = np.flatnonzero((probabilities.max(axis=1) >= label_threshold) & (row_class >= 0))
    track_id = agents["track_id"][rows].astype(np.int64)
    tracks, track_of_row = np.unique(track_id, return_inverse=True)
    host_id = RECORDING_VEHICLE_ID if RECORDING_VEHICLE_ID not in set(tracks.tolist()) else int(tracks.max()) + 1
    name = f"l5kit:{group_path.name}/{scene_index}"
    build = _TrackBuilder(name, frames, timestamps_ns, agents, frame_of_row, row_class, host_id, first_frame, int(intervals[0, 0]), where)

    progress("building tracks", 0.6)
    whole = build(rows, track_of_row, tracks)
    progress("choosing virtual IVs", 0.75)
    iv_ids = choose_virtual_ivs(whole, host_id, selection)
    if agent_selection is None:
        return _with_reference_noise(dataclasses.replace(whole, iv_ids=iv_ids), host_id)

    progress("selecting agent states", 0.85)
    is_iv = np.isin(track_id, np.array(iv_ids, dtype=np.int64))
    frame = frame_of_row[rows]
    keep, stretch = agent_selection.stretches(
        frame, track_id, agents["centroid"][rows], frames["ego_translation"][frame, :2], agents["yaw"][rows], agents["extent"][rows]
    )
    # An IV is a sensor, never a scored target: its recorded track stays whole.
    keep |= is_iv
    stretch = np.where(is_iv, 0, stretch)
    rows, track_id, stretch = rows[keep], track_id[keep], stretch[keep]
    pieces, piece_of_row = np.unique(np.column_stack([track_id, stretch]), axis=0, return_inverse=True)
    piece_of_row = piece_of_row.reshape(-1)
    # A track's first stretch keeps its id; later stretches get fresh ids above every track id and the host's.
    later = pieces[:, 1] > 0
    piece_ids = pieces[:, 0].copy()
    piece_ids[later] = max(int(tracks.max(initial=0)), host_id) + 1 + np.arange(np.count_nonzero(later))
    return _with_reference_noise(dataclasses.replace(build(rows, piece_of_row, piece_ids), iv_ids=iv_ids), host_id)


def _with_reference_noise(scenario: Scenario, host_id: int) -> Scenario:
    """The scenario stating how noisy its agents' centroids are: L5's agents are the host's own
    perception tracks, whose centres jitter from frame to frame (the host's pose is its
    localisation, smooth, and left out of the estimate)."""
    tracked = scenario.object_ids != host_id
    noise_m = white_noise_std_m(scenario.xy[:, tracked], scenario.valid[:, tracked], scenario.timestamps_ns)
    return dataclasses.replace(scenario, reference_noise_m=round(noise_m, 4))


@dataclasses.dataclass(frozen=True)
class _TrackBuilder:
    """Builds the scenario of a set of agent rows grouped into objects (host first, then by appearance)."""

    name: str
    frames: Any
    timestamps_ns: NDArrayInt
    agents: Any
    frame_of_row: NDArrayInt
    row_class: NDArrayInt
    host_id: int
    first_frame: int
    first_row: int
    where: str

    def __call__(self, rows: NDArrayInt, object_of_row: NDArrayInt, raw_ids: NDArrayInt) -> Scenario:
        n_frames = self.timestamps_ns.size
        frame = self.frame_of_row[rows]
        order, rank = appearance_rank(frame, object_of_row, raw_ids, n_frames)
        # Column 0 is the host vehicle; agents follow in order of appearance.
        index = RowIndex(frame=frame, obj=rank[object_of_row] + 1, n_frames=n_frames, n_objects=raw_ids.size + 1)
        duplicates = index.duplicates()
        if duplicates.size:
            row = int(rows[duplicates[0]])
            raise RawDataError(
                f"{self.where}: track_id {int(self.agents['track_id'][row])} appears twice in frame "
                f"{self.first_frame + int(self.frame_of_row[row])} (agent row {self.first_row + row})"
            )
        agents = self.agents
        valid = index.valid()
        valid[:, 0] = True
        extent_m = np.maximum(agents["extent"][rows].astype(np.float64), MIN_EXTENT_M)
        size_m = index.median(extent_m)
        size_m[0] = RECORDING_VEHICLE_SIZE_M
        xy_m = index.scatter(agents["centroid"][rows])
        xy_m[:, 0] = self.frames["ego_translation"][:, :2]
        position_m = np.concatenate([xy_m, np.where(valid, 0.5 * size_m[None, :, 2], 0.0)[..., None]], axis=2)
        yaw_rad = index.scatter(agents["yaw"][rows])
        yaw_rad[:, 0] = rotation_yaw(self.frames["ego_rotation"].astype(np.float64))
        velocity_mps = index.scatter(agents["velocity"][rows])
        velocity_mps[:, 0] = finite_difference_velocity(xy_m[:, :1], valid[:, :1], self.timestamps_ns)[:, 0]
        object_class = np.concatenate([[int(ObjectClass.CAR)], index.majority(self.row_class[rows], len(ObjectClass))[1:]])
        return Scenario(
            name=self.name,
            timestamps_ns=self.timestamps_ns,
            object_ids=np.concatenate([[self.host_id], raw_ids[order]]).astype(np.int64),
            object_class=object_class.astype(np.int64),
            size_m=np.ascontiguousarray(size_m),
            position_m=np.ascontiguousarray(position_m),
            yaw_rad=yaw_rad,
            velocity_mps=velocity_mps,
            valid=valid,
            iv_ids=(self.host_id,),
        )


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
