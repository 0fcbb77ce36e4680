"""A tiny DeepAccident scenario written in the raw format from a known world-frame truth.

`write_deepaccident_fixture(root)` writes `<root>/<SCENARIO_TYPE>/<agent>/{label,calib}/<SCENARIO>/`
files for all five agents (the adapter reads no other sensor): label .txt files with the boxes
in each agent's LiDAR frame, CARLA's left-handed yaw and vy (both negated, as the official
converter undoes), and calib .pkl files (pickle.dump of a dict of numpy arrays). The truth:

- the four vehicle agents drive two crossing streets (ego and ego_behind north, other and
  other_behind west); every other agent lists each of them under its CARLA actor id, which
  the adapter has to derive (the labels only mark an agent's own box, with vehicle_id -100);
- the infrastructure stands at INFRA_XY_M, its LiDAR turned by INFRA_LIDAR_YAW_RAD;
- a pedestrian crosses in front of the ego, which never sees it (0 LiDAR points, not visible
  in a camera) while the infrastructure and the others do;
- a parked truck with an asymmetric heading; a motorcycle (-> CYCLIST) whose velocity is NaN
  in one frame; a van that appears at frame index VAN_FIRST; a row with vehicle_id -1;
- other_vehicle_behind has no files at frame index MISSING_FRAME; ego_vehicle_behind sees the
  truck only in a camera (0 points), other_vehicle sees the van only by 3 LiDAR points.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
from pathlib import Path

import numpy as np

SCENARIO_TYPE = "type1_subtype1_accident"
SCENARIO = "Town04_type001_subtype0001_scenario00003"
N_FRAMES = 22
FIRST_FRAME = 1  # the raw files count from 001
AGENTS = ("ego_vehicle", "other_vehicle", "ego_vehicle_behind", "other_vehicle_behind", "infrastructure")
AGENT_ACTORS = {"ego_vehicle": 201, "other_vehicle": 202, "ego_vehicle_behind": 203, "other_vehicle_behind": 204}
INFRA_XY_M = (-12.0, -12.0)
INFRA_YAW_RAD = 0.25 * math.pi
INFRA_LIDAR_YAW_RAD = 0.2
INFRA_LIDAR_HEIGHT_M = 5.0
VEHICLE_LIDAR_OFFSET_M = (0.5, 0.0, 1.9)
PEDESTRIAN_ID, TRUCK_ID, MOTORCYCLE_ID, VAN_ID = 301, 302, 303, 304
VAN_FIRST = 5
MISSING_FRAME = 10
NAN_VELOCITY_FRAME = 3


@dataclasses.dataclass(frozen=True)
class Track:
    """World truth of one actor: class, full size, centre at t=0, constant velocity, heading, first frame index."""

    class_name: str
    size_m: tuple[float, float, float]
    xy0_m: tuple[float, float]
    velocity_mps: tuple[float, float]
    yaw_rad: float
    first: int = 0

    def xy_m(self, t_s: np.ndarray) -> np.ndarray:
        return np.array(self.xy0_m) + np.outer(t_s, self.velocity_mps)

    def z_m(self) -> float:
        return 0.5 * self.size_m[2]


TRACKS: dict[int, Track] = {
    201: Track("car", (4.8, 2.0, 1.6), (0.0, -10.0), (0.0, 8.0), 0.5 * math.pi),
    202: Track("car", (4.6, 1.9, 1.5), (14.0, 0.0), (-8.0, 0.0), math.pi),
    203: Track("car", (4.4, 1.8, 1.5), (0.0, -20.0), (0.0, 8.0), 0.5 * math.pi),
    204: Track("van", (5.0, 2.1, 2.0), (24.0, 0.0), (-8.0, 0.0), math.pi),
    PEDESTRIAN_ID: Track("pedestrian", (0.6, 0.6, 1.8), (-4.0, 6.0), (1.4, 0.0), 0.0),
    TRUCK_ID: Track("truck", (8.0, 2.5, 3.2), (8.0, 8.0), (0.0, 0.0), 0.3),
    MOTORCYCLE_ID: Track("motorcycle", (2.0, 0.8, 1.5), (-3.0, 20.0), (0.0, -5.0), -0.5 * math.pi),
    VAN_ID: Track("van", (5.2, 2.0, 2.1), (-20.0, 3.0), (6.0, 0.0), 0.0, VAN_FIRST),
}


@dataclasses.dataclass(frozen=True)
class DeepAccidentFixture:
    """What `write_deepaccident_fixture` wrote: the spec to load it, its root and the truth."""

    spec: str
    root: Path
    scenario: str  # "<type>/<name>", the spec's scenario option
    tracks: dict[int, Track]
    times_s: np.ndarray  # (T,) time of each frame index since frame FIRST_FRAME

    def truth_xy_m(self, actor: int) -> np.ndarray:
        return self.tracks[actor].xy_m(self.times_s)


def frame_times_s() -> np.ndarray:
    return np.arange(N_FRAMES) * 0.1


def _transform(yaw_rad: float, translation_m: np.ndarray) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:2, :2] = [[math.cos(yaw_rad), -math.sin(yaw_rad)], [math.sin(yaw_rad), math.cos(yaw_rad)]]
    matrix[:3, 3] = translation_m
    return matrix


def calib(agent: str, t_s: float) -> dict[str, np.ndarray]:
    """The calib dict of `agent` at time `t_s`: the ego frame at the vehicle's ground point."""
    if agent == "infrastructure":
        ego_to_world = _transform(INFRA_YAW_RAD, np.array([*INFRA_XY_M, 0.0]))
        lidar_to_ego = _transform(INFRA_LIDAR_YAW_RAD, np.array([0.0, 0.0, INFRA_LIDAR_HEIGHT_M]))
    else:
        track = TRACKS[AGENT_ACTORS[agent]]
        ego_to_world = _transform(track.yaw_rad, np.array([*track.xy_m(np.array([t_s]))[0], 0.0]))
        lidar_to_ego = _transform(0.0, np.array(VEHICLE_LIDAR_OFFSET_M))
    return {
        "lidar_to_ego": lidar_to_ego,
        "ego_to_world": ego_to_world,
        "lidar_to_Camera_Front": np.eye(4),
        "intrinsic_Camera_Front": np.eye(3),
    }


def label_line(class_name: str, box: np.ndarray, vehicle_id: int, points: int, camera: bool) -> str:
    """One label line from a (10,) LiDAR-frame box x y z l w h yaw vx vy (already left-handed)."""
    return " ".join([class_name, *(f"{v:.9f}" for v in box), str(vehicle_id), str(points), str(camera)])


def lidar_box(actor: int, t_s: float, lidar_to_world: np.ndarray) -> np.ndarray:
    """The raw (10,) label box of `actor` at `t_s` in the LiDAR frame, with CARLA's yaw and vy."""
    track = TRACKS[actor]
    world = np.array([*track.xy_m(np.array([t_s]))[0], track.z_m(), 1.0])
    local = np.linalg.inv(lidar_to_world) @ world
    rotation = lidar_to_world[:3, :3]
    yaw_local = track.yaw_rad - math.atan2(rotation[1, 0], rotation[0, 0])
    velocity_local = rotation.T @ np.array([*track.velocity_mps, 0.0])
    return np.array([*local[:3], *track.size_m, -yaw_local, velocity_local[0], -velocity_local[1]])


def visibility(agent: str, actor: int) -> tuple[int, bool]:
    """(num_lidar_pts, camera_visible) of `actor` in `agent`'s labels."""
    if agent == "ego_vehicle" and actor == PEDESTRIAN_ID:
        return 0, False
    if agent == "ego_vehicle_behind" and actor == TRUCK_ID:
        return 0, True
    if agent == "other_vehicle" and actor == VAN_ID:
        return 3, False
    return 120, True


def label_text(agent: str, frame_index: int, lidar_to_world: np.ndarray) -> str:
    t_s = float(frame_times_s()[frame_index])
    own = AGENT_ACTORS.get(agent)
    speed = TRACKS[own].velocity_mps if own is not None else (0.0, 0.0)
    lines = [f"{speed[0]:.6f} {speed[1]:.6f}"]
    for actor, track in TRACKS.items():
        if frame_index < track.first:
            continue
        box = lidar_box(actor, t_s, lidar_to_world)
        if actor == MOTORCYCLE_ID and frame_index == NAN_VELOCITY_FRAME:
            box[7:9] = np.nan
        if actor == own:
            lines.append(label_line(track.class_name, box, -100, 300, True))
        else:
            lines.append(label_line(track.class_name, box, actor, *visibility(agent, actor)))
    if agent == "ego_vehicle":
        lines.append(label_line("pedestrian", np.array([30.0, 30.0, 0.9, 0.5, 0.5, 1.7, 0.0, 0.0, 0.0]), -1, 5, True))
    return "\n".join(lines) + "\n"


def write_deepaccident_fixture(root: Path) -> DeepAccidentFixture:
    """Write the tiny scenario under `root` (see the module docstring); `.spec` loads it."""
    root = Path(root)
    for agent in AGENTS:
        base = root / SCENARIO_TYPE / agent
        (base / "label" / SCENARIO).mkdir(parents=True, exist_ok=True)
        (base / "calib" / SCENARIO).mkdir(parents=True, exist_ok=True)
        for frame_index in range(N_FRAMES):
            if agent == "other_vehicle_behind" and frame_index == MISSING_FRAME:
                continue
            stem = f"{SCENARIO}_{FIRST_FRAME + frame_index:03d}"
            matrices = calib(agent, float(frame_times_s()[frame_index]))
            with (base / "calib" / SCENARIO / f"{stem}.pkl").open("wb") as file:
                pickle.dump(matrices, file)
            lidar_to_world = matrices["ego_to_world"] @ matrices["lidar_to_ego"]
            (base / "label" / SCENARIO / f"{stem}.txt").write_text(label_text(agent, frame_index, lidar_to_world))
    scenario = f"{SCENARIO_TYPE}/{SCENARIO}"
    return DeepAccidentFixture(
        spec=f"deepaccident:{root}?scenario={scenario}", root=root, scenario=scenario, tracks=TRACKS, times_s=frame_times_s()
    )
