"""A tiny V2X-Seq-TFD cooperative scene written in the real csv layout from a known city-frame truth.

`write_v2x_seq_fixture(root)` writes the three csv files of one scene under
`root/cooperative-vehicle-infrastructure/{cooperative,vehicle,infrastructure}-trajectories/train/data/`
with the columns of the published example files, and every quirk the adapter handles:

- 25 cooperative frames at 10 Hz; the vehicle file starts 2 frames earlier and runs to the end,
  the infrastructure file starts 3 frames later and runs 2 frames past the end (different starts
  and lengths); side timestamps are 3 ms late (vehicle) and 4 ms early (infrastructure), and
  every file's rows are shuffled (alignment must use timestamps, not row order);
- ids differ between the sides (vehicle 1000xx, infrastructure 2000xx, cooperative 0/922/...);
- the ego (cooperative id 0, tag AV) has empty sizes and sub_type, as in the real files;
- cars 922 (northbound) and 1166 (westbound) cross; 922 is tracked by both sides, with the
  cooperative file naming no road_side_id at frames 10 and 11 (the fusion did not match it);
  1166 only by the vehicle, with empty v_x/v_y (finite differences);
- pedestrian 3001 only by the infrastructure (occluded for the vehicle: fusion matters);
- a traffic cone only by the infrastructure (dropped), a vehicle-side track the cooperative
  file never names (not a reference object), and the ego seen by the infrastructure.

The vehicle tracker's boxes are the truth; the infrastructure tracker's are the truth shifted by
INFRA_OFFSET_M and turned by INFRA_YAW_OFFSET_RAD; the cooperative file carries the vehicle's box
where the vehicle tracked the object (from_side 1) and the infrastructure's otherwise (2), as
DAIR-V2X-Seq's fusion does. A side row belongs to the cooperative frame nearest to it, and its
box is the truth at that frame.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

V2X_SCENE = "10000"
V2X_T0_MS = 1_662_888_765_300
V2X_N_FRAMES = 25
V2X_VEHICLE_FRAMES = range(-2, V2X_N_FRAMES)  # starts 2 frames early
V2X_INFRA_FRAMES = range(3, V2X_N_FRAMES + 2)  # starts 3 frames late, ends 2 frames late
V2X_VEHICLE_SKEW_MS = 3
V2X_INFRA_SKEW_MS = -4
INFRA_OFFSET_M = np.array([0.3, -0.2])
INFRA_YAW_OFFSET_RAD = 0.05
UNMATCHED_FRAMES = (10, 11)  # 922: the cooperative row names no road_side_id there

SIDE_HEADER = "city,timestamp,id,type,sub_type,tag,x,y,z,length,width,height,theta,v_x,v_y,intersect_id"
COOPERATIVE_HEADER = SIDE_HEADER + ",vic_tag,from_side,car_side_id,road_side_id"


@dataclasses.dataclass(frozen=True)
class V2XTrack:
    """Constant-velocity truth of one object: xy(t) = xy0 + velocity * (t - t0)."""

    coop_id: int
    kind: str  # the csv's type
    sub_type: str
    size_m: tuple[float, float, float]
    xy0_m: tuple[float, float]
    velocity_mps: tuple[float, float]
    yaw_rad: float
    vehicle_id: int | None  # id in the vehicle file (None: the vehicle never tracked it)
    infra_id: int | None
    tag: str = "OTHERS"

    def xy_m(self, frame: int) -> np.ndarray:
        return np.array(self.xy0_m) + np.array(self.velocity_mps) * 0.1 * frame


V2X_EGO = V2XTrack(0, "VEHICLE", "", (4.6, 1.9, 1.5), (417870.0, 4731620.0), (5.0, 0.0), 0.0, 100087, 200050, tag="AV")
V2X_TRACKS = (
    V2X_EGO,
    V2XTrack(922, "VEHICLE", "CAR", (4.4, 1.7, 1.3), (417885.0, 4731613.0), (0.0, 6.0), 0.5 * math.pi, 100012, 200009, tag="TARGET_AGENT"),
    V2XTrack(1166, "VEHICLE", "CAR", (4.5, 1.8, 1.45), (417892.0, 4731625.0), (-7.0, 0.0), math.pi, 100019, None, tag="AGENT_2"),
    V2XTrack(3001, "PEDESTRIAN", "PEDESTRIAN", (0.6, 0.6, 1.7), (417878.0, 4731632.0), (1.0, 0.5), math.atan2(0.5, 1.0), None, 200031),
    V2XTrack(4002, "UNKNOWN_UNMOVABLE", "TRAFFICCONE", (0.4, 0.4, 0.7), (417880.0, 4731618.0), (0.0, 0.0), 0.0, None, 200040),
)
V2X_UNLINKED_VEHICLE_ID = 100055  # a vehicle-side track the cooperative file never names
V2X_UNLINKED_XY_M = (417860.0, 4731640.0)
NO_VELOCITY_IDS = (1166,)  # v_x/v_y left empty


@dataclasses.dataclass(frozen=True)
class V2XSeqFixture:
    """What `write_v2x_seq_fixture` wrote: the spec to load it and the files' paths."""

    root: Path  # the cooperative-vehicle-infrastructure folder
    scene: str
    spec: str
    cooperative_csv: Path
    vehicle_csv: Path
    infrastructure_csv: Path
    infra_centroid_m: np.ndarray  # (2,) mean x, y of every infrastructure row written


def v2x_frame_ns(frame: int | np.ndarray) -> np.ndarray:
    return (V2X_T0_MS + 100 * np.asarray(frame, dtype=np.int64)) * 1_000_000


def infra_box(track: V2XTrack, frame: int) -> tuple[np.ndarray, float]:
    return track.xy_m(frame) + INFRA_OFFSET_M, track.yaw_rad + INFRA_YAW_OFFSET_RAD


def reference_box(track: V2XTrack, frame: int) -> tuple[np.ndarray, float]:
    """The cooperative file's box: the vehicle's where it tracked the object, else the infrastructure's."""
    return (track.xy_m(frame), track.yaw_rad) if track.vehicle_id is not None else infra_box(track, frame)


def coop_frames(track: V2XTrack) -> range:
    return range(V2X_N_FRAMES) if track.vehicle_id is not None else range(V2X_INFRA_FRAMES.start, V2X_N_FRAMES)


def _stamp(ms: int, decimals: int) -> str:
    return f"{ms // 1000}.{ms % 1000:03d}"[: 11 + decimals]


def _row(track: V2XTrack, ms: int, decimals: int, xy: np.ndarray, yaw: float, ego_row: bool, row_id: int, tag: str) -> list[str]:
    length, width, height = ("", "", "") if ego_row else (repr(v) for v in track.size_m)
    vx, vy = ("", "") if track.coop_id in NO_VELOCITY_IDS else (repr(v) for v in track.velocity_mps)
    sub_type = "" if ego_row else (track.sub_type or "CAR")
    return ["PEK", _stamp(ms, decimals), str(row_id), track.kind, sub_type, tag, repr(float(xy[0])), repr(float(xy[1])), "0.0",
            length, width, height, repr(float(yaw)), vx, vy, "yizhuang#4-1_po"]  # fmt: skip


def _write(path: Path, header: str, rows: list[list[str]], seed: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    order = np.random.default_rng(seed).permutation(len(rows))  # row order must not matter
    path.write_text(header + "\n" + "".join(",".join(rows[i]) + "\n" for i in order))
    return path


def write_v2x_seq_fixture(root: Path, scene: str = V2X_SCENE, split: str = "train") -> V2XSeqFixture:
    """Write one V2X-Seq-TFD scene (the three csv files) under `root` and return where it is.

    `root / "cooperative-vehicle-infrastructure"` becomes the dataset folder; `.spec` is
    "v2x-seq:<that folder>?scene=<scene>". Another call with another `scene` adds a second scene.
    """
    base = root / "cooperative-vehicle-infrastructure"
    coop_rows: list[list[str]] = []
    vehicle_rows: list[list[str]] = []
    infra_rows: list[list[str]] = []
    for track in V2X_TRACKS:
        ego = track.tag == "AV"
        for frame in V2X_VEHICLE_FRAMES if track.vehicle_id is not None else ():
            ms = V2X_T0_MS + 100 * frame + V2X_VEHICLE_SKEW_MS
            vehicle_rows.append(_row(track, ms, 3, track.xy_m(frame), track.yaw_rad, ego, track.vehicle_id, track.tag))
        for frame in V2X_INFRA_FRAMES if track.infra_id is not None else ():
            xy, yaw = infra_box(track, frame)
            ms = V2X_T0_MS + 100 * frame + V2X_INFRA_SKEW_MS
            infra_rows.append(_row(track, ms, 3, xy, yaw, False, track.infra_id, "OTHERS"))
        for frame in coop_frames(track):
            xy, yaw = reference_box(track, frame)
            matched = track.infra_id is not None and frame in V2X_INFRA_FRAMES and not (track.coop_id == 922 and frame in UNMATCHED_FRAMES)
            road_id = track.infra_id if matched else -1
            car_id = track.vehicle_id if track.vehicle_id is not None else -1
            from_side = "1" if track.vehicle_id is not None else "2"
            vic_tag = "" if ego else "car"
            row = _row(track, V2X_T0_MS + 100 * frame, 1, xy, yaw, ego, track.coop_id, track.tag)
            coop_rows.append([*row, vic_tag, from_side, str(car_id), str(road_id)])
    unlinked = V2XTrack(-1, "VEHICLE", "CAR", (4.0, 1.8, 1.5), V2X_UNLINKED_XY_M, (0.0, 0.0), 1.0, V2X_UNLINKED_VEHICLE_ID, None)
    for frame in range(5, 15):
        ms = V2X_T0_MS + 100 * frame + V2X_VEHICLE_SKEW_MS
        vehicle_rows.append(_row(unlinked, ms, 3, unlinked.xy_m(frame), unlinked.yaw_rad, False, V2X_UNLINKED_VEHICLE_ID, "OTHERS"))

    def data(kind: str) -> Path:
        return base / f"{kind}-trajectories" / split / "data" / f"{scene}.csv"

    infra_xy = np.array([[float(r[6]), float(r[7])] for r in infra_rows])
    return V2XSeqFixture(
        root=base,
        scene=scene,
        spec=f"v2x-seq:{base}?scene={scene}",
        cooperative_csv=_write(data("cooperative"), COOPERATIVE_HEADER, coop_rows, seed=1),
        vehicle_csv=_write(data("vehicle"), SIDE_HEADER, vehicle_rows, seed=2),
        infrastructure_csv=_write(data("infrastructure"), SIDE_HEADER, infra_rows, seed=3),
        infra_centroid_m=infra_xy.mean(axis=0),
    )
