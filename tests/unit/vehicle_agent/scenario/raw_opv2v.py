"""Tiny OPV2V (V2XSet-like, with a roadside unit) and V2V4Real scenarios written in their raw yaml layout.

Both writers start from a known truth in the adapter's right-handed world frame, derive every
raw field from it (OPV2V: mirrored into CARLA's left-handed frame, km/h, degrees, half extents;
V2V4Real: each CAV's labels in its own LiDAR frame) and return that truth, so the tests can
check that the adapters recover it.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import yaml

from vehicle_agent.scenario.model import ObjectClass
from vehicle_agent.scenario.opv2v import (
    DATASET_EPOCH_NS,
    OPV2V_TICK_S,
    ROADSIDE_ID_BASE,
    ROADSIDE_SIZE_M,
    V2V4REAL_CAV_ID_BASE,
    V2V4REAL_TICK_S,
)

OPV2V_FRAMES = 24
OPV2V_FIRST_STEM = 68  # stems 000068, 000070, ... (every other 20 Hz tick)
OPV2V_SCENARIO = "2021_08_24_21_29_28"
OPV2V_MISSING = (650, 11)  # CAV 650 has no yaml at frame 11
V2V4REAL_FRAMES = 20
V2V4REAL_SCENARIO = "testoutput_CAV_data_2022-03-15-09-54-40_0"
V2V4REAL_MATRIX_FRAMES = (5, 12)  # lidar_pose written as a 4x4 matrix there
V2V4REAL_DISAGREEMENT_M = 0.3  # CAV 1 places car 7 this far ahead (its own x) of where the ego does
CAV_LABEL_OFFSET_M = (-0.5, 0.0, -1.15)  # V2V4Real: box centre from the LiDAR, in the car's axes
OPV2V_CAV_CENTER_M = (0.03, 0.0, 0.75)  # OPV2V: box centre from the actor origin, in the car's axes


@dataclasses.dataclass(frozen=True, eq=False)
class CooperativeFixture:
    """Where a fixture was written (`spec`, `path`) and its truth, columns in `object_ids` order."""

    spec: str
    path: Path
    timestamps_ns: np.ndarray  # (T,)
    object_ids: np.ndarray  # (N,)
    object_class: np.ndarray  # (N,)
    size_m: np.ndarray  # (N, 3) full sizes
    position_m: np.ndarray  # (T, N, 3)
    yaw_rad: np.ndarray  # (T, N)
    velocity_mps: np.ndarray  # (T, N, 2)
    valid: np.ndarray  # (T, N)
    party_ids: np.ndarray  # (V,)
    seen: np.ndarray  # (T, V, N)
    view_position_m: np.ndarray | None = None  # (T, V, N, 3), NaN where not seen


@dataclasses.dataclass(frozen=True)
class _Track:
    object_id: int
    object_class: ObjectClass
    size_m: tuple[float, float, float]
    xy0_m: tuple[float, float]  # at frame 0 (extrapolated for late starters)
    velocity_mps: tuple[float, float]
    yaw_rad: float
    z_m: float  # box centre height


def _truth(tracks: list[_Track], n_frames: int, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t_s = np.arange(n_frames) * dt_s
    xy = np.array([t.xy0_m for t in tracks])[None] + t_s[:, None, None] * np.array([t.velocity_mps for t in tracks])[None]
    z = np.broadcast_to([t.z_m for t in tracks], (n_frames, len(tracks)))
    position = np.concatenate([xy, z[..., None]], axis=-1)
    yaw = np.broadcast_to([t.yaw_rad for t in tracks], (n_frames, len(tracks))).copy()
    velocity = np.broadcast_to(np.array([t.velocity_mps for t in tracks]), (n_frames, len(tracks), 2)).copy()
    return position, yaw, velocity


def _rot2(yaw: float) -> np.ndarray:
    return np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])


def _dump(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=True))


def _lh(xyz: np.ndarray) -> list[float]:
    """A right-handed world point in CARLA's left-handed frame (y mirrored)."""
    return [float(xyz[0]), float(-xyz[1]), float(xyz[2])]


def write_opv2v_fixture(root: Path, roadside: bool = True) -> CooperativeFixture:
    """Write a V2XSet-like OPV2V scenario folder under `root` and return its spec and truth.

    24 frames with stems stepping by 2 from 000068; two CAVs (641 = ego, 650) and, with
    `roadside`, a roadside unit (folder -1). Car 700 and car 701 cross; car 702 is parked where
    only CAV 650 sees it (occluded for the ego); car 703 appears at frame 10. CAV 650 has no
    yaml at frame 11; every CAV folder also holds an `..._additional.yaml` that must be skipped.
    """
    dt_s = 2 * OPV2V_TICK_S
    cavs = [
        _Track(641, ObjectClass.CAR, (4.8, 2.0, 1.5), (0.0, 0.0), (8.0, 0.0), 0.0, OPV2V_CAV_CENTER_M[2]),
        _Track(650, ObjectClass.CAR, (4.6, 1.9, 1.5), (30.0, -30.0), (0.0, 6.0), 0.5 * math.pi, OPV2V_CAV_CENTER_M[2]),
    ]
    cars = [
        _Track(700, ObjectClass.CAR, (4.4, 1.8, 1.5), (20.0, -15.0), (0.0, 7.0), 0.5 * math.pi, 0.75),
        _Track(701, ObjectClass.CAR, (4.2, 1.8, 1.4), (40.0, 5.0), (-7.0, 0.0), math.pi, 0.7),
        _Track(702, ObjectClass.CAR, (4.0, 1.7, 1.6), (15.0, 6.0), (0.0, 0.0), 0.0, 0.8),
        _Track(703, ObjectClass.CAR, (4.5, 1.9, 1.5), (-70.0, 3.0), (5.0, 0.0), 0.0, 0.75),
    ]
    tracks = cavs + cars
    n, frames = len(tracks), np.arange(OPV2V_FRAMES)
    position, yaw, velocity = _truth(tracks, OPV2V_FRAMES, dt_s)
    # The CAVs' boxes: their origin is on the ground, the centre OPV2V_CAV_CENTER_M from it.
    origin = position[:, :2].copy()
    origin[..., 2] = 0.0
    for c, cav in enumerate(cavs):
        position[:, c, :2] += _rot2(cav.yaw_rad) @ np.array(OPV2V_CAV_CENTER_M[:2])
    agents = [641, 650] + ([-1] if roadside else [])
    party_ids = np.array([641, 650] + ([ROADSIDE_ID_BASE + 1] if roadside else []), dtype=np.int64)
    has_yaml = np.ones((OPV2V_FRAMES, len(agents)), dtype=bool)
    has_yaml[OPV2V_MISSING[1], 1] = False
    # Who lists whom: (agent index, track index) -> frames
    lists = np.zeros((OPV2V_FRAMES, len(agents), n), dtype=bool)
    lists[:, 0, 1] = True  # the ego sees CAV 650 ...
    lists[:10, 1, 0] = True  # ... which sees the ego for a while
    lists[:, 0, 2] = True  # 700 by the ego
    lists[:, 1, 3] = True  # 701 by CAV 650
    lists[:, 1, 4] = True  # 702 (parked, occluded for the ego) by CAV 650 only
    lists[10:, 0, 5] = True  # 703 appears at frame 10
    if roadside:
        lists[5:16, 2, 2] = True
        lists[:, 2, 3] = True
    lists &= has_yaml[:, :, None]

    folder = Path(root) / OPV2V_SCENARIO
    stems = OPV2V_FIRST_STEM + 2 * frames
    for a, agent in enumerate(agents):
        for f in frames:
            if not has_yaml[f, a]:
                continue
            vehicles = {}
            for k in np.flatnonzero(lists[f, a]):
                track = tracks[k]
                if k < len(cavs):
                    center = np.append(_rot2(track.yaw_rad) @ np.array(OPV2V_CAV_CENTER_M[:2]), OPV2V_CAV_CENTER_M[2])
                else:
                    center = np.array([0.01, 0.02, track.z_m])  # in world axes (OpenCOOD adds it so)
                vehicles[track.object_id] = {
                    "angle": [0.0, float(-math.degrees(track.yaw_rad)), 0.0],
                    "center": _lh(center),
                    "extent": [0.5 * s for s in track.size_m],
                    "location": _lh(position[f, k] - center),
                    "speed": float(math.hypot(*track.velocity_mps) * 3.6),
                }
            if agent >= 0:
                cav = cavs[a]
                pose = [*_lh(origin[f, a]), 0.0, float(-math.degrees(cav.yaw_rad)), 0.0]
                lidar = [pose[0], pose[1], 1.9, 0.0, pose[4], 0.0]
                data = {
                    "ego_speed": float(math.hypot(*cav.velocity_mps) * 3.6),
                    "lidar_pose": lidar,
                    "true_ego_pos": pose,
                    "predicted_ego_pos": pose,
                    "plan_trajectory": [[pose[0] + 1.0, pose[1], 0.0]],
                    "camera0": {"cords": lidar, "extrinsic": np.eye(4).tolist(), "intrinsic": np.eye(3).tolist()},
                    "vehicles": vehicles,
                }
            else:
                data = {"lidar_pose": [*_lh(np.array([20.0, 10.0, 5.0])), 0.0, -90.0, 0.0], "vehicles": vehicles}
            _dump(folder / str(agent) / f"{stems[f]:06d}.yaml", data)
        (folder / str(agent) / f"{stems[0]:06d}.pcd").write_bytes(b"")
        (folder / str(agent) / f"{stems[0]:06d}_additional.yaml").write_text("not: [valid yaml\n")

    valid = lists.any(axis=1)
    valid[:, : len(cavs)] = has_yaml[:, : len(cavs)]
    seen = lists & valid[:, None, :]
    object_ids = np.array([t.object_id for t in tracks], dtype=np.int64)
    object_class = np.array([int(t.object_class) for t in tracks], dtype=np.int64)
    size = np.array([t.size_m for t in tracks])
    if roadside:
        # The pole: top at the LiDAR (5 m up), still, valid everywhere, heading +90 degrees.
        pole = np.broadcast_to([20.0, 10.0, 5.0 - 0.5 * ROADSIDE_SIZE_M[2]], (OPV2V_FRAMES, 1, 3))
        object_ids = np.append(object_ids, ROADSIDE_ID_BASE + 1)
        object_class = np.append(object_class, int(ObjectClass.CAR))
        size = np.vstack([size, ROADSIDE_SIZE_M])
        position = np.concatenate([position, pole], axis=1)
        yaw = np.concatenate([yaw, np.full((OPV2V_FRAMES, 1), 0.5 * math.pi)], axis=1)
        velocity = np.concatenate([velocity, np.zeros((OPV2V_FRAMES, 1, 2))], axis=1)
        valid = np.concatenate([valid, np.ones((OPV2V_FRAMES, 1), dtype=bool)], axis=1)
        seen = np.concatenate([seen, np.zeros((OPV2V_FRAMES, len(agents), 1), dtype=bool)], axis=2)
    tick_ns = round(OPV2V_TICK_S * 1e9)
    return CooperativeFixture(
        spec=f"opv2v:{folder}",
        path=folder,
        timestamps_ns=DATASET_EPOCH_NS + stems.astype(np.int64) * tick_ns,
        object_ids=object_ids,
        object_class=object_class,
        size_m=size,
        position_m=position,
        yaw_rad=yaw,
        velocity_mps=velocity,
        valid=valid,
        party_ids=party_ids,
        seen=seen,
    )


def _pose6(origin: np.ndarray, yaw: float) -> list[float]:
    return [float(origin[0]), float(origin[1]), float(origin[2]), 0.0, float(math.degrees(yaw)), 0.0]


def _matrix(origin: np.ndarray, yaw: float) -> list[list[float]]:
    m = np.eye(4)
    m[:2, :2] = _rot2(yaw)
    m[:3, 3] = origin
    return m.tolist()


def write_v2v4real_fixture(root: Path) -> CooperativeFixture:
    """Write a V2V4Real scenario folder under `root` and return its spec and truth.

    20 frames at 10 Hz (stems 000000..000019); CAV folders 0 (Tesla, the ego) and 1 (Astuff,
    15 m behind it, both heading 0.3 rad). Each CAV labels the other (id 1 / id 0, ass_id -1).
    Car 7 (ass_id 7, obj_type absent = Car) crosses ahead; CAV 1 places it 0.3 m further ahead
    than the ego (perception disagreement). Truck 9 (ass_id 9) crosses, labelled by the ego
    until frame 9 and by CAV 1 throughout; pedestrian 102 (CAV 1's id 2, ass_id -1) is occluded
    for the ego; car 4 (the ego's id 4, ass_id -1) is parked where only the ego sees it.
    lidar_pose is a 4x4 matrix at frames 5 and 12, a 6-vector elsewhere; labels carry no speed.
    """
    yaw0 = 0.3
    heading = np.array([math.cos(yaw0), math.sin(yaw0)])
    ego_lidar0 = np.array([100.0, 50.0])
    cav_velocity = tuple(10.0 * heading)
    lidar_z = 1.9
    offset_xy = _rot2(yaw0) @ np.array(CAV_LABEL_OFFSET_M[:2])
    astuff0 = tuple(ego_lidar0 - 15 * heading + offset_xy)  # 15 m behind the ego
    label_size = (4.9, 2.0, 1.6)
    centre_z = lidar_z + CAV_LABEL_OFFSET_M[2]
    tracks = [
        _Track(V2V4REAL_CAV_ID_BASE, ObjectClass.CAR, label_size, tuple(ego_lidar0 + offset_xy), cav_velocity, yaw0, centre_z),
        _Track(
            V2V4REAL_CAV_ID_BASE + 1,
            ObjectClass.CAR,
            label_size,
            astuff0,
            cav_velocity,
            yaw0,
            centre_z,
        ),
        _Track(7, ObjectClass.CAR, (4.5, 1.9, 1.5), (125.0, 70.0), (0.0, -6.0), -0.5 * math.pi, 0.75),
        _Track(9, ObjectClass.TRUCK, (8.0, 2.5, 3.2), (140.0, 57.0), (-5.0, 0.0), math.pi, 1.6),
        _Track(102, ObjectClass.PEDESTRIAN, (0.6, 0.6, 1.7), (110.0, 40.0), (1.2, 0.5), math.atan2(0.5, 1.2), 0.85),
        _Track(4, ObjectClass.CAR, (4.3, 1.8, 1.5), (118.0, 62.0), (0.0, 0.0), 0.2, 0.75),
    ]
    n, frames = len(tracks), np.arange(V2V4REAL_FRAMES)
    position, yaw, velocity = _truth(tracks, V2V4REAL_FRAMES, V2V4REAL_TICK_S)
    lidar = position[:, :2, :2] - offset_xy  # (T, 2, 2) the CAVs' LiDAR xy
    # (labeller, track) -> (own id, ass_id, obj_type or None) and frames
    labels = {
        (0, 1): (1, -1, None, frames),
        (1, 0): (0, -1, "Car", frames),
        (0, 2): (3, 7, None, frames),
        (1, 2): (5, 7, "car", frames),
        (0, 3): (6, 9, "Truck", frames[:10]),
        (1, 3): (8, 9, "Truck", frames),
        (1, 4): (2, -1, "Pedestrian", frames),
        (0, 5): (4, -1, "Car", frames),
    }
    seen = np.zeros((V2V4REAL_FRAMES, 2, n), dtype=bool)
    view_position = np.full((V2V4REAL_FRAMES, 2, n, 3), np.nan)
    documents: list[list[dict]] = [[{"vehicles": {}} for _ in frames] for _ in range(2)]
    for (cav, k), (own_id, ass_id, obj_type, at) in labels.items():
        shift = V2V4REAL_DISAGREEMENT_M * heading if (cav, k) == (1, 2) else np.zeros(2)
        for f in at:
            centre_w = position[f, k].copy()
            centre_w[:2] += shift
            local_xy = _rot2(yaw0).T @ (centre_w[:2] - lidar[f, cav])
            center = np.array([0.05, 0.0, 0.0])
            label = {
                "angle": [0.0, float(math.degrees(tracks[k].yaw_rad - yaw0)), 0.0],
                "center": center.tolist(),
                "extent": [0.5 * s for s in tracks[k].size_m],
                "location": (np.array([*local_xy, centre_w[2] - lidar_z]) - center).tolist(),
                "ass_id": ass_id,
            }
            if obj_type is not None:
                label["obj_type"] = obj_type
            documents[cav][f]["vehicles"][own_id] = label
            seen[f, cav, k] = True
            view_position[f, cav, k] = centre_w
    folder = Path(root) / V2V4REAL_SCENARIO
    for cav in range(2):
        for f in frames:
            origin = np.array([*lidar[f, cav], lidar_z])
            pose = _matrix(origin, yaw0) if f in V2V4REAL_MATRIX_FRAMES else _pose6(origin, yaw0)
            _dump(folder / str(cav) / f"{f:06d}.yaml", {"lidar_pose": pose, **documents[cav][f]})
    valid = seen.any(axis=1)
    valid[:, :2] = True
    tick_ns = round(V2V4REAL_TICK_S * 1e9)
    return CooperativeFixture(
        spec=f"v2v4real:{folder}",
        path=folder,
        timestamps_ns=DATASET_EPOCH_NS + frames.astype(np.int64) * tick_ns,
        object_ids=np.array([t.object_id for t in tracks], dtype=np.int64),
        object_class=np.array([int(t.object_class) for t in tracks], dtype=np.int64),
        size_m=np.array([t.size_m for t in tracks]),
        position_m=position,
        yaw_rad=yaw,
        velocity_mps=velocity,
        valid=valid,
        party_ids=np.array([V2V4REAL_CAV_ID_BASE, V2V4REAL_CAV_ID_BASE + 1], dtype=np.int64),
        seen=seen,
        view_position_m=view_position,
    )
