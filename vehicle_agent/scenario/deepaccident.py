"""DeepAccident (CARLA V2X accident scenarios) -> unified scenario (`deepaccident:<root>?scenario=<type>/<name>`).

Layout: `<root>/<scenario_type>/<agent>/<sensor>/<scenario>/<scenario>_<NNN>.<ext>` for the five
agents `ego_vehicle, other_vehicle, ego_vehicle_behind, other_vehicle_behind, infrastructure`.
Only two sensors are read: `label` (.txt) and `calib` (.pkl); an agent folder that is absent is
skipped and the others are kept. The frame number is the last `_` field of the file name
(an integer); frames are 10 Hz, so a frame's time is `DATASET_EPOCH_NS + frame * 0.1 s` (the
data has no absolute time). The timeline is every frame any agent has; a frame no agent has
inside it is an error; a frame missing for one agent leaves that agent's own rows and views
invalid there.

Label `.txt`: line 0 is the agent's own `vehicle_speed_x vehicle_speed_y` (not used: its frame
is undocumented, and the agent's own box row carries its velocity); each further line is
`class x y z l w h yaw vx vy ... vehicle_id num_lidar_pts camera_visible`; lines of one token or
none are skipped (as the official converter does). As in the official tools
(tools/data_converter/carla_converter.py and DeepAccident_dataset.py of the DeepAccident
repository), the box is in the agent's LiDAR frame with its centre at (x, y, z) and full sizes
l, w, h; the tools move it into the agent's ego frame with the calib's `lidar_to_ego` and, for
V2X, into the world with `ego_to_world`, both used as stored. The x, y, z of the labels and the
two matrices are taken as they are (the official converter keeps them); only `yaw` and `vy`
still follow CARLA's left-handed convention, so both are negated (as the converter does) before
anything else. A box then goes to the world by `ego_to_world @ lidar_to_ego` of its frame:
centre by the full transform, heading as the yaw of the rotation times Rz(yaw), velocity by the
rotation only. Velocities come from the labels; a NaN velocity (the official dataset class
zeroes them) is replaced by finite differences of the world positions.

Classes: car, van, truck, motorcycle (-> CYCLIST), cyclist, pedestrian; anything else is an
error. Identity across agents is CARLA's world actor id `vehicle_id`; rows with id -1 carry no
identity and are dropped. `vehicle_id == -100` is the agent's own box. The agents' own actor
ids are not in the labels, so they are derived: agent a's actor id is the `vehicle_id` that
other agents' rows most often place within `SAME_ACTOR_M` of a's own box in the same frame
(CARLA boxes are ground truth, so the agent's box as seen by others coincides with its own).
Those rows are then the agent. An agent nobody else lists keeps its own object, id
`AGENT_OBJECT_ID_BASE + its index in AGENTS`; other objects keep their actor id. (The meta
file `<scenario_type>/meta/<scenario>.txt` also lists the four vehicles' ids, but is optional
and not read: the boxes give the same ids.)

The five agents are the IVs (in AGENTS order). The infrastructure has no box of its own: it
becomes a fixed IV (velocity 0, valid in every frame) at the pose of its first calib's
`ego_to_world` (the centre half a pole above its origin), with class CAR and a pole-like
0.5 x 0.5 x 4.0 m box, since the ObjectClass list cannot grow and IVs are never scored as
targets (the class only matters as an occluder for the ray-casting detectors).

The reference box of an object in a frame is the world box of the first agent (in AGENTS
order) that lists it; all agents' boxes are CARLA ground truth, and one that lies more than
`AGREE_M` from the reference is an error (it would mean a wrong frame or handedness). Size:
the median of an object's rows; class: the most frequent. Views (the `dataset` detector):
agent v saw object n at frame t when its label file of frame t lists n with
`num_lidar_pts > 0` or `camera_visible == True`; an agent never sees itself; views.position_m
is None (the agents' boxes are the reference boxes).

The calib .pkl files are unpickled with a restricted unpickler that builds only numpy arrays,
dtypes and builtin containers; anything else is refused (a downloaded pickle can run code).
"""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path

import numpy as np

from vehicle_agent.scenario.conversion import ProgressFn, RawDataError, require_dir, silent
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, PartyViews, Scenario
from vehicle_agent.scenario.tracks import RowIndex, finite_difference_velocity, object_order, rotation_yaw
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

AGENTS = ("ego_vehicle", "other_vehicle", "ego_vehicle_behind", "other_vehicle_behind", "infrastructure")
INFRASTRUCTURE = "infrastructure"
LABEL_DIR = "label"
CALIB_DIR = "calib"
DATASET_EPOCH_NS = 1_600_000_000 * NS_PER_S
FRAME_PERIOD_NS = NS_PER_S // 10  # raw DeepAccident is 10 Hz
OWN_BOX_ID = -100  # the agent's own box in its label file
UNIDENTIFIED_ID = -1  # no actor id: cannot be followed across frames or agents
AGENT_OBJECT_ID_BASE = 1 << 40  # above any CARLA actor id
POLE_SIZE_M = (0.5, 0.5, 4.0)
SAME_ACTOR_M = 1.0  # another agent's box this close to an agent's own box is that agent
AGREE_M = 1.0  # ground-truth boxes of one actor from two agents must agree this well
VIEWS_SOURCE = "DeepAccident: boxes with LiDAR points or visible in a camera of the agent"
LABEL_FIELDS = 13  # class, 7 box fields, vx, vy, vehicle_id, num_lidar_pts, camera_visible

CLASSES: dict[str, ObjectClass] = {
    "car": ObjectClass.CAR,
    "van": ObjectClass.VAN,
    "truck": ObjectClass.TRUCK,
    "motorcycle": ObjectClass.CYCLIST,
    "cyclist": ObjectClass.CYCLIST,
    "pedestrian": ObjectClass.PEDESTRIAN,
}

# What numpy arrays, numpy scalars and plain containers need from a pickle (of any protocol);
# nothing that can run code.
_PICKLE_GLOBALS = frozenset(
    {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),  # arrays under pickle protocol 5
        ("numpy._core.numeric", "_frombuffer"),
        ("_codecs", "encode"),  # bytes under pickle protocol 2 (latin-1 text back to bytes)
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("builtins", "list"),
        ("builtins", "dict"),
        ("builtins", "tuple"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
    }
)


class _ArrayUnpickler(pickle.Unpickler):
    def __init__(self, file: object, path: Path) -> None:
        super().__init__(file)  # type: ignore[arg-type]
        self.path = path

    def find_class(self, module: str, name: str) -> object:
        if (module, name) in _PICKLE_GLOBALS:
            return super().find_class(module, name)
        raise RawDataError(f"{self.path}: the calib pickle refers to {module}.{name}, which is not a numpy array part; refused")


@dataclasses.dataclass(frozen=True, eq=False)
class _Rows:
    """Label rows of all agents, moved into the world (R rows)."""

    agent: NDArrayInt  # index into AGENTS
    frame: NDArrayInt  # frame number
    file: NDArrayInt  # index into the list of label files
    class_name: np.ndarray  # str
    vehicle_id: NDArrayInt
    center_m: NDArrayFloat  # (R, 3) world
    yaw_rad: NDArrayFloat
    size_m: NDArrayFloat  # (R, 3)
    velocity_mps: NDArrayFloat  # (R, 2) world, NaN where the label has none
    visible: NDArrayBool


def available_scenarios(root: Path) -> list[str]:
    """Every `<scenario_type>/<scenario>` under `root` that some agent has labels for."""
    found = {f"{d.parents[2].name}/{d.name}" for agent in AGENTS for d in Path(root).glob(f"*/{agent}/{LABEL_DIR}/*") if d.is_dir()}
    return sorted(found)


def load_deepaccident_scenario(root: Path, scenario: str, progress: ProgressFn = silent) -> Scenario:
    """Convert one DeepAccident scenario into a `Scenario` named "deepaccident:<type>/<name>".

    Args:
        root: the dataset root (holding the `<scenario_type>` folders).
        scenario: `<scenario_type>/<scenario>`, e.g.
            "type1_subtype1_accident/Town04_type001_subtype0001_scenario00003".
        progress: called with each stage and the fraction done.

    Raises:
        FileNotFoundError: the root, the scenario (the message lists the available ones) or a
            calib file is missing.
        RawDataError: a label or calib file is malformed (the message names the file and field).
    """
    root = require_dir(Path(root), "DeepAccident root")
    scenario_type, sep, name = scenario.strip("/").partition("/")
    present = [a for a in AGENTS if sep and name and (root / scenario_type / a / LABEL_DIR / name).is_dir()]
    if not present:
        listing = ", ".join(available_scenarios(root)) or "none"
        raise FileNotFoundError(f"DeepAccident scenario {scenario!r} has no label folder under {root}; available: {listing}")

    progress("reading label and calib files", 0.0)
    files: list[Path] = []
    file_frames: list[int] = []
    parts: list[dict[str, np.ndarray]] = []
    infrastructure_pose: NDArrayFloat | None = None
    for agent in present:
        label_dir = root / scenario_type / agent / LABEL_DIR / name
        for frame, label_path in _frame_numbers(label_dir, name):
            calib_path = root / scenario_type / agent / CALIB_DIR / name / f"{label_path.stem}.pkl"
            lidar_to_world, ego_to_world = _read_calib(calib_path)
            if agent == INFRASTRUCTURE and infrastructure_pose is None:
                infrastructure_pose = ego_to_world
            part = _read_label(label_path, lidar_to_world)
            n_rows = part["vehicle_id"].size
            part |= {"agent": np.full(n_rows, AGENTS.index(agent)), "frame": np.full(n_rows, frame), "file": np.full(n_rows, len(files))}
            files.append(label_path)
            file_frames.append(frame)
            parts.append(part)
    rows = _Rows(**{key: np.concatenate([p[key] for p in parts]) for key in parts[0]})
    # Every file's frame, even one whose file lists no box.
    frame_numbers = np.unique(np.array(file_frames, dtype=np.int64))
    if frame_numbers.size < 2:
        raise RawDataError(f"{root / scenario_type}: scenario {name} needs two or more frames, found {frame_numbers.size}")
    gaps = np.flatnonzero(np.diff(frame_numbers) != 1)
    if gaps.size:
        raise RawDataError(
            f"{root / scenario_type}: no agent has a label file between frames {int(frame_numbers[gaps[0]])} and "
            f"{int(frame_numbers[gaps[0] + 1])} of scenario {name} (the frames must be consecutive at 10 Hz)"
        )

    progress("identifying the agents", 0.4)
    unknown = sorted(set(np.unique(rows.class_name).tolist()) - set(CLASSES))
    if unknown:
        row = int(np.flatnonzero(np.isin(rows.class_name, unknown))[0])
        raise RawDataError(f"{files[rows.file[row]]}: field class has unknown DeepAccident classes {unknown}")
    frame_index = rows.frame - frame_numbers[0]
    object_id, party_ids = _object_ids(rows, frame_index, frame_numbers.size, present, files)
    kept = np.flatnonzero(object_id >= 0)
    others = np.setdiff1d(object_id[kept], party_ids)
    other_rows = kept[np.isin(object_id[kept], others)]
    first_frame = np.full(others.size, frame_numbers.size, dtype=np.int64)
    np.minimum.at(first_frame, np.searchsorted(others, object_id[other_rows]), frame_index[other_rows])
    # The agents first (column v is party v), then the other actors in order of appearance.
    columns = np.concatenate([party_ids, others[object_order(first_frame, others)]])
    sorter = np.argsort(columns)
    obj = sorter[np.searchsorted(columns, object_id[kept], sorter=sorter)]
    twice = RowIndex(frame=rows.file[kept], obj=obj, n_frames=len(files), n_objects=columns.size).duplicates()
    if twice.size:
        row = kept[twice[0]]
        raise RawDataError(f"{files[rows.file[row]]}: field vehicle_id {int(rows.vehicle_id[row])} is on more than one line")

    progress("choosing reference boxes", 0.6)
    index = RowIndex(frame=frame_index[kept], obj=obj, n_frames=frame_numbers.size, n_objects=columns.size)
    # Rows come in AGENTS order, so a cell's first row is the first agent's box of it.
    _, first = np.unique(index.frame * index.n_objects + index.obj, return_index=True)
    reference = RowIndex(frame=index.frame[first], obj=index.obj[first], n_frames=index.n_frames, n_objects=index.n_objects)
    position_m = reference.scatter(rows.center_m[kept[first]])
    off_m = np.linalg.norm(rows.center_m[kept, :2] - position_m[index.frame, index.obj, :2], axis=1)
    if np.any(off_m > AGREE_M):
        row = kept[int(np.argmax(off_m))]
        raise RawDataError(
            f"{files[rows.file[row]]}: the box of vehicle_id {int(rows.vehicle_id[row])} (x, y, z) lies {float(off_m.max()):.2f} m "
            f"from the first agent's box of the same actor in frame {int(rows.frame[row])} (more than {AGREE_M} m)"
        )
    yaw_rad = reference.scatter(rows.yaw_rad[kept[first]])
    label_velocity_mps = reference.scatter(rows.velocity_mps[kept[first]])
    valid = reference.valid()
    size_m = index.median(rows.size_m[kept])
    class_names = np.array(sorted(CLASSES))
    majority = index.majority(np.searchsorted(class_names, rows.class_name[kept]), class_names.size)
    object_class = np.array([int(CLASSES[str(c)]) for c in class_names], dtype=np.int64)[majority]

    progress("placing the infrastructure", 0.8)
    if infrastructure_pose is not None:
        column = present.index(INFRASTRUCTURE)
        position_m[:, column] = infrastructure_pose[:3, 3] + np.array([0.0, 0.0, 0.5 * POLE_SIZE_M[2]])
        yaw_rad[:, column] = rotation_yaw(infrastructure_pose[:3, :3])
        label_velocity_mps[:, column] = 0.0
        valid[:, column] = True
        size_m[column] = POLE_SIZE_M
        object_class[column] = int(ObjectClass.CAR)
    absent = [agent for column, agent in enumerate(present) if not valid[:, column].any()]
    if absent:
        raise RawDataError(
            f"{root / scenario_type / absent[0] / LABEL_DIR / name}: no label file has the agent's own box (vehicle_id -100) "
            "and no other agent lists it"
        )

    progress("deriving velocities", 0.9)
    timestamps_ns = DATASET_EPOCH_NS + frame_numbers * FRAME_PERIOD_NS
    differences_mps = finite_difference_velocity(position_m[..., :2], valid, timestamps_ns)
    velocity_mps = np.where(valid[..., None], np.where(np.isfinite(label_velocity_mps), label_velocity_mps, differences_mps), 0.0)
    party_of_agent = np.full(len(AGENTS), -1, dtype=np.int64)
    party_of_agent[[AGENTS.index(a) for a in present]] = np.arange(len(present))
    party = party_of_agent[rows.agent[kept]]
    looks = rows.visible[kept] & (obj != party)  # an agent never sees itself
    seen = np.zeros((frame_numbers.size, len(present), columns.size), dtype=np.bool_)
    seen[index.frame[looks], party[looks], obj[looks]] = True
    return Scenario(
        name=f"deepaccident:{scenario_type}/{name}",
        timestamps_ns=timestamps_ns.astype(np.int64),
        object_ids=columns.astype(np.int64),
        object_class=object_class.astype(np.int64),
        size_m=np.ascontiguousarray(size_m, dtype=np.float64),
        position_m=np.where(valid[..., None], position_m, 0.0),
        yaw_rad=np.where(valid, yaw_rad, 0.0),
        velocity_mps=velocity_mps,
        valid=valid,
        iv_ids=tuple(int(i) for i in party_ids),
        views=PartyViews(party_ids=party_ids, seen=seen, source=VIEWS_SOURCE),
    )


def _object_ids(
    rows: _Rows, frame_index: NDArrayInt, n_frames: int, present: list[str], files: list[Path]
) -> tuple[NDArrayInt, NDArrayInt]:
    """(R,) object id of every row (-1: dropped) and the (V,) object ids of the present agents.

    An agent's own row (-100) is the agent; its object id is its actor id where other agents'
    rows coincide with its own box (see the module docstring), else AGENT_OBJECT_ID_BASE + its
    index in AGENTS.
    """
    own = rows.vehicle_id == OWN_BOX_ID
    bad = (rows.vehicle_id < 0) & ~own & (rows.vehicle_id != UNIDENTIFIED_ID)
    if np.any(bad):
        row = int(np.flatnonzero(bad)[0])
        raise RawDataError(f"{files[rows.file[row]]}: field vehicle_id is {int(rows.vehicle_id[row])} (negative ids are -100 or -1)")
    infrastructure = AGENTS.index(INFRASTRUCTURE)
    own &= rows.agent != infrastructure  # the infrastructure has no box of its own
    twice = RowIndex(frame=rows.file[own], obj=np.zeros(int(own.sum()), dtype=np.int64), n_frames=len(files), n_objects=1).duplicates()
    if twice.size:
        raise RawDataError(f"{files[rows.file[own][twice[0]]]}: field vehicle_id is -100 (the agent's own box) on more than one line")
    own_xy_m = np.full((n_frames, len(AGENTS), 2), np.nan)
    own_xy_m[frame_index[own], rows.agent[own]] = rows.center_m[own, :2]
    actors = np.flatnonzero(rows.vehicle_id >= 0)
    distance_m = np.linalg.norm(rows.center_m[actors, None, :2] - own_xy_m[frame_index[actors]], axis=-1)  # (R', A)
    coincide = (distance_m < SAME_ACTOR_M) & (rows.agent[actors, None] != np.arange(len(AGENTS)))
    party_ids = []
    for agent in present:
        a = AGENTS.index(agent)
        candidates, counts = np.unique(rows.vehicle_id[actors[coincide[:, a]]], return_counts=True)
        party_ids.append(int(candidates[np.argmax(counts)]) if candidates.size else AGENT_OBJECT_ID_BASE + a)
    if len(set(party_ids)) < len(party_ids):
        raise RawDataError(f"{files[0].parents[2]}: two agents coincide with the boxes of one actor (vehicle_id {party_ids})")
    agent_object = np.full(len(AGENTS), -1, dtype=np.int64)
    agent_object[[AGENTS.index(a) for a in present]] = party_ids
    object_id = np.where(rows.vehicle_id >= 0, rows.vehicle_id, -1)
    object_id[own] = agent_object[rows.agent[own]]
    return object_id.astype(np.int64), np.array(party_ids, dtype=np.int64)


def _frame_numbers(label_dir: Path, name: str) -> list[tuple[int, Path]]:
    """(frame number, label file) of every `<name>_<NNN>.txt` in `label_dir`, by frame."""
    frames: dict[int, Path] = {}
    for path in sorted(label_dir.glob("*.txt")):
        prefix, _, number = path.stem.rpartition("_")
        if prefix != name or not number.isdigit():
            raise RawDataError(f"{path}: file name must be {name}_<frame number>.txt (field frame number)")
        frame = int(number)
        if frame in frames:
            raise RawDataError(f"{path}: frame number {frame} is also the frame of {frames[frame].name}")
        frames[frame] = path
    if not frames:
        raise RawDataError(f"{label_dir}: no label files {name}_<frame number>.txt")
    return sorted(frames.items())


def _read_calib(path: Path) -> tuple[NDArrayFloat, NDArrayFloat]:
    """(lidar_to_world, ego_to_world) 4x4 transforms of one calib .pkl, unpickled safely."""
    if not path.is_file():
        raise FileNotFoundError(f"DeepAccident calib file {path} does not exist")
    try:
        with path.open("rb") as file:
            calib = _ArrayUnpickler(file, path).load()
    except RawDataError:
        raise
    except Exception as error:  # any malformed pickle: truncated, wrong opcodes, ...
        raise RawDataError(f"{path} is not a readable calib pickle: {error}") from error
    if not isinstance(calib, dict):
        raise RawDataError(f"{path}: the calib pickle holds a {type(calib).__name__}, expected a dict")
    matrices = []
    for key in ("lidar_to_ego", "ego_to_world"):
        if key not in calib:
            raise RawDataError(f"{path}: calib lacks field {key}; it has: {', '.join(map(str, calib)) or 'nothing'}")
        try:
            matrix = np.asarray(calib[key], dtype=np.float64)
        except (TypeError, ValueError):
            matrix = np.empty(0)
        if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
            raise RawDataError(f"{path}: calib field {key} must be a finite 4x4 matrix, got shape {matrix.shape}")
        matrices.append(matrix)
    lidar_to_ego, ego_to_world = matrices
    return ego_to_world @ lidar_to_ego, ego_to_world


def _read_label(path: Path, lidar_to_world: NDArrayFloat) -> dict[str, np.ndarray]:
    """The boxes of one label file, moved into the world (see the module docstring)."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise RawDataError(f"{path} is not a readable label file: {error}") from error
    tokens = [line.split() for line in lines[1:]]
    tokens = [t for t in tokens if len(t) > 1]
    short = [i for i, t in enumerate(tokens) if len(t) < LABEL_FIELDS]
    if short:
        raise RawDataError(f"{path}: a box line has {len(tokens[short[0]])} fields, expected {LABEL_FIELDS} or more")
    try:
        numbers = np.array([t[1:10] for t in tokens], dtype=np.float64).reshape(-1, 9)
        ids = np.array([t[-3:-1] for t in tokens], dtype=np.int64).reshape(-1, 2)
    except ValueError as error:
        raise RawDataError(f"{path}: fields x .. vy, vehicle_id and num_lidar_pts must be numbers: {error}") from error
    flags = np.array([t[-1] for t in tokens], dtype=object)
    if not np.all(np.isin(flags, ["True", "False"])):
        raise RawDataError(f"{path}: field camera_visible must be True or False, got {sorted(set(flags.tolist()) - {'True', 'False'})}")
    box = numbers[:, :7]
    if not np.all(np.isfinite(box)):
        raise RawDataError(f"{path}: fields x y z l w h yaw have non-finite values on {int((~np.isfinite(box)).any(axis=1).sum())} line(s)")
    if np.any(box[:, 3:6] <= 0.0):
        raise RawDataError(f"{path}: fields l w h must be positive")
    # CARLA's left-handed yaw and vy, negated as the official converter does.
    yaw_lidar_rad = -box[:, 6]
    velocity_lidar_mps = np.stack([numbers[:, 7], -numbers[:, 8], np.zeros(len(tokens))], axis=1)
    rotation = lidar_to_world[:3, :3]
    cos, sin = np.cos(yaw_lidar_rad), np.sin(yaw_lidar_rad)
    heading = np.zeros((len(tokens), 3, 3))
    heading[:, 0, 0], heading[:, 0, 1], heading[:, 1, 0], heading[:, 1, 1], heading[:, 2, 2] = cos, -sin, sin, cos, 1.0
    return {
        "class_name": np.array([t[0] for t in tokens], dtype=np.str_).reshape(-1),
        "vehicle_id": ids[:, 0],
        "center_m": box[:, :3] @ rotation.T + lidar_to_world[:3, 3],
        "yaw_rad": rotation_yaw(rotation @ heading),
        "size_m": box[:, 3:6],
        "velocity_mps": (velocity_lidar_mps @ rotation.T)[:, :2],
        "visible": (ids[:, 1] > 0) | (flags == "True"),
    }
