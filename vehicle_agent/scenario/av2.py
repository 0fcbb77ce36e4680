"""Argoverse 2 sensor log -> unified scenario (`av2:<log dir>`).

A log directory holds `annotations.feather` (one human-annotated 3-D cuboid per track per
LiDAR sweep, in the EGO frame of that sweep: x forward, y left, z up) and
`city_SE3_egovehicle.feather` (the ego pose in the city frame, ~170 Hz, with an exact row at
every sweep). The timeline is the sweeps' own timestamps (10 Hz with sub-millisecond jitter,
kept as recorded). Each cuboid is moved into the city frame with the ego pose at its sweep.
AV2 annotates no velocities, so they come from finite differences of the city positions.

The recording vehicle is not annotated; it becomes object 0 from its poses, with the box of
its platform. AV2 categories map onto `ObjectClass`; static clutter (bollards, cones, signs,
...) and riderless devices are dropped, as they are not agents to forecast. Every recorded
vehicle is an IV candidate except towed trailers (see virtual_ivs.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vehicle_agent.scenario.arrow_tables import checked_table, numbers, strings
from vehicle_agent.scenario.conversion import (
    FORD_FUSION_HYBRID_SIZE_M,
    ProgressFn,
    RawDataError,
    require_dir,
    require_file,
    require_positive,
    silent,
)
from vehicle_agent.scenario.model import ObjectClass, Scenario
from vehicle_agent.scenario.tracks import RowIndex, appearance_rank, finite_difference_velocity, rotation_yaw
from vehicle_agent.scenario.virtual_ivs import DEFAULT_SELECTION, IvSelection, with_virtual_ivs
from vehicle_agent.typing import NDArrayFloat

if TYPE_CHECKING:
    import pyarrow as pa

ANNOTATIONS_FILE = "annotations.feather"
POSES_FILE = "city_SE3_egovehicle.feather"
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
ANNOTATION_COLUMNS = (
    "timestamp_ns",
    "track_uuid",
    "category",
    "length_m",
    "width_m",
    "height_m",
    "qw",
    "qx",
    "qy",
    "qz",
    "tx_m",
    "ty_m",
    "tz_m",
)

RECORDING_VEHICLE_ID = 0
# Argo's fleet is Ford Fusion Hybrids.
RECORDING_VEHICLE_SIZE_M = FORD_FUSION_HYBRID_SIZE_M
# The egovehicle frame's origin is the centre of the rear axle; the box centre lies about half
# the length minus the rear overhang (~1.0 m) ahead of it.
RECORDING_VEHICLE_CENTER_AHEAD_OF_ORIGIN_M = 1.4

CATEGORY_CLASSES: dict[str, ObjectClass] = {
    "REGULAR_VEHICLE": ObjectClass.CAR,
    "LARGE_VEHICLE": ObjectClass.TRUCK,  # RVs, fire trucks, large utility vehicles
    "BOX_TRUCK": ObjectClass.TRUCK,
    "TRUCK": ObjectClass.TRUCK,
    "TRUCK_CAB": ObjectClass.TRUCK,
    "VEHICULAR_TRAILER": ObjectClass.TRUCK,  # towed: an occluder and a target, never an IV
    "BUS": ObjectClass.BUS,
    "SCHOOL_BUS": ObjectClass.BUS,
    "ARTICULATED_BUS": ObjectClass.BUS,
    "RAILED_VEHICLE": ObjectClass.BUS,  # trams and trains: long, tall, on a fixed path
    "BICYCLE": ObjectClass.CYCLIST,
    "BICYCLIST": ObjectClass.CYCLIST,
    "MOTORCYCLE": ObjectClass.CYCLIST,
    "MOTORCYCLIST": ObjectClass.CYCLIST,
    "WHEELED_RIDER": ObjectClass.CYCLIST,
    "PEDESTRIAN": ObjectClass.PEDESTRIAN,
    "OFFICIAL_SIGNALER": ObjectClass.PEDESTRIAN,
    "STROLLER": ObjectClass.PEDESTRIAN,  # pushed by a walking person
    "WHEELCHAIR": ObjectClass.PEDESTRIAN,
}
IGNORED_CATEGORIES = frozenset(
    {
        "BOLLARD",
        "CONSTRUCTION_BARREL",
        "CONSTRUCTION_CONE",
        "SIGN",
        "STOP_SIGN",
        "MESSAGE_BOARD_TRAILER",
        "MOBILE_PEDESTRIAN_CROSSING_SIGN",
        "TRAFFIC_LIGHT_TRAILER",
        "WHEELED_DEVICE",  # a skateboard or scooter without its rider (the rider is annotated)
        "ANIMAL",
        "DOG",
    }
)
NOT_DRIVEN_CATEGORIES = frozenset({"VEHICULAR_TRAILER"})


def load_av2_sensor_log(log_dir: Path, selection: IvSelection = DEFAULT_SELECTION, progress: ProgressFn = silent) -> Scenario:
    """Convert one AV2 sensor log directory into a `Scenario` named "av2:<log id>".

    Args:
        log_dir: the log's directory (holding annotations.feather and city_SE3_egovehicle.feather).
        selection: how many IVs (the recording vehicle plus nearby vehicles) to make.
        progress: called with each stage and the fraction done.

    Raises:
        FileNotFoundError: the directory or one of the two files is missing.
        RawDataError: a file is unreadable, lacks a column, is empty or holds bad values.
    """
    log_dir = require_dir(Path(log_dir), "Argoverse 2 log directory")
    annotations_path = require_file(log_dir / ANNOTATIONS_FILE, "Argoverse 2 annotations file")
    poses_path = require_file(log_dir / POSES_FILE, "Argoverse 2 ego pose file")

    progress(f"reading {POSES_FILE}", 0.0)
    poses = _read_feather(poses_path, POSE_COLUMNS)
    progress(f"reading {ANNOTATIONS_FILE}", 0.1)
    table = _read_feather(annotations_path, ANNOTATION_COLUMNS)
    categories = strings(table, "category", annotations_path)
    unknown = sorted(set(np.unique(categories).tolist()) - set(CATEGORY_CLASSES) - IGNORED_CATEGORIES)
    if unknown:
        raise RawDataError(f"{annotations_path}: column category has unknown Argoverse 2 categories {unknown}")
    keep = np.isin(categories, list(CATEGORY_CLASSES))

    progress("indexing sweeps and tracks", 0.35)
    sweep_ns = numbers(table, "timestamp_ns", annotations_path, np.int64)
    timestamps_ns = np.unique(sweep_ns)  # every sweep, even one whose objects are all dropped
    if timestamps_ns.size < 2:
        raise RawDataError(f"{annotations_path}: needs annotations at two or more sweeps (timestamp_ns), found {timestamps_ns.size}")
    pose_ns = numbers(poses, "timestamp_ns", poses_path, np.int64)
    pose_rows = _exact_rows(pose_ns, timestamps_ns, poses_path)
    ego_rotation = _rotation_matrices(
        np.stack([numbers(poses, c, poses_path)[pose_rows] for c in ("qw", "qx", "qy", "qz")], axis=1), poses_path
    )  # (T, 3, 3)
    ego_translation_m = np.stack([numbers(poses, c, poses_path)[pose_rows] for c in ("tx_m", "ty_m", "tz_m")], axis=1)  # (T, 3)

    rows = np.flatnonzero(keep)
    uuids = strings(table, "track_uuid", annotations_path)[rows]
    track_keys, track_of_row = np.unique(uuids, return_inverse=True)
    frame_of_row = np.searchsorted(timestamps_ns, sweep_ns[rows])
    _, rank = appearance_rank(frame_of_row, track_of_row, track_keys, timestamps_ns.size)
    # Column 0 of the grid is the recording vehicle; tracks follow in order of appearance.
    index = RowIndex(frame=frame_of_row, obj=rank[track_of_row] + 1, n_frames=timestamps_ns.size, n_objects=track_keys.size + 1)
    duplicates = index.duplicates()
    if duplicates.size:
        first = rows[duplicates[0]]
        raise RawDataError(
            f"{annotations_path}: track_uuid {uuids[duplicates[0]]} has two cuboids at timestamp_ns {sweep_ns[first]} (row {first})"
        )

    progress("moving cuboids into the city frame", 0.5)
    size_m = np.stack([numbers(table, c, annotations_path)[rows] for c in ("length_m", "width_m", "height_m")], axis=1)
    require_positive(size_m, "length_m/width_m/height_m", str(annotations_path))
    local_rotation = _rotation_matrices(
        np.stack([numbers(table, c, annotations_path)[rows] for c in ("qw", "qx", "qy", "qz")], axis=1), annotations_path
    )
    local_center_m = np.stack([numbers(table, c, annotations_path)[rows] for c in ("tx_m", "ty_m", "tz_m")], axis=1)
    city_center_m = np.einsum("rij,rj->ri", ego_rotation[frame_of_row], local_center_m) + ego_translation_m[frame_of_row]
    city_yaw_rad = rotation_yaw(np.einsum("rij,rjk->rik", ego_rotation[frame_of_row], local_rotation))

    ego_offset_m = np.array([RECORDING_VEHICLE_CENTER_AHEAD_OF_ORIGIN_M, 0.0, 0.5 * RECORDING_VEHICLE_SIZE_M[2]])
    ego_center_m = np.einsum("tij,j->ti", ego_rotation, ego_offset_m) + ego_translation_m
    position_m = index.scatter(city_center_m)
    position_m[:, 0] = ego_center_m
    yaw_rad = index.scatter(city_yaw_rad)
    yaw_rad[:, 0] = rotation_yaw(ego_rotation)
    valid = index.valid()
    valid[:, 0] = True

    progress("deriving velocities", 0.7)
    velocity_mps = finite_difference_velocity(position_m[..., :2], valid, timestamps_ns)
    names, category_of_row = np.unique(categories[rows], return_inverse=True)
    # One category per track: the most frequent of its rows (AV2 keeps it constant anyway).
    track_category = names[index.majority(category_of_row, max(names.size, 1))[1:]]
    name_class = np.array([int(CATEGORY_CLASSES[name]) for name in names.tolist()], dtype=np.int64)
    object_class = np.concatenate([[int(ObjectClass.CAR)], name_class[np.searchsorted(names, track_category)]])
    object_size_m = np.concatenate([np.array([RECORDING_VEHICLE_SIZE_M]), index.median(size_m)[1:]])

    progress("choosing virtual IVs", 0.85)
    scenario = Scenario(
        name=f"av2:{log_dir.resolve().name}",
        timestamps_ns=timestamps_ns.astype(np.int64),
        object_ids=np.arange(index.n_objects, dtype=np.int64),  # 0 = recording vehicle
        object_class=object_class.astype(np.int64),
        size_m=np.ascontiguousarray(object_size_m, dtype=np.float64),
        position_m=position_m,
        yaw_rad=np.where(valid, yaw_rad, 0.0),
        velocity_mps=velocity_mps,
        valid=valid,
        iv_ids=(RECORDING_VEHICLE_ID,),
    )
    eligible = np.concatenate([[True], ~np.isin(track_category, list(NOT_DRIVEN_CATEGORIES))])
    return with_virtual_ivs(scenario, RECORDING_VEHICLE_ID, selection, eligible)


def _read_feather(path: Path, columns: tuple[str, ...]) -> pa.Table:
    import pyarrow as pa
    from pyarrow import feather

    try:
        table = feather.read_table(path, memory_map=False)
    except (pa.ArrowException, OSError) as error:
        raise RawDataError(f"{path} is not a readable Feather (Arrow IPC) file: {error}") from error
    return checked_table(table, columns, path)


def _exact_rows(pose_ns: np.ndarray, wanted_ns: np.ndarray, path: Path) -> np.ndarray:
    """Row of `pose_ns` equal to each of `wanted_ns` (AV2 guarantees an exact pose per sweep)."""
    order = np.argsort(pose_ns, kind="stable")
    at = np.clip(np.searchsorted(pose_ns[order], wanted_ns), 0, pose_ns.size - 1)
    rows = order[at]
    missing = pose_ns[rows] != wanted_ns
    if np.any(missing):
        raise RawDataError(
            f"{path}: no ego pose at timestamp_ns {int(wanted_ns[missing][0])} ({int(missing.sum())} sweep(s) without an exact pose row)"
        )
    return rows


def _rotation_matrices(q: NDArrayFloat, path: Path) -> NDArrayFloat:
    """(R, 3, 3) rotations of (R, 4) quaternions qw, qx, qy, qz (normalized first; zero ones are rejected)."""
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(norm < 1e-9):
        raise RawDataError(f"{path}: quaternion columns qw, qx, qy, qz are all zero in {int(np.sum(norm < 1e-9))} row(s)")
    w, x, y, z = (q / norm).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1),
        ],
        axis=1,
    )
