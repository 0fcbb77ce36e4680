"""Tiny raw datasets written by the tests in each dataset's own format, and the real excerpts' location.

Every builder derives the raw rows from a known city-frame truth, so the tests can check that
an adapter recovers it. The real excerpts live in ../shared/datasets beside the repository and
are never copied into it; tests on them skip when the folder is absent.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[4]
REAL_DATASETS = REPO_ROOT / ".." / "shared" / "datasets"
REAL_AV2_LOG = REAL_DATASETS / "av2" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
REAL_L5KIT = REAL_DATASETS / "lyft_l5kit_single_scene"
REAL_ETH_UCY = REAL_DATASETS / "eth_ucy"


def real(path: Path) -> Path:
    """`path` inside the real excerpts, or skip the test saying why."""
    if not path.exists():
        pytest.skip(f"real dataset excerpt {path.resolve()} is not on this machine")
    return path


# --- Argoverse 2 sensor log ---------------------------------------------------------------------

AV2_T0_NS = 315_966_253_660_357_000
# Sweep times jitter around 10 Hz, as in real logs.
AV2_JITTER_NS = np.array([0, 196_000, -467_000, 197_000, -474_000, 196_000, 0, -300_000, 200_000, 0, 150_000, -150_000])
AV2_EGO_START_M = np.array([100.0, 200.0, 10.0])
AV2_EGO_SPEED_MPS = 5.0  # along city +y (yaw +90 degrees)
AV2_EGO_YAW_RAD = 0.5 * math.pi

# City-frame truth of the annotated tracks: uuid -> (category, size, xy at t=0, velocity, yaw, first frame)
AV2_TRACKS: dict[str, tuple[str, tuple[float, float, float], tuple[float, float], tuple[float, float], float, int]] = {
    "c0000000-parked": ("REGULAR_VEHICLE", (4.5, 1.9, 1.6), (105.0, 230.0), (0.0, 0.0), 0.0, 0),
    "c1111111-mover": ("REGULAR_VEHICLE", (4.6, 1.8, 1.5), (96.5, 185.0), (0.0, 8.0), 0.5 * math.pi, 0),
    "p2222222-walker": ("PEDESTRIAN", (0.6, 0.6, 1.7), (110.0, 205.0), (1.2, 0.0), 0.0, 2),
    "b3333333-bollard": ("BOLLARD", (0.3, 0.3, 0.9), (103.0, 210.0), (0.0, 0.0), 0.0, 0),
    "t4444444-trailer": ("VEHICULAR_TRAILER", (8.0, 2.5, 3.0), (92.0, 215.0), (0.0, 0.0), 0.5 * math.pi, 0),
    "f5555555-far": ("REGULAR_VEHICLE", (4.4, 1.8, 1.5), (400.0, 500.0), (0.0, 0.0), 0.0, 0),
}


def av2_sweep_times_ns(n_frames: int = 12) -> np.ndarray:
    return AV2_T0_NS + np.arange(n_frames, dtype=np.int64) * 100_000_000 + AV2_JITTER_NS[:n_frames]


def av2_ego_pose(times_ns: np.ndarray) -> tuple[np.ndarray, float]:
    """(K, 3) ego origin (rear axle) in the city at `times_ns`, and its constant yaw."""
    t_s = (times_ns - AV2_T0_NS) / 1e9
    return AV2_EGO_START_M + np.outer(t_s, [0.0, AV2_EGO_SPEED_MPS, 0.0]), AV2_EGO_YAW_RAD


def av2_tables(n_frames: int = 12) -> tuple[dict[str, list | np.ndarray], dict[str, list | np.ndarray]]:
    """(annotations columns, city_SE3_egovehicle columns) of a small log built from AV2_TRACKS."""
    sweeps_ns = av2_sweep_times_ns(n_frames)
    # Poses at ~40 Hz around the sweeps plus an exact row at every sweep, as the real files have.
    extra_ns = np.arange(sweeps_ns[0] - 50_000_000, sweeps_ns[-1] + 50_000_000, 25_000_000)
    pose_ns = np.unique(np.concatenate([sweeps_ns, extra_ns]))
    pose_xyz, yaw = av2_ego_pose(pose_ns)
    poses = {
        "timestamp_ns": pose_ns,
        "qw": np.full(pose_ns.size, math.cos(0.5 * yaw)),
        "qx": np.zeros(pose_ns.size),
        "qy": np.zeros(pose_ns.size),
        "qz": np.full(pose_ns.size, math.sin(0.5 * yaw)),
        "tx_m": pose_xyz[:, 0],
        "ty_m": pose_xyz[:, 1],
        "tz_m": pose_xyz[:, 2],
    }
    ego_xyz, ego_yaw = av2_ego_pose(sweeps_ns)
    columns: dict[str, list] = {
        name: []
        for name in (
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
            "num_interior_pts",
        )
    }
    cos_e, sin_e = math.cos(ego_yaw), math.sin(ego_yaw)
    for uuid, (category, size, xy0, velocity, yaw_city, first) in AV2_TRACKS.items():
        for frame in range(first, n_frames):
            t_s = (sweeps_ns[frame] - AV2_T0_NS) / 1e9
            city = np.array([xy0[0] + velocity[0] * t_s, xy0[1] + velocity[1] * t_s, 10.0 + 0.5 * size[2]])
            rel = city - ego_xyz[frame]
            local = (cos_e * rel[0] + sin_e * rel[1], -sin_e * rel[0] + cos_e * rel[1], rel[2])  # R_e^T (p - t)
            local_yaw = yaw_city - ego_yaw
            for name, value in zip(
                columns,
                (sweeps_ns[frame], uuid, category, *size, math.cos(0.5 * local_yaw), 0.0, 0.0, math.sin(0.5 * local_yaw), *local, 50),
                strict=True,
            ):
                columns[name].append(value)
    return columns, poses


def write_feather(path: Path, columns: dict[str, list | np.ndarray]) -> Path:
    import pyarrow as pa
    from pyarrow import feather

    path.parent.mkdir(parents=True, exist_ok=True)
    feather.write_feather(pa.table({name: pa.array(values) for name, values in columns.items()}), path)
    return path


def write_av2_log(log_dir: Path, n_frames: int = 12) -> Path:
    annotations, poses = av2_tables(n_frames)
    write_feather(log_dir / "annotations.feather", annotations)
    write_feather(log_dir / "city_SE3_egovehicle.feather", poses)
    return log_dir


# --- Lyft L5 zarr ------------------------------------------------------------------------------

L5_LABELS = [
    "PERCEPTION_LABEL_NOT_SET", "PERCEPTION_LABEL_UNKNOWN", "PERCEPTION_LABEL_DONTCARE", "PERCEPTION_LABEL_CAR",
    "PERCEPTION_LABEL_VAN", "PERCEPTION_LABEL_TRAM", "PERCEPTION_LABEL_BUS", "PERCEPTION_LABEL_TRUCK",
    "PERCEPTION_LABEL_EMERGENCY_VEHICLE", "PERCEPTION_LABEL_OTHER_VEHICLE", "PERCEPTION_LABEL_BICYCLE",
    "PERCEPTION_LABEL_MOTORCYCLE", "PERCEPTION_LABEL_CYCLIST", "PERCEPTION_LABEL_MOTORCYCLIST",
    "PERCEPTION_LABEL_PEDESTRIAN", "PERCEPTION_LABEL_ANIMAL", "AVRESEARCH_LABEL_DONTCARE",
]  # fmt: skip
L5_SCENE_DTYPE = np.dtype([("frame_index_interval", "<i8", (2,)), ("host", "<U16"), ("start_time", "<i8"), ("end_time", "<i8")])
L5_FRAME_DTYPE = np.dtype(
    [
        ("timestamp", "<i8"),
        ("agent_index_interval", "<i8", (2,)),
        ("traffic_light_faces_index_interval", "<i8", (2,)),
        ("ego_translation", "<f8", (3,)),
        ("ego_rotation", "<f8", (3, 3)),
    ]
)
L5_AGENT_DTYPE = np.dtype(
    [
        ("centroid", "<f8", (2,)),
        ("extent", "<f4", (3,)),
        ("yaw", "<f4"),
        ("velocity", "<f4", (2,)),
        ("track_id", "<u8"),
        ("label_probabilities", "<f4", (17,)),
    ]
)
L5_T0_NS = 1_571_846_881_502_692_276
L5_EGO_START_M = np.array([-664.0, 1069.0, 271.5])
L5_EGO_VELOCITY_MPS = np.array([-8.0, 9.0])
L5_EGO_YAW_RAD = math.atan2(9.0, -8.0)

# track id -> (label index, probability of that label, xy at t=0, velocity, yaw, extent, frames)
L5_TRACKS: dict[int, tuple[int, float, tuple[float, float], tuple[float, float], float, tuple[float, float, float], range]] = {
    1: (3, 0.95, (-655.0, 1059.0), (-8.0, 9.0), L5_EGO_YAW_RAD, (4.7, 1.9, 1.7), range(10)),  # a car following the host
    2: (14, 0.9, (-670.0, 1080.0), (1.0, 0.5), 0.46, (0.6, 0.6, 1.7), range(10)),  # a pedestrian
    3: (1, 1.0, (-650.0, 1075.0), (0.0, 0.0), 0.0, (1.0, 1.0, 1.0), range(10)),  # UNKNOWN label: dropped
    4: (3, 0.4, (-660.0, 1050.0), (0.0, 0.0), 0.0, (4.5, 1.8, 1.5), range(10)),  # low-confidence car: dropped
    5: (6, 0.8, (-640.0, 1040.0), (0.0, 0.0), 1.0, (12.0, 2.6, 3.2), range(3, 10)),  # a parked bus seen from frame 3
}


def l5_arrays(n_frames: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(scenes, frames, agents) structured arrays of one scene built from L5_TRACKS."""
    times_ns = L5_T0_NS + np.arange(n_frames, dtype=np.int64) * 100_000_000
    t_s = (times_ns - L5_T0_NS) / 1e9
    frames = np.zeros(n_frames, dtype=L5_FRAME_DTYPE)
    frames["timestamp"] = times_ns
    frames["ego_translation"][:, :2] = L5_EGO_START_M[:2] + np.outer(t_s, L5_EGO_VELOCITY_MPS)
    frames["ego_translation"][:, 2] = L5_EGO_START_M[2]
    c, s = math.cos(L5_EGO_YAW_RAD), math.sin(L5_EGO_YAW_RAD)
    frames["ego_rotation"] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    rows = []
    for frame in range(n_frames):
        start = len(rows)
        for track_id, (label, probability, xy0, velocity, yaw, extent, frames_seen) in L5_TRACKS.items():
            if frame not in frames_seen:
                continue
            row = np.zeros((), dtype=L5_AGENT_DTYPE)
            row["centroid"] = (xy0[0] + velocity[0] * t_s[frame], xy0[1] + velocity[1] * t_s[frame])
            row["extent"], row["yaw"], row["velocity"], row["track_id"] = extent, yaw, velocity, track_id
            probabilities = np.full(len(L5_LABELS), (1.0 - probability) / (len(L5_LABELS) - 1), dtype=np.float32)
            probabilities[label] = probability
            row["label_probabilities"] = probabilities
            rows.append(row)
        frames["agent_index_interval"][frame] = (start, len(rows))
    scenes = np.zeros(1, dtype=L5_SCENE_DTYPE)
    scenes[0] = ((0, n_frames), "host-a101", times_ns[0], times_ns[-1])
    return scenes, frames, np.array(rows, dtype=L5_AGENT_DTYPE)


def write_l5kit_zarr(path: Path, arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None, labels: list[str] | None = None) -> Path:
    """A zarr v2 group at `path` (e.g. tmp/scene.zarr) with scenes, frames, agents and the labels attribute."""
    import zarr

    scenes, frames, agents = arrays if arrays is not None else l5_arrays()
    group = zarr.open_group(str(path), mode="w")
    for name, array in (("scenes", scenes), ("frames", frames), ("agents", agents)):
        group.array(name, array, chunks=(max(array.shape[0], 1),))
    group.attrs["labels"] = L5_LABELS if labels is None else labels
    group.attrs["format_version"] = 2
    return path


# --- ETH/UCY -----------------------------------------------------------------------------------


def write_eth_ucy(path: Path, rows: list[tuple[float, float, float, float]] | None = None) -> Path:
    """A `frame_id ped_id x y` tab-separated file; by default two walkers and a frame gap."""
    if rows is None:
        rows = [
            (0, 1, 0.0, 0.0), (10, 1, 0.5, 0.0), (20, 1, 1.0, 0.0), (30, 1, 1.5, 0.0),
            (10, 2, 5.0, 5.0), (20, 2, 5.0, 5.4), (30, 2, 5.0, 5.8), (40, 2, 5.0, 6.2),
            (60, 2, 5.0, 7.0), (70, 2, 5.0, 7.4),  # nobody annotated at frame 50
        ]  # fmt: skip
    path.write_text("".join(f"{f:g}\t{p:g}\t{x:.2f}\t{y:.2f}\n" for f, p, x, y in rows))
    return path
