"""OPV2V / V2XSet (`opv2v:<scenario dir>`) and V2V4Real (`v2v4real:<scenario dir>`) -> unified scenario.

Both datasets store one folder per cooperating agent (`<scenario>/<cav>/<NNNNNN>.yaml`, with
`.pcd` and camera images beside it, which are not read) and one yaml per agent and frame. Only
the keys used below are taken from each yaml (parsed with PyYAML's C loader where available).

Agents. Agent folders are read in sorted order: numeric names by id, a NEGATIVE id (a V2XSet
roadside unit) after all vehicles, other names by name; the first is the ego. Files whose name
contains `additional` are skipped. Every agent is an IV and a perceiving party (`views`).

Timeline. Frame stems count simulator ticks (OPV2V/V2XSet: 20 Hz CARLA ticks, saved every
other tick, so stems step by 2; V2V4Real: 10 Hz recordings, stems taken to count 0.1 s). The
union of every agent's stems must step by one constant spacing (checked, never assumed;
RawDataError otherwise). Frame time = `DATASET_EPOCH_NS` + stem * tick (no absolute time in the
data). An agent without a yaml at some stem is invalid (and sees nothing) there.

Poses and boxes. Poses are `[x, y, z, roll, yaw, pitch]` with angles in DEGREES and turn into a
4x4 transform with CARLA's own matrix formula (OpenCOOD uses the same); V2V4Real may store the
LiDAR-to-world 4x4 matrix instead (both accepted). Object boxes: `location` = actor origin,
`center` = offset from the origin to the box centre, added in the axes of the frame the box is
given in (the world for OPV2V, the CAV's LiDAR for V2V4Real: exactly what OpenCOOD does), box
centre = location + center; `angle` = [roll, yaw, pitch] degrees, the box heading = the yaw of
its length (x) axis; `extent` = HALF length/width/height, so size_m = 2 * extent; `speed` and
`ego_speed` in km/h (/ 3.6 -> m/s).

Handedness. CARLA's world (OPV2V, V2XSet) is LEFT-handed: x forward, y right, z up. It is
mirrored ONCE, right after reading, into a right-handed frame by negating every world y
coordinate and every world yaw (a mirror of the y axis turns counter-clockwise headings into
clockwise ones, so both must flip; roll and pitch are only used before the mirror). V2V4Real is
real-world data from real LiDARs, whose frames are right-handed (x forward, y left, z up), and
OpenCOOD applies no flip to it either, so its poses and labels are used as they are.

OPV2V objects. The vehicles in every agent's `vehicles` are world-frame ground truth keyed by
CARLA actor id; an object is the union over agents and frames. The reference box at a frame is
the first agent's (in the sorted order) that lists it; the lists come from one simulator tick,
so they agree: a listing more than `AGREEMENT_TOLERANCE_M` off the reference is a RawDataError
(e.g. V2V4Real-style local boxes read as opv2v:). OPV2V lists cars only: every object is
ObjectClass.CAR. Velocity = `speed` along the box heading (finite differences for an object
without `speed` in some listing).

OPV2V agents. A CAV's id is its folder name, the actor id other agents list it under. Its pose
is `true_ego_pos` (the vehicle's world pose; `lidar_pose` where that key is absent); its box
size is the median of the other agents' listings of its id, with the listings' median `center`
offset (taken in the vehicle's own axes), else `TYPICAL_CAR_SIZE_M` standing on its origin.
Velocity = `ego_speed` along its heading (finite differences where a frame lacks it). A roadside
unit (negative id, V2XSet) becomes the fixed IV `ROADSIDE_ID_BASE + |id|` (object ids are
non-negative) at the median of its `lidar_pose`s, standing still, valid at every frame, with a
pole-like box `ROADSIDE_SIZE_M` whose top is at the LiDAR. The ObjectClass list cannot grow
(learned checkpoints depend on it), so it is ObjectClass.CAR: IVs are never scored as targets,
so the class only matters as an occluder for the ray-casting detectors.

Views (OPV2V): seen[t, v, n] = object n is in agent v's `vehicles` at frame t (OpenCOOD's
"hit by at least one of its LiDAR points"); the boxes are the reference ones (views.position_m
None).

V2V4Real. Two CAVs (Tesla, Astuff; sorted folder order, the first is the ego) get the ids
`V2V4REAL_CAV_ID_BASE + index`. Each CAV labels the objects around it in its OWN LiDAR frame;
labels are moved into the world with that frame's `lidar_pose`. Cross-CAV identity is `ass_id`
when >= 0, else `id + 100 * cav_index` (the V2V4Real convention; -1 = unlinked). `obj_type`
(default `Car`, case-insensitive, see `V2V4REAL_CLASSES`) gives the class (an object's most
frequent one). The reference box where both CAVs labelled an object is the ego's label; the
views keep each CAV's OWN label (position_m/yaw_rad), which differ: real perception
disagreement. A label whose centre lies within `CAV_MATCH_RADIUS_M` of the other CAV's LiDAR is
that CAV (seen by the labeller; its labels give the CAV's box size and centre offset below the
LiDAR, else `TYPICAL_CAR_SIZE_M` centred `V2V4REAL_LIDAR_ABOVE_CENTRE_M` below the LiDAR). Labels
and CAVs without `speed` / `ego_speed` get finite-difference velocities.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vehicle_agent.scenario.conversion import ProgressFn, RawDataError, require_dir, silent
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, PartyViews, Scenario
from vehicle_agent.scenario.tracks import RowIndex, appearance_rank, finite_difference_velocity, rotation_yaw
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

# (frame index, agent index, yaml file index, (object id, box fields)) of one listed box
_Row = tuple[int, int, int, tuple[int, dict[str, Any]]]
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)

DATASET_EPOCH_NS = 1_600_000_000 * NS_PER_S  # no absolute time in these datasets
OPV2V_TICK_S = 0.05  # CARLA's 20 Hz fixed step; frames are saved every other tick (10 Hz)
V2V4REAL_TICK_S = 0.1  # 10 Hz recordings, stems counting frames
KMH_PER_MPS = 3.6
TYPICAL_CAR_SIZE_M = (4.6, 1.9, 1.6)  # CARLA's common sedans (e.g. Lincoln MKZ ~ 4.9 x 2.1 x 1.5)
ROADSIDE_SIZE_M = (0.5, 0.5, 4.0)
ROADSIDE_ID_BASE = 1_000_000_000
V2V4REAL_CAV_ID_BASE = 1_000_000
V2V4REAL_LIDAR_ABOVE_CENTRE_M = 1.2  # roof LiDAR ~1.95 m up, box centre ~0.75 m up
AGREEMENT_TOLERANCE_M = 0.5
CAV_MATCH_RADIUS_M = 2.5
BOX_KEYS = ("location", "center", "angle", "extent")

V2V4REAL_CLASSES: dict[str, ObjectClass] = {
    "car": ObjectClass.CAR,
    "van": ObjectClass.VAN,
    "truck": ObjectClass.TRUCK,
    "concretetruck": ObjectClass.TRUCK,
    "bus": ObjectClass.BUS,
    "cyclist": ObjectClass.CYCLIST,
    "bicyclerider": ObjectClass.CYCLIST,
    "motorcycle": ObjectClass.CYCLIST,
    "scooter": ObjectClass.CYCLIST,  # V2V4Real labels scooters with their riders
    "scooterrider": ObjectClass.CYCLIST,
    "pedestrian": ObjectClass.PEDESTRIAN,
}

OPV2V_VIEW_SOURCE = "OPV2V: the vehicles in the CAV's yaml (hit by at least one of its LiDAR points)"
V2V4REAL_VIEW_SOURCE = "V2V4Real: the CAV's own labels"


@dataclasses.dataclass(frozen=True)
class _Agent:
    name: str  # folder name
    cav_id: int | None  # numeric folder name
    files: tuple[Path, ...]  # yaml files in stem order
    stems: NDArrayInt


@dataclasses.dataclass
class _Boxes:
    """Box rows of every agent's yaml files, in the (right-handed) world frame."""

    frame: NDArrayInt
    party: NDArrayInt
    key: NDArrayInt  # object identity (actor id / ass_id rule)
    file: NDArrayInt  # index into the list of yaml paths
    centre_m: NDArrayFloat  # (R, 3)
    angle_deg: NDArrayFloat  # (R, 3) roll, yaw, pitch as given
    yaw_rad: NDArrayFloat
    size_m: NDArrayFloat  # (R, 3) full sizes
    speed_mps: NDArrayFloat  # NaN without `speed`
    object_class: NDArrayInt


@dataclasses.dataclass
class _Parties:
    """The cooperating agents (IVs) over the timeline."""

    ids: NDArrayInt  # (V,)
    valid: NDArrayBool  # (T, V)
    origin_m: NDArrayFloat  # (T, V, 3) the pose's origin (actor origin or LiDAR)
    yaw_rad: NDArrayFloat  # (T, V)
    speed_mps: NDArrayFloat  # (T, V), NaN without ego_speed
    fixed: NDArrayBool  # (V,) roadside units: still, valid everywhere
    default_size_m: NDArrayFloat  # (V, 3) without listings of the agent
    default_offset_m: NDArrayFloat  # (V, 3) box centre from the origin in the agent's axes, likewise


def load_opv2v_scenario(scenario_dir: Path, progress: ProgressFn = silent) -> Scenario:
    """Convert one OPV2V or V2XSet scenario folder (holding the `<cav_id>/` folders) into a
    `Scenario` named "opv2v:<folder name>" (see the module docstring for every conversion).

    Raises:
        FileNotFoundError: the folder is missing.
        RawDataError: no agents, a non-numeric agent folder, inconsistent stems, a bad yaml or field.
    """
    scenario_dir = require_dir(Path(scenario_dir), "OPV2V scenario directory")
    agents = _agents(scenario_dir, numeric=True)
    stems, timestamps_ns = _timeline(agents, OPV2V_TICK_S, scenario_dir)
    n_frames, n_agents = stems.size, len(agents)
    paths: list[Path] = []
    rows: list[_Row] = []
    valid = np.zeros((n_frames, n_agents), dtype=np.bool_)
    pose = np.zeros((n_frames, n_agents, 6))
    lidar = np.full((n_frames, n_agents, 6), np.nan)
    speed = np.full((n_frames, n_agents), np.nan)
    for v, agent in enumerate(agents):
        progress(f"reading agent {agent.name}", 0.8 * v / n_agents)
        for path, f in zip(agent.files, np.searchsorted(stems, agent.stems), strict=True):
            data = _read_yaml(path)
            pose_key = "true_ego_pos" if "true_ego_pos" in data else "lidar_pose"
            pose[f, v] = _vector(data, pose_key, 6, path)
            lidar[f, v] = _vector(data, "lidar_pose", 6, path)
            if data.get("ego_speed") is not None:
                speed[f, v] = _number(data["ego_speed"], "ego_speed", path) / KMH_PER_MPS
            valid[f, v] = True
            paths.append(path)
            rows.extend((f, v, len(paths) - 1, entry) for entry in _entries(data, "vehicles", path))

    progress("moving boxes into a right-handed frame", 0.8)
    boxes = _boxes(rows, paths, classes=None)
    boxes.centre_m[:, 1] *= -1.0  # CARLA's left-handed world -> right-handed: mirror y ...
    boxes.yaw_rad = -boxes.yaw_rad  # ... and with it every heading
    cav_ids = np.array([a.cav_id for a in agents], dtype=np.int64)
    roadside = cav_ids < 0
    origin = pose[..., :3] * np.array([1.0, -1.0, 1.0])
    yaw = -np.radians(pose[..., 4])
    if roadside.any():
        lidar_median = np.nanmedian(np.where(valid[..., None], lidar, np.nan)[:, roadside], axis=0)  # (U, 6)
        origin[:, roadside] = lidar_median[:, :3] * np.array([1.0, -1.0, 1.0])
        yaw[:, roadside] = -np.radians(lidar_median[:, 4])
        valid[:, roadside] = True
    typical = np.broadcast_to(TYPICAL_CAR_SIZE_M, (n_agents, 3)).copy()
    typical[roadside] = ROADSIDE_SIZE_M
    offset = np.zeros((n_agents, 3))
    offset[:, 2] = np.where(roadside, -0.5 * ROADSIDE_SIZE_M[2], 0.5 * TYPICAL_CAR_SIZE_M[2])
    parties = _Parties(
        ids=np.where(roadside, ROADSIDE_ID_BASE - cav_ids, cav_ids),
        valid=valid,
        origin_m=origin,
        yaw_rad=yaw,
        speed_mps=speed,
        fixed=roadside,
        default_size_m=typical,
        default_offset_m=offset,
    )
    # The vehicles listings of a CAV are that CAV (same actor id).
    matched = _party_of_key(boxes.key, parties.ids, ~roadside)
    return _scenario(
        f"opv2v:{scenario_dir.resolve().name}", timestamps_ns, parties, boxes, matched, paths, OPV2V_VIEW_SOURCE, own_views=False
    )


def load_v2v4real_scenario(scenario_dir: Path, progress: ProgressFn = silent) -> Scenario:
    """Convert one V2V4Real scenario folder (holding the two CAV folders) into a `Scenario`
    named "v2v4real:<folder name>" (see the module docstring for every conversion).

    Raises:
        FileNotFoundError: the folder is missing.
        RawDataError: no agents, inconsistent stems, a bad yaml, field or obj_type.
    """
    scenario_dir = require_dir(Path(scenario_dir), "V2V4Real scenario directory")
    agents = _agents(scenario_dir, numeric=False)
    stems, timestamps_ns = _timeline(agents, V2V4REAL_TICK_S, scenario_dir)
    n_frames, n_agents = stems.size, len(agents)
    paths: list[Path] = []
    rows: list[_Row] = []
    valid = np.zeros((n_frames, n_agents), dtype=np.bool_)
    lidar_to_world = np.tile(np.eye(4), (n_frames, n_agents, 1, 1))
    speed = np.full((n_frames, n_agents), np.nan)
    for v, agent in enumerate(agents):
        progress(f"reading agent {agent.name}", 0.8 * v / n_agents)
        for path, f in zip(agent.files, np.searchsorted(stems, agent.stems), strict=True):
            data = _read_yaml(path)
            lidar_to_world[f, v] = _pose_matrix(data.get("lidar_pose"), "lidar_pose", path)
            if data.get("ego_speed") is not None:
                speed[f, v] = _number(data["ego_speed"], "ego_speed", path) / KMH_PER_MPS
            valid[f, v] = True
            paths.append(path)
            rows.extend((f, v, len(paths) - 1, entry) for entry in _entries(data, "vehicles", path))

    progress("moving labels into the world", 0.8)
    boxes = _boxes(rows, paths, classes=V2V4REAL_CLASSES)
    to_world = lidar_to_world[boxes.frame, boxes.party]  # (R, 4, 4)
    local_rotation = _rotations(boxes.angle_deg[:, 0], boxes.angle_deg[:, 1], boxes.angle_deg[:, 2])
    boxes.yaw_rad = rotation_yaw(to_world[:, :3, :3] @ local_rotation)
    boxes.centre_m = np.einsum("rij,rj->ri", to_world[:, :3, :3], boxes.centre_m) + to_world[:, :3, 3]
    offset = np.zeros((n_agents, 3))
    offset[:, 2] = -V2V4REAL_LIDAR_ABOVE_CENTRE_M
    parties = _Parties(
        ids=V2V4REAL_CAV_ID_BASE + np.arange(n_agents, dtype=np.int64),
        valid=valid,
        origin_m=lidar_to_world[..., :3, 3].copy(),
        yaw_rad=rotation_yaw(lidar_to_world[..., :3, :3]),
        speed_mps=speed,
        fixed=np.zeros(n_agents, dtype=np.bool_),
        default_size_m=np.broadcast_to(TYPICAL_CAR_SIZE_M, (n_agents, 3)).copy(),
        default_offset_m=offset,
    )
    # A label on top of the other CAV's LiDAR is that CAV.
    gap = np.linalg.norm(boxes.centre_m[:, None, :2] - parties.origin_m[boxes.frame, :, :2], axis=2)  # (R, V)
    gap[~parties.valid[boxes.frame]] = np.inf
    gap[np.arange(boxes.frame.size), boxes.party] = np.inf
    nearest = np.argmin(gap, axis=1)
    close = gap[np.arange(boxes.frame.size), nearest] < CAV_MATCH_RADIUS_M
    matched = np.where(close, nearest, -1).astype(np.int64)
    return _scenario(
        f"v2v4real:{scenario_dir.resolve().name}", timestamps_ns, parties, boxes, matched, paths, V2V4REAL_VIEW_SOURCE, own_views=True
    )


# --- reading -------------------------------------------------------------------------------------


def _agents(scenario_dir: Path, numeric: bool) -> list[_Agent]:
    """The agent folders in the datasets' order (vehicles by id, roadside units last)."""
    agents = []
    for folder in sorted(p for p in scenario_dir.iterdir() if p.is_dir()):
        try:
            cav_id: int | None = int(folder.name)
        except ValueError:
            if numeric:
                raise RawDataError(f"{folder}: agent folder names must be integer CAV ids, got {folder.name!r}") from None
            cav_id = None
        files = [p for p in folder.glob("*.yaml") if "additional" not in p.name]
        if not files:
            raise RawDataError(f"{folder}: agent folder holds no frame files (NNNNNN.yaml)")
        try:
            stems = np.array([int(p.stem) for p in files], dtype=np.int64)
        except ValueError as error:
            raise RawDataError(f"{folder}: frame file names must be <frame number>.yaml ({error})") from None
        order = np.argsort(stems)
        agents.append(_Agent(folder.name, cav_id, tuple(files[i] for i in order), stems[order]))
    if not agents:
        raise RawDataError(f"{scenario_dir} holds no agent folders (<cav id>/NNNNNN.yaml)")

    def rank(agent: _Agent) -> tuple[int, int, str]:
        if agent.cav_id is None:
            return (1, 0, agent.name)
        return (2, -agent.cav_id, agent.name) if agent.cav_id < 0 else (0, agent.cav_id, agent.name)

    return sorted(agents, key=rank)


def _timeline(agents: list[_Agent], tick_s: float, where: Path) -> tuple[NDArrayInt, NDArrayInt]:
    """(T,) stems of the union of every agent's frames and their times; checks the spacing."""
    stems = np.unique(np.concatenate([a.stems for a in agents]))
    if stems.size < 2:
        raise RawDataError(f"{where}: needs two or more frames (NNNNNN.yaml), found {stems.size}")
    steps = np.diff(stems)
    if np.any(steps != steps[0]):
        bad = int(np.flatnonzero(steps != steps[0])[0])
        raise RawDataError(
            f"{where}: frame stems must step by one constant spacing ({int(steps[0])}), "
            f"but {int(stems[bad])} is followed by {int(stems[bad + 1])} (over all agent folders)"
        )
    tick_ns = round(tick_s * NS_PER_S)
    return stems, (DATASET_EPOCH_NS + stems * tick_ns).astype(np.int64)


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as stream:
            data = yaml.load(stream, Loader=_LOADER)  # a safe loader (C or Python)
    except (OSError, yaml.YAMLError) as error:
        raise RawDataError(f"{path} is not a readable yaml file: {error}") from error
    if not isinstance(data, dict):
        raise RawDataError(f"{path}: expected a mapping of keys at the top level, got {type(data).__name__}")
    return data


def _number(value: object, field: str, path: Path) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise RawDataError(f"{path}: field {field} must be a finite number, got {value!r}")
    return float(value)


def _vector(data: dict[str, Any], field: str, length: int, path: Path) -> NDArrayFloat:
    value = data.get(field)
    if not isinstance(value, list) or len(value) != length:
        raise RawDataError(f"{path}: field {field} must be a list of {length} numbers, got {value!r}")
    return np.array([_number(x, field, path) for x in value])


def _entries(data: dict[str, Any], field: str, path: Path) -> list[tuple[int, dict[str, Any]]]:
    """(object id, fields) of the mapping `field` (absent or empty: no objects)."""
    objects = data.get(field) or {}
    if not isinstance(objects, dict):
        raise RawDataError(f"{path}: field {field} must map object ids to boxes, got {type(objects).__name__}")
    entries = []
    for key, entry in objects.items():
        if isinstance(key, bool) or not isinstance(key, int) or not isinstance(entry, dict):
            raise RawDataError(f"{path}: field {field} must map integer object ids to box mappings, got {key!r}: {entry!r}")
        entries.append((key, entry))
    return entries


def _rotations(roll_deg: NDArrayFloat, yaw_deg: NDArrayFloat, pitch_deg: NDArrayFloat) -> NDArrayFloat:
    """(..., 3, 3) rotations of CARLA's [roll, yaw, pitch] degrees (CARLA's / OpenCOOD's matrix)."""
    r, y, p = np.radians(roll_deg), np.radians(yaw_deg), np.radians(pitch_deg)
    cr, sr, cy, sy, cp, sp = np.cos(r), np.sin(r), np.cos(y), np.sin(y), np.cos(p), np.sin(p)
    return np.stack(
        [
            np.stack([cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr], axis=-1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr], axis=-1),
            np.stack([sp, -cp * sr, cp * cr], axis=-1),
        ],
        axis=-2,
    )


def _pose_matrix(value: object, field: str, path: Path) -> NDArrayFloat:
    """4x4 transform of a pose given as [x, y, z, roll, yaw, pitch] (degrees) or as a 4x4 matrix."""
    if isinstance(value, list) and len(value) == 4 and all(isinstance(row, list) for row in value):
        if not all(len(row) == 4 for row in value):
            raise RawDataError(f"{path}: field {field} as a matrix must be 4x4, got {value!r}")
        matrix = np.array([[_number(x, field, path) for x in row] for row in value])
        if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0]) or not np.allclose(matrix[:3, :3] @ matrix[:3, :3].T, np.eye(3), atol=1e-4):
            raise RawDataError(f"{path}: field {field} is not a rigid 4x4 transform (rotation and [0, 0, 0, 1] bottom row)")
        return matrix
    pose = _vector({field: value}, field, 6, path)
    matrix = np.eye(4)
    matrix[:3, :3] = _rotations(pose[3], pose[4], pose[5])
    matrix[:3, 3] = pose[:3]
    return matrix


def _boxes(rows: list[_Row], paths: list[Path], classes: dict[str, ObjectClass] | None) -> _Boxes:
    """Box rows from the (frame, party, file, (id, fields)) listings, in the frame they are given in.

    With `classes` (V2V4Real), `obj_type` gives the class and `ass_id` the identity; else every
    box is a car keyed by its id.
    """
    n = len(rows)
    numbers = np.zeros((n, 4, 3))
    speed = np.full(n, np.nan)
    key = np.zeros(n, dtype=np.int64)
    object_class = np.full(n, int(ObjectClass.CAR), dtype=np.int64)
    for r, (_, party, file, (object_id, entry)) in enumerate(rows):
        path = paths[file]
        where = f"vehicles {object_id}"
        for k, field in enumerate(BOX_KEYS):
            numbers[r, k] = _vector(entry, field, 3, path) if field in entry else _missing(path, where, field)
        if entry.get("speed") is not None:
            speed[r] = _number(entry["speed"], f"{where} speed", path) / KMH_PER_MPS
        key[r] = object_id
        if classes is not None:
            ass_id = int(_number(entry.get("ass_id", -1), f"{where} ass_id", path))
            key[r] = ass_id if ass_id >= 0 else object_id + 100 * party
            name = entry.get("obj_type", "Car")
            label = classes.get(str(name).lower())
            if label is None:
                raise RawDataError(f"{path}: {where} obj_type {name!r} is unknown; known: {', '.join(sorted(classes))} (any case)")
            object_class[r] = int(label)
    extent = numbers[:, 3]
    if np.any(extent <= 0.0):
        r = int(np.flatnonzero((extent <= 0.0).any(axis=1))[0])
        raise RawDataError(f"{paths[rows[r][2]]}: vehicles {rows[r][3][0]} extent must be positive half sizes, got {extent[r].tolist()}")
    return _Boxes(
        frame=np.array([row[0] for row in rows], dtype=np.int64),
        party=np.array([row[1] for row in rows], dtype=np.int64),
        key=key,
        file=np.array([row[2] for row in rows], dtype=np.int64),
        centre_m=numbers[:, 0] + numbers[:, 1],  # location + center, in the frame's own axes
        angle_deg=numbers[:, 2],
        yaw_rad=np.radians(numbers[:, 2, 1]),
        size_m=2.0 * extent,
        speed_mps=speed,
        object_class=object_class,
    )


def _missing(path: Path, where: str, field: str) -> NDArrayFloat:
    raise RawDataError(f"{path}: {where} lacks field {field} (a box needs {', '.join(BOX_KEYS)})")


def _party_of_key(key: NDArrayInt, party_ids: NDArrayInt, eligible: NDArrayBool) -> NDArrayInt:
    """(R,) index of the eligible party whose id each key is, -1 for other objects."""
    hits = (key[:, None] == party_ids[None, :]) & eligible[None, :]
    return np.where(hits.any(axis=1), np.argmax(hits, axis=1), -1).astype(np.int64)


# --- assembling ----------------------------------------------------------------------------------


def _scenario(
    name: str,
    timestamps_ns: NDArrayInt,
    parties: _Parties,
    boxes: _Boxes,
    matched: NDArrayInt,
    paths: list[Path],
    source: str,
    own_views: bool,
) -> Scenario:
    """The scenario of `parties` (columns 0..V-1) and the objects of the unmatched box rows.

    `matched` (R,) names the party a box row is (-1: an ordinary object). The reference box of
    an object at a frame is the row of the first party listing it; with `own_views` every
    party's own rows become views.position_m/yaw_rad, else the rows must agree with the reference.
    """
    n_frames, n_parties = parties.valid.shape
    obj_rows = np.flatnonzero(matched < 0)
    keys, key_of_row = np.unique(boxes.key[obj_rows], return_inverse=True)
    clash = np.intersect1d(keys, parties.ids)
    if clash.size:
        raise RawDataError(f"object id(s) {clash.tolist()} of the listed boxes collide with the agents' ids {parties.ids.tolist()}")
    _, rank = appearance_rank(boxes.frame[obj_rows], key_of_row, keys, n_frames)
    column = np.empty(boxes.frame.size, dtype=np.int64)
    column[obj_rows] = n_parties + rank[key_of_row]
    column[matched >= 0] = matched[matched >= 0]
    n_objects = n_parties + keys.size

    duplicates = RowIndex(boxes.frame * n_parties + boxes.party, column, n_frames * n_parties, n_objects).duplicates()
    if duplicates.size:
        r = int(duplicates[0])
        raise RawDataError(f"{paths[boxes.file[r]]}: two boxes of one object (id {int(boxes.key[r])}) in one file")
    # Reference rows: per (frame, object), the first party's.
    order = np.lexsort((boxes.party[obj_rows], column[obj_rows], boxes.frame[obj_rows]))
    sorted_rows = obj_rows[order]
    cell = boxes.frame[sorted_rows] * n_objects + column[sorted_rows]
    first = np.concatenate([[True], cell[1:] != cell[:-1]]) if cell.size else np.zeros(0, dtype=np.bool_)
    reference = sorted_rows[first]
    index = RowIndex(boxes.frame[reference], column[reference], n_frames, n_objects)
    position_m = index.scatter(boxes.centre_m[reference])
    yaw_rad = index.scatter(boxes.yaw_rad[reference])
    valid = index.valid()
    if not own_views and sorted_rows.size:
        group = np.cumsum(first) - 1
        off = np.linalg.norm(boxes.centre_m[sorted_rows] - boxes.centre_m[reference][group], axis=1)
        if np.any(off > AGREEMENT_TOLERANCE_M):
            bad = int(np.argmax(off))
            row, ref = sorted_rows[bad], reference[group[bad]]
            raise RawDataError(
                f"{paths[boxes.file[row]]}: vehicles {int(boxes.key[row])} lies {off[bad]:.2f} m from its box in "
                f"{paths[boxes.file[ref]]} (world-frame ground truth must agree within {AGREEMENT_TOLERANCE_M} m)"
            )

    # The parties: their own poses, boxes from the others' listings of them.
    size_m = np.ones((n_objects, 3))
    size_m[n_parties:] = index.median(boxes.size_m[reference])[n_parties:]
    party_rows = np.flatnonzero(matched >= 0)
    cos, sin = np.cos(parties.yaw_rad), np.sin(parties.yaw_rad)
    delta = boxes.centre_m[party_rows] - parties.origin_m[boxes.frame[party_rows], matched[party_rows]]
    c, s = cos[boxes.frame[party_rows], matched[party_rows]], sin[boxes.frame[party_rows], matched[party_rows]]
    local = np.stack([c * delta[:, 0] + s * delta[:, 1], -s * delta[:, 0] + c * delta[:, 1], delta[:, 2]], axis=1)
    party_index = RowIndex(boxes.frame[party_rows], matched[party_rows], n_frames, n_parties)
    listed = np.isin(np.arange(n_parties), matched[party_rows])
    size_m[:n_parties] = np.where(listed[:, None], party_index.median(boxes.size_m[party_rows]), parties.default_size_m)
    offset = np.where(listed[:, None], party_index.median(local), parties.default_offset_m)  # (V, 3)
    position_m[:, :n_parties] = parties.origin_m + np.stack(
        [cos * offset[:, 0] - sin * offset[:, 1], sin * offset[:, 0] + cos * offset[:, 1], np.broadcast_to(offset[:, 2], cos.shape)],
        axis=-1,
    )
    yaw_rad[:, :n_parties] = parties.yaw_rad
    valid[:, :n_parties] = parties.valid

    object_class = np.full(n_objects, int(ObjectClass.CAR), dtype=np.int64)
    object_class[n_parties:] = index.majority(boxes.object_class[reference], len(ObjectClass))[n_parties:]
    velocity_mps = _velocity(position_m, yaw_rad, valid, timestamps_ns, index.scatter(boxes.speed_mps[reference], fill=np.nan), parties)

    seen = np.zeros((n_frames, n_parties, n_objects), dtype=np.bool_)
    seen[boxes.frame, boxes.party, column] = True
    seen &= valid[:, None, :]
    seen[:, np.arange(n_parties), np.arange(n_parties)] = False
    views_position = views_yaw = None
    if own_views:
        views_position = np.full((n_frames, n_parties, n_objects, 3), np.nan)
        views_yaw = np.full((n_frames, n_parties, n_objects), np.nan)
        views_position[boxes.frame, boxes.party, column] = boxes.centre_m
        views_yaw[boxes.frame, boxes.party, column] = boxes.yaw_rad
        views_position[~seen] = np.nan
        views_yaw[~seen] = np.nan
    object_ids = np.concatenate([parties.ids, keys]).astype(np.int64)
    return Scenario(
        name=name,
        timestamps_ns=timestamps_ns,
        object_ids=object_ids,
        object_class=object_class,
        size_m=size_m,
        position_m=np.where(valid[..., None], position_m, 0.0),
        yaw_rad=np.where(valid, np.angle(np.exp(1j * yaw_rad)), 0.0),
        velocity_mps=velocity_mps,
        valid=valid,
        iv_ids=tuple(int(i) for i in parties.ids),
        views=PartyViews(party_ids=parties.ids.copy(), seen=seen, source=source, position_m=views_position, yaw_rad=views_yaw),
    )


def _velocity(
    position_m: NDArrayFloat,
    yaw_rad: NDArrayFloat,
    valid: NDArrayBool,
    timestamps_ns: NDArrayInt,
    speed_mps: NDArrayFloat,
    parties: _Parties,
) -> NDArrayFloat:
    """(T, N, 2): the recorded speed along the heading for objects with a speed at every valid
    frame, finite differences for the others, zero for roadside units."""
    n_parties = parties.ids.size
    speed_mps[:, :n_parties] = parties.speed_mps
    recorded = np.all(np.isfinite(speed_mps) | ~valid, axis=0)  # (N,)
    along = np.nan_to_num(speed_mps)[..., None] * np.stack([np.cos(yaw_rad), np.sin(yaw_rad)], axis=-1)
    differences = finite_difference_velocity(position_m[..., :2], valid, timestamps_ns)
    velocity = np.where(recorded[None, :, None], along, differences)
    velocity[:, :n_parties][:, parties.fixed] = 0.0
    return np.where(valid[..., None], velocity, 0.0)
