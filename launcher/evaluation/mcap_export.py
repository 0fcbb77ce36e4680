"""Export a run directory as one MCAP file for Foxglove: every vehicle's world, forecasts and packets over time.

Foxglove's 3D panel replays what a vehicle saw and predicted next to the ground truth, its Plot
and Raw Messages panels the packets' metadata; MCAP is the format it opens directly. The file is
written with the Foxglove SDK (foxglove-sdk): its well-known schemas (protobuf) for the scene
and the transforms, JSON for the rest. Topics, for each exported vehicle V (its `vehicle_id`):

    /tf              FrameTransforms per scenario frame: world -> V (its box centre and heading) for
                     every exported vehicle present in that frame
    /V/ground_truth  SceneUpdate per scenario frame V is present in: the boxes of the objects within
                     its perception range, V itself and the other IVs in their own colours
    /V/individual    SceneUpdate per individual record: V's own forecasts as line strips from each
                     target's current state through its predicted means
    /V/fusion        SceneUpdate per fusion record: the fused forecasts, Category L and S nodes in
                     their own colours, with their 2-sigma ellipses as flat ellipsoids at a few steps
    /V/forecasts     JSON per forecast record: setting, tick, number of targets (and of S nodes)
    /V/packets       JSON per packet V received: sender, sequence, size, delay, dropped, out of
                     range, the cycle that used it (from its final record)
    /metrics         JSON, once at the run's first time: the run's metrics.json

Each SceneUpdate first deletes everything its topic showed, so an agent that left the range or
a track that ended disappears. Message log times (and the entities' timestamps) are GPS times in
ns: the scenario frame's timestamp, the record's `gps_ns` (when it was published), the packet's
arrival (its send time where it was lost). Messages are written in log-time order.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from launcher.evaluation.evaluate import VehicleOutputs, load_vehicle_outputs
from vehicle_agent.config import AgentConfig
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, Scenario
from vehicle_agent.transport.messages import DoneRecord, ForecastRecord
from vehicle_agent.typing import NDArrayFloat

WORLD_FRAME = "world"
FORECAST_Z_M = 0.2  # forecast lines and ellipses lie just above the ground (records carry no height)
LINE_THICKNESS_M = 0.15
ELLIPSE_THICKNESS_M = 0.05
COVARIANCE_STEPS = 4  # 2-sigma ellipses at this many steps of a forecast, evenly over its horizon, the last included
CATEGORY_S = 1  # fusion records' node category (vehicle_agent.collaboration.prediction_map.Category): 0 L, 1 S

# RGBA
EGO_COLOR = (0.15, 0.85, 0.25, 0.85)
IV_COLOR = (0.2, 0.45, 1.0, 0.7)
AGENT_COLOR = (0.75, 0.75, 0.75, 0.55)
INDIVIDUAL_COLOR = (1.0, 0.6, 0.0, 1.0)
FUSED_L_COLOR = (0.0, 0.85, 0.95, 1.0)
FUSED_S_COLOR = (0.95, 0.2, 0.8, 1.0)
ELLIPSE_ALPHA = 0.25

_PACKET_SCHEMA = {
    "type": "object",
    "title": "received V2V packet",
    "properties": {
        "sender": {"type": "string"},
        "sequence": {"type": "integer"},
        "size_bytes": {"type": "integer"},
        "delay_ms": {"type": "number", "description": "negative where the packet was lost"},
        "dropped": {"type": "boolean"},
        "out_of_range": {"type": "boolean"},
        "send_gps_ns": {"type": "integer"},
        "arrival_gps_ns": {"type": "integer", "description": "-1 where the packet was lost"},
        "used_cycle": {"type": "integer", "description": "the receiver's cycle that used it; -1: none"},
    },
}
_FORECAST_SCHEMA = {
    "type": "object",
    "title": "forecast record",
    "properties": {
        "setting": {"type": "string"},
        "tick": {"type": "integer"},
        "n_targets": {"type": "integer"},
        "n_category_s": {"type": "integer", "description": "fusion records: targets known from shares only"},
        "horizon_steps": {"type": "integer"},
        "step_s": {"type": "number"},
        "frame_gps_ns": {"type": "integer", "description": "the sensor frame's capture time (-1: not recorded)"},
    },
}
_METRICS_SCHEMA = {"type": "object", "title": "the run's metrics.json"}


@dataclasses.dataclass(frozen=True)
class ExportSummary:
    """What an export wrote: messages per topic, the file's size and how long it took."""

    path: Path
    vehicles: tuple[str, ...]
    messages: dict[str, int]
    size_bytes: int
    seconds: float
    notes: tuple[str, ...] = ()  # what could not be exported (e.g. no final record: no packets)


@dataclasses.dataclass(frozen=True)
class _Event:
    log_time_ns: int
    topic: str
    message: Any


def run_vehicles(run_dir: Path) -> list[str]:
    """The vehicles of a run directory that have collected records, in natural order (iv_2 before iv_10)."""
    collected = Path(run_dir) / "collected"
    names = [path.stem for path in collected.glob("*.rec")] if collected.is_dir() else []
    return sorted(names, key=lambda name: [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)])


def export_mcap(
    run_dir: Path,
    out_path: Path,
    vehicles: Sequence[str] | None = None,
    overwrite: bool = False,
    progress: Callable[[str, float], None] | None = None,
) -> ExportSummary:
    """Write the run in `run_dir` to the MCAP file `out_path` (see the module docstring); `vehicles`:
    the ones to export (default: every vehicle with collected records); `progress(stage, fraction)`
    hears how far it is. ValueError names what the directory lacks; FileExistsError for an existing
    `out_path` unless `overwrite` (which replaces it only once the new file is complete). A
    comparison run (`run --netem a,b`) is refused with the list of its runs, one per profile."""
    import foxglove

    started = time.perf_counter()
    report = progress or (lambda stage, done: None)
    run_dir, out_path = Path(run_dir), Path(out_path)
    scenario_path = run_dir / "scenario.npz"
    if not scenario_path.is_file():
        runs = sorted(str(sub) for sub in run_dir.iterdir() if (sub / "scenario.npz").is_file()) if run_dir.is_dir() else []
        if runs:  # a comparison of channel profiles: one run per profile below it
            raise ValueError(f"{run_dir} holds several runs (a channel-profile comparison): export one of {runs}")
        raise ValueError(f"{run_dir} is not a run directory: it has no scenario.npz")
    available = run_vehicles(run_dir)
    if not available:
        raise ValueError(f"{run_dir}/collected holds no vehicle's records (<vehicle>.rec): nothing to export")
    chosen = list(dict.fromkeys(vehicles)) if vehicles else available
    unknown = [vehicle for vehicle in chosen if vehicle not in available]
    if unknown:
        raise ValueError(f"{run_dir} has no records of vehicle(s) {unknown}; it has {available}")
    missing = [vehicle for vehicle in chosen if not (run_dir / "configs" / f"{vehicle}.json").is_file()]
    if missing:
        raise ValueError(f"{run_dir}/configs has no config of {missing}")
    if out_path.exists() and not overwrite:
        raise FileExistsError(f"{out_path} exists; choose another file or pass --overwrite")
    if out_path.suffix.lower() != ".mcap":
        raise ValueError(f"{out_path}: the export file must end in .mcap")

    report("reading the run", 0.0)
    scenario = Scenario.load(scenario_path)
    if int(scenario.timestamps_ns[0]) < 0:
        raise ValueError(
            f"scenario {scenario.name!r} starts at a negative GPS time ({int(scenario.timestamps_ns[0])} ns): MCAP times are unsigned"
        )
    configs = {vehicle: AgentConfig.load(run_dir / "configs" / f"{vehicle}.json") for vehicle in chosen}
    outputs = {vehicle: load_vehicle_outputs(run_dir / "collected" / f"{vehicle}.rec") for vehicle in chosen}
    metrics_path = run_dir / "metrics.json"
    metrics = _finite(json.loads(metrics_path.read_text())) if metrics_path.is_file() else None

    events: list[_Event] = list(_transform_events(scenario, configs))
    notes: list[str] = []
    for number, vehicle in enumerate(chosen):
        report(f"building {vehicle}", (number + 0.5) / (len(chosen) + 1))
        events += _ground_truth_events(scenario, configs[vehicle])
        events += _forecast_events(vehicle, outputs[vehicle])
        packets, note = _packet_events(vehicle, outputs[vehicle].done)
        events += packets
        if note:
            notes.append(note)
    if metrics is not None:
        events.append(_Event(int(scenario.timestamps_ns[0]), "/metrics", metrics))
    else:
        notes.append(f"{metrics_path} does not exist (the run was never scored: `launch-scenario score`): no /metrics")
    events.sort(key=lambda event: event.log_time_ns)  # stable: a frame's messages keep their order

    report("writing", len(chosen) / (len(chosen) + 1))
    partial = out_path.with_name(out_path.name + ".partial")  # an existing file stays until the new one is complete
    try:
        counts = _write(partial, events, chosen, foxglove)
        os.replace(partial, out_path)
    finally:
        partial.unlink(missing_ok=True)
    report("done", 1.0)
    return ExportSummary(
        path=out_path,
        vehicles=tuple(chosen),
        messages=counts,
        size_bytes=out_path.stat().st_size,
        seconds=time.perf_counter() - started,
        notes=tuple(notes),
    )


def _write(out_path: Path, events: list[_Event], vehicles: list[str], foxglove: Any) -> dict[str, int]:
    """Log `events` to a fresh MCAP file through a context of its own (no global channels)."""
    from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel

    context = foxglove.Context()
    with foxglove.open_mcap(out_path, allow_overwrite=True, context=context):
        channels: dict[str, Any] = {"/tf": FrameTransformsChannel("/tf", context=context)}
        for vehicle in vehicles:
            for layer in ("ground_truth", "individual", "fusion"):
                topic = f"/{vehicle}/{layer}"
                channels[topic] = SceneUpdateChannel(topic, context=context)
            channels[f"/{vehicle}/forecasts"] = foxglove.Channel(f"/{vehicle}/forecasts", schema=_FORECAST_SCHEMA, context=context)
            channels[f"/{vehicle}/packets"] = foxglove.Channel(f"/{vehicle}/packets", schema=_PACKET_SCHEMA, context=context)
        channels["/metrics"] = foxglove.Channel("/metrics", schema=_METRICS_SCHEMA, context=context)
        counts = dict.fromkeys(channels, 0)  # a channel without messages is not in the file: say so with its 0
        for event in events:
            channels[event.topic].log(event.message, log_time=event.log_time_ns)
            counts[event.topic] += 1
    return counts


def _finite(value: Any) -> Any:
    """`value` with every NaN or infinity as None (null): JSON has no NaN, and Foxglove rejects it."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_finite(item) for item in value]
    return value


# --- message builders ---------------------------------------------------------------------------


def _timestamp(gps_ns: int) -> Any:
    from foxglove.messages import Timestamp

    seconds, nanoseconds = divmod(int(gps_ns), NS_PER_S)
    return Timestamp(seconds, nanoseconds)


def _color(rgba: tuple[float, float, float, float], alpha: float | None = None) -> Any:
    from foxglove.messages import Color

    r, g, b, a = rgba
    return Color(r=r, g=g, b=b, a=a if alpha is None else alpha)


def _class_name(value: int) -> str:
    """An ObjectClass's name ("car"); the number itself for a value outside it (a record of a newer agent)."""
    try:
        return ObjectClass(value).name.lower()
    except ValueError:
        return str(value)


def _yaw_quaternions(yaw_rad: NDArrayFloat) -> list[Any]:
    from foxglove.messages import Quaternion

    half = 0.5 * np.asarray(yaw_rad, dtype=np.float64)
    return [Quaternion(x=0.0, y=0.0, z=z, w=w) for z, w in zip(np.sin(half).tolist(), np.cos(half).tolist(), strict=True)]


def _transform_events(scenario: Scenario, configs: dict[str, AgentConfig]) -> list[_Event]:
    """/tf: per scenario frame, world -> every exported vehicle present then."""
    from foxglove.messages import FrameTransform, FrameTransforms, Vector3

    columns = np.array([scenario.index_of(config.object_id) for config in configs.values()], dtype=np.int64)
    names = list(configs)
    events = []
    for frame in np.flatnonzero(scenario.valid[:, columns].any(axis=1)).tolist():
        gps_ns = int(scenario.timestamps_ns[frame])
        present = np.flatnonzero(scenario.valid[frame, columns])
        positions = scenario.position_m[frame, columns[present]].tolist()
        rotations = _yaw_quaternions(scenario.yaw_rad[frame, columns[present]])
        stamp = _timestamp(gps_ns)
        transforms = [
            FrameTransform(
                timestamp=stamp,
                parent_frame_id=WORLD_FRAME,
                child_frame_id=names[index],
                translation=Vector3(x=x, y=y, z=z),
                rotation=rotation,
            )
            for index, (x, y, z), rotation in zip(present.tolist(), positions, rotations, strict=True)
        ]
        events.append(_Event(gps_ns, "/tf", FrameTransforms(transforms=transforms)))
    return events


def _clear(stamp: Any) -> Any:
    """The deletion of everything the topic showed before `stamp`."""
    from foxglove.messages import SceneEntityDeletion, SceneEntityDeletionType

    return SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletionType.All)


def _ground_truth_events(scenario: Scenario, config: AgentConfig) -> list[_Event]:
    """/V/ground_truth: per frame the vehicle is present in, the boxes within its perception range."""
    from foxglove.messages import CubePrimitive, KeyValuePair, Pose, SceneEntity, SceneUpdate, Vector3

    ego = scenario.index_of(config.object_id)
    topic = f"/{config.vehicle_id}/ground_truth"
    distance_m = np.linalg.norm(scenario.xy - scenario.xy[:, ego : ego + 1], axis=2)  # (T, N); NaN where invalid
    shown = scenario.valid & scenario.valid[:, ego : ego + 1] & (distance_m <= config.perception.range_m)
    is_iv = scenario.is_iv
    sizes = [Vector3(x=length, y=width, z=height) for length, width, height in scenario.size_m.tolist()]
    colors = [_color(EGO_COLOR if n == ego else IV_COLOR if iv else AGENT_COLOR) for n, iv in enumerate(is_iv.tolist())]
    labels = [
        [KeyValuePair(key="object_id", value=str(object_id)), KeyValuePair(key="class", value=_class_name(cls))]
        for object_id, cls in zip(scenario.object_ids.tolist(), scenario.object_class.tolist(), strict=True)
    ]
    ids = [f"gt/{object_id}" for object_id in scenario.object_ids.tolist()]
    events = []
    for frame in np.flatnonzero(shown[:, ego]).tolist():
        gps_ns = int(scenario.timestamps_ns[frame])
        objects = np.flatnonzero(shown[frame])
        stamp = _timestamp(gps_ns)
        rotations = _yaw_quaternions(scenario.yaw_rad[frame, objects])
        entities = [
            SceneEntity(
                timestamp=stamp,
                frame_id=WORLD_FRAME,
                id=ids[n],
                metadata=labels[n],
                cubes=[CubePrimitive(pose=Pose(position=Vector3(x=x, y=y, z=z), orientation=rotation), size=sizes[n], color=colors[n])],
            )
            for n, (x, y, z), rotation in zip(objects.tolist(), scenario.position_m[frame, objects].tolist(), rotations, strict=True)
        ]
        events.append(_Event(gps_ns, topic, SceneUpdate(deletions=[_clear(stamp)], entities=entities)))
    return events


def covariance_steps(n_steps: int) -> list[int]:
    """The forecast steps (0-based) that get a 2-sigma ellipse: COVARIANCE_STEPS evenly over the horizon, the last included."""
    if n_steps <= 0:
        return []
    quarters = np.ceil(np.arange(1, COVARIANCE_STEPS + 1) * n_steps / COVARIANCE_STEPS).astype(np.int64) - 1
    return sorted(set(np.clip(quarters, 0, n_steps - 1).tolist()))


def _forecast_events(vehicle: str, outputs: VehicleOutputs) -> list[_Event]:
    """/V/individual and /V/fusion (SceneUpdates) and /V/forecasts (JSON), one each per record."""
    events = []
    for setting, records in outputs.forecasts.items():
        if setting not in ("individual", "fusion"):
            continue
        topic = f"/{vehicle}/{setting}"
        for record in records:
            events.append(_Event(int(record.gps_ns), topic, _forecast_update(record)))
            category = record.category
            n_s = int(np.count_nonzero(category == CATEGORY_S)) if category is not None else 0
            summary = {
                "setting": setting,
                "tick": int(record.tick),
                "n_targets": int(record.target_id.shape[0]),
                "n_category_s": n_s,
                "horizon_steps": int(record.mean_xy_m.shape[1]),
                "step_s": float(record.step_s),
                "frame_gps_ns": int(record.frame_gps_ns) if record.frame_gps_ns is not None else -1,
            }
            events.append(_Event(int(record.gps_ns), f"/{vehicle}/forecasts", summary))
    return events


def _forecast_update(record: ForecastRecord) -> Any:
    """One record's forecasts: per target an entity with its line strip (current state, then the
    means) and, where the record has variances, flat 2-sigma ellipsoids at `covariance_steps`."""
    from foxglove.messages import (
        KeyValuePair,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        Pose,
        SceneEntity,
        SceneUpdate,
        SpherePrimitive,
        Vector3,
    )

    stamp = _timestamp(int(record.gps_ns))
    n_targets, n_steps = record.mean_xy_m.shape[:2]
    # (K, H + 1, 2): from the state the forecast starts at through its means
    paths = np.concatenate([np.asarray(record.state_xy_m, np.float64)[:, None, :], np.asarray(record.mean_xy_m, np.float64)], axis=1)
    steps = covariance_steps(n_steps)
    if record.var_xy_m2 is not None and steps:
        # a 2-sigma ellipse of the axis-aligned Gaussian: diameters 2 * 2 sigma per axis
        diameters_m = (4.0 * np.sqrt(np.clip(np.asarray(record.var_xy_m2, np.float64)[:, steps], 0.0, None))).tolist()
        centres_m = np.asarray(record.mean_xy_m, np.float64)[:, steps].tolist()
    else:
        diameters_m, centres_m = [[] for _ in range(n_targets)], [[] for _ in range(n_targets)]
    category = record.category.tolist() if record.category is not None else [0] * n_targets
    if record.setting == "fusion":
        line_colors = [_color(FUSED_S_COLOR if c == CATEGORY_S else FUSED_L_COLOR) for c in category]
        ellipse_colors = [_color(FUSED_S_COLOR if c == CATEGORY_S else FUSED_L_COLOR, ELLIPSE_ALPHA) for c in category]
    else:
        line_colors = [_color(INDIVIDUAL_COLOR)] * n_targets
        ellipse_colors = [_color(INDIVIDUAL_COLOR, ELLIPSE_ALPHA)] * n_targets
    level = _yaw_quaternions(np.zeros(1))[0]
    identity = Pose(position=Vector3(), orientation=level)
    entities = []
    for k, (target_id, cls, path) in enumerate(zip(record.target_id.tolist(), record.target_class.tolist(), paths.tolist(), strict=True)):
        metadata = [
            KeyValuePair(key="target_id", value=str(target_id)),
            KeyValuePair(key="class", value=_class_name(cls)),
        ]
        if record.setting == "fusion":
            metadata.append(KeyValuePair(key="category", value="S" if category[k] == CATEGORY_S else "L"))
        line = LinePrimitive(
            type=LinePrimitiveLineType.LineStrip,
            pose=identity,
            thickness=LINE_THICKNESS_M,
            points=[Point3(x=x, y=y, z=FORECAST_Z_M) for x, y in path],
            color=line_colors[k],
        )
        ellipses = [
            SpherePrimitive(
                pose=Pose(position=Vector3(x=cx, y=cy, z=FORECAST_Z_M), orientation=level),
                size=Vector3(x=dx, y=dy, z=ELLIPSE_THICKNESS_M),
                color=ellipse_colors[k],
            )
            for (cx, cy), (dx, dy) in zip(centres_m[k], diameters_m[k], strict=True)
        ]
        entities.append(
            SceneEntity(
                timestamp=stamp, frame_id=WORLD_FRAME, id=f"{record.setting}/{target_id}", metadata=metadata, lines=[line], spheres=ellipses
            )
        )
    return SceneUpdate(deletions=[_clear(stamp)], entities=entities)


def _packet_events(vehicle: str, done: DoneRecord | None) -> tuple[list[_Event], str | None]:
    """/V/packets: one JSON message per packet the vehicle received, at its arrival (its send time
    where lost); a note instead when its final record has no per-packet log."""
    if done is None:
        return [], f"{vehicle} has no final record (it died or the run was cut): no /{vehicle}/packets"
    columns = {
        "sender": done.channel_sender,
        "sequence": done.channel_sequence,
        "size_bytes": done.channel_size_bytes,
        "delay_ms": done.channel_delay_ms,
        "dropped": done.channel_dropped,
        "out_of_range": done.channel_out_of_range,
        "send_gps_ns": done.channel_send_gps_ns,
        "arrival_gps_ns": done.channel_arrival_gps_ns,
        "used_cycle": done.channel_used_cycle,
    }
    absent = [name for name, values in columns.items() if values is None]
    if absent:
        return [], f"{vehicle}'s final record lacks the packet log's {absent} (an older agent): no /{vehicle}/packets"
    lengths = {np.asarray(values).shape[0] for values in columns.values()}
    if len(lengths) != 1:
        raise ValueError(f"{vehicle}'s final record has packet-log arrays of different lengths {sorted(lengths)}")
    send_ns = np.asarray(done.channel_send_gps_ns, dtype=np.int64)
    arrival_ns = np.asarray(done.channel_arrival_gps_ns, dtype=np.int64)
    log_ns = np.where(arrival_ns >= 0, arrival_ns, send_ns)
    converters: dict[str, Callable[[Any], Any]] = {
        "sender": str,
        "sequence": int,
        "size_bytes": int,
        "delay_ms": float,
        "dropped": bool,
        "out_of_range": bool,
        "send_gps_ns": int,
        "arrival_gps_ns": int,
        "used_cycle": int,
    }
    as_lists = {name: [converters[name](value) for value in np.asarray(values).tolist()] for name, values in columns.items()}
    names = list(as_lists)
    rows = zip(*as_lists.values(), strict=True)
    topic = f"/{vehicle}/packets"
    return [_Event(int(t), topic, dict(zip(names, row, strict=True))) for t, row in zip(log_ns.tolist(), rows, strict=True)], None
