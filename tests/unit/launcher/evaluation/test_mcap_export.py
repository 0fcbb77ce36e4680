"""The Foxglove/MCAP export of a run directory, read back with the `mcap` reader.

The run directory is synthetic but real in form: a saved scenario, the agents' saved configs and
collector files written through the project's record writer. The protobuf messages are decoded
with the descriptors the file itself carries (its schema data), as Foxglove does.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from typer.testing import CliRunner

from launcher.cli import app
from launcher.evaluation.mcap_export import (
    FORECAST_Z_M,
    FUSED_L_COLOR,
    FUSED_S_COLOR,
    covariance_steps,
    export_mcap,
)
from vehicle_agent.config import AgentConfig
from vehicle_agent.scenario.model import Scenario
from vehicle_agent.transport.messages import DoneRecord, ForecastRecord, encode_message
from vehicle_agent.transport.records import RecordWriter

T0_NS = 1_700_000_000_000_000_000
DT_NS = 100_000_000
N_FRAMES = 6
H = 8  # forecast steps


def _scenario() -> Scenario:
    """IVs 10 (iv_0) and 11 (iv_1), agent 12 driving +x 20 m ahead of iv_0, agent 13 parked 200 m
    away (out of every range); iv_1 leaves after frame 3."""
    n = 4
    time_s = np.arange(N_FRAMES) * 0.1
    position = np.zeros((N_FRAMES, n, 3))
    position[:, 0, 0] = 5.0 * time_s
    position[:, 1, 1] = 8.0
    position[:, 2, 0] = 20.0 + 10.0 * time_s
    position[:, 2, 2] = 0.75
    position[:, 3] = [200.0, 0.0, 0.0]
    yaw = np.zeros((N_FRAMES, n))
    yaw[:, 2] = 0.3
    valid = np.ones((N_FRAMES, n), dtype=bool)
    valid[4:, 1] = False
    return Scenario(
        name="test:mcap",
        timestamps_ns=T0_NS + np.arange(N_FRAMES, dtype=np.int64) * DT_NS,
        object_ids=np.arange(10, 10 + n, dtype=np.int64),
        object_class=np.array([0, 0, 2, 5], dtype=np.int64),
        size_m=np.array([[4.5, 1.8, 1.5], [4.5, 1.8, 1.5], [8.0, 2.5, 3.0], [0.6, 0.6, 1.8]]),
        position_m=position,
        yaw_rad=yaw,
        velocity_mps=np.zeros((N_FRAMES, n, 2)),
        valid=valid,
        iv_ids=(10, 11),
    )


def _record(vehicle: str, setting: str, tick: int, category: list[int] | None = None) -> ForecastRecord:
    k = 2
    state = np.array([[20.0 + tick, 0.0], [40.0, 5.0]])
    mean = state[:, None, :] + np.arange(1, H + 1)[None, :, None] * np.array([1.0, 0.5])
    var = np.broadcast_to(np.arange(1, H + 1, dtype=np.float32)[None, :, None] * np.float32(0.25), (k, H, 2)).copy()
    fusion = setting == "fusion"
    return ForecastRecord(
        vehicle=vehicle,
        setting=setting,
        tick=tick,
        gps_ns=T0_NS + tick * DT_NS + 30_000_000,
        frame_index=tick,
        prediction_time_ns=0,
        step_s=0.1,
        target_id=np.array([12, 99], dtype=np.int64),
        target_class=np.array([2, 0], dtype=np.int8),
        size_m=np.ones((k, 3), dtype=np.float32),
        state_xy_m=state,
        yaw_rad=np.zeros(k, dtype=np.float32),
        mean_xy_m=mean.astype(np.float32),
        var_xy_m2=var,
        frame_gps_ns=T0_NS + tick * DT_NS,
        category=np.array(category, dtype=np.int8) if fusion and category else None,
        pooled=np.ones(k, dtype=bool) if fusion else None,
    )


PACKETS = {  # what iv_0 received: 4 packets, the third lost
    "channel_sender": np.array(["iv_1"] * 4),
    "channel_sequence": np.arange(4, dtype=np.int64),
    "channel_size_bytes": np.array([300, 310, 320, 330], dtype=np.int32),
    "channel_delay_ms": np.array([5.0, 6.0, -1.0, 7.0]),
    "channel_dropped": np.array([False, False, True, False]),
    "channel_out_of_range": np.zeros(4, dtype=bool),
    "channel_send_gps_ns": T0_NS + np.arange(4, dtype=np.int64) * DT_NS,
    "channel_arrival_gps_ns": np.array([T0_NS + 5_000_000, T0_NS + DT_NS + 6_000_000, -1, T0_NS + 3 * DT_NS + 7_000_000], dtype=np.int64),
    "channel_used_cycle": np.array([1, 2, -1, 4], dtype=np.int32),
}


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    """iv_0: 3 individual and 2 fusion records and a final record with its packet log; iv_1: one
    individual record and no final record (it died)."""
    run = tmp_path / "run"
    for sub in ("configs", "collected"):
        (run / sub).mkdir(parents=True)
    _scenario().save(run / "scenario.npz")
    for vehicle, object_id, peer in (("iv_0", 10, "iv_1"), ("iv_1", 11, "iv_0")):
        AgentConfig("t", vehicle, object_id, str(run / "scenario.npz"), "tcp/127.0.0.1:7447", (peer,)).save(
            run / "configs" / f"{vehicle}.json"
        )
    writer = RecordWriter(run / "collected" / "iv_0.rec")
    for tick in range(3):
        writer.append(encode_message(_record("iv_0", "individual", tick)))
    for tick in (1, 2):
        writer.append(encode_message(_record("iv_0", "fusion", tick, category=[0, 1])))
    writer.append(encode_message(DoneRecord("iv_0", **PACKETS)))
    writer.close()
    writer = RecordWriter(run / "collected" / "iv_1.rec")
    writer.append(encode_message(_record("iv_1", "individual", 0)))
    writer.close()
    metrics = {"scenario": "test:mcap", "vehicles": {"iv_0": {"settings": {"fusion_S": {"ade_m": 0.5, "mr": float("nan")}}}}}
    (run / "metrics.json").write_text(json.dumps(metrics))  # NaN as the scorer may write it
    return run


def _read(path: Path) -> tuple[dict[str, tuple[str, str, str]], list[tuple[str, int, Any]]]:
    """Per topic (message encoding, schema name, schema encoding), and every message in file order
    as (topic, log time, decoded: a protobuf message or the JSON object)."""
    classes: dict[int, Any] = {}
    messages = []
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
        assert summary is not None
        channels = {
            channel.topic: (channel.message_encoding, summary.schemas[channel.schema_id].name, summary.schemas[channel.schema_id].encoding)
            for channel in summary.channels.values()
        }
        stream.seek(0)
        for schema, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            assert schema is not None
            if channel.message_encoding == "json":
                messages.append((channel.topic, message.log_time, json.loads(message.data)))
                continue
            if schema.id not in classes:
                pool = descriptor_pool.DescriptorPool()
                for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(file)
                classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            messages.append((channel.topic, message.log_time, classes[schema.id].FromString(message.data)))
    return channels, messages


def _ns(stamp: Any) -> int:
    return int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)


def test_export_round_trips_through_the_mcap_reader(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    summary = export_mcap(run_dir, out)
    channels, messages = _read(out)

    scene = ("protobuf", "foxglove.SceneUpdate", "protobuf")
    expected_channels = {
        "/tf": ("protobuf", "foxglove.FrameTransforms", "protobuf"),
        "/iv_0/ground_truth": scene,
        "/iv_0/individual": scene,
        "/iv_0/fusion": scene,
        "/iv_0/forecasts": ("json", "forecast record", "jsonschema"),
        "/iv_0/packets": ("json", "received V2V packet", "jsonschema"),
        "/iv_1/ground_truth": scene,
        "/iv_1/individual": scene,
        "/iv_1/forecasts": ("json", "forecast record", "jsonschema"),
        "/metrics": ("json", "the run's metrics.json", "jsonschema"),
    }  # iv_1 has no fusion records and, without a final record, no packets: channels without messages are not written
    assert channels == expected_channels
    counts = {topic: sum(1 for t, _, _ in messages if t == topic) for topic in channels}
    assert counts == {
        "/tf": N_FRAMES,  # iv_0 is present in every frame
        "/iv_0/ground_truth": N_FRAMES,
        "/iv_0/individual": 3,
        "/iv_0/fusion": 2,
        "/iv_0/forecasts": 5,
        "/iv_0/packets": 4,
        "/iv_1/ground_truth": 4,  # frames 0-3
        "/iv_1/individual": 1,
        "/iv_1/forecasts": 1,
        "/metrics": 1,
    }
    assert {topic: n for topic, n in summary.messages.items() if n} == counts
    assert summary.messages["/iv_1/packets"] == summary.messages["/iv_1/fusion"] == 0
    assert any("iv_1 has no final record" in note for note in summary.notes)
    assert summary.size_bytes == out.stat().st_size
    times = [log_time for _, log_time, _ in messages]
    assert times == sorted(times)  # written in log-time order


def test_ground_truth_boxes_and_transforms_are_the_scenarios(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    export_mcap(run_dir, out)
    _, messages = _read(out)
    scenario = _scenario()
    frame = 2
    gps_ns = int(scenario.timestamps_ns[frame])
    (update,) = [m for topic, t, m in messages if topic == "/iv_0/ground_truth" and t == gps_ns]
    assert [deletion.type for deletion in update.deletions] == [1]  # ALL: what the last frame showed goes
    entities = {entity.id: entity for entity in update.entities}
    assert sorted(entities) == ["gt/10", "gt/11", "gt/12"]  # 13 is 200 m away: out of the 50 m range
    truck = entities["gt/12"]
    assert truck.frame_id == "world" and _ns(truck.timestamp) == gps_ns
    (cube,) = truck.cubes
    position = cube.pose.position
    np.testing.assert_allclose([position.x, position.y, position.z], scenario.position_m[frame, 2])
    np.testing.assert_allclose([cube.size.x, cube.size.y, cube.size.z], scenario.size_m[2])
    q = cube.pose.orientation
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], [0.0, 0.0, np.sin(0.15), np.cos(0.15)])
    assert {pair.key: pair.value for pair in truck.metadata} == {"object_id": "12", "class": "truck"}
    assert entities["gt/10"].cubes[0].color != entities["gt/11"].cubes[0].color != truck.cubes[0].color  # ego, IV, agent

    transforms = [m for topic, _, m in messages if topic == "/tf"]
    assert [len(m.transforms) for m in transforms] == [2, 2, 2, 2, 1, 1]  # iv_1 leaves after frame 3
    tf = {t.child_frame_id: t for t in transforms[frame].transforms}
    assert set(tf) == {"iv_0", "iv_1"} and tf["iv_0"].parent_frame_id == "world"
    np.testing.assert_allclose([tf["iv_0"].translation.x, tf["iv_0"].translation.y], scenario.position_m[frame, 0, :2])


def test_forecasts_covariance_and_packets(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    export_mcap(run_dir, out, vehicles=["iv_0"])
    channels, messages = _read(out)
    assert not any(topic.startswith("/iv_1/") for topic in channels)  # only the chosen vehicle
    record = _record("iv_0", "fusion", 1, category=[0, 1])
    (update,) = [m for topic, t, m in messages if topic == "/iv_0/fusion" and t == record.gps_ns]
    entities = {entity.id: entity for entity in update.entities}
    assert sorted(entities) == ["fusion/12", "fusion/99"]
    local, shared = entities["fusion/12"], entities["fusion/99"]
    assert {p.key: p.value for p in shared.metadata}["category"] == "S"
    colors = [(c.r, c.g, c.b, c.a) for c in (local.lines[0].color, shared.lines[0].color)]
    np.testing.assert_allclose(colors, [FUSED_L_COLOR, FUSED_S_COLOR])
    points = np.array([[p.x, p.y, p.z] for p in shared.lines[0].points])
    expected = np.vstack([record.state_xy_m[1], record.mean_xy_m[1]])
    np.testing.assert_allclose(points[:, :2], expected, atol=1e-5)
    np.testing.assert_allclose(points[:, 2], FORECAST_Z_M)
    steps = covariance_steps(H)
    assert steps == [1, 3, 5, 7]
    sizes = np.array([[s.size.x, s.size.y] for s in shared.spheres])
    np.testing.assert_allclose(sizes, 4.0 * np.sqrt(record.var_xy_m2[1, steps]), rtol=1e-6)  # 2-sigma diameters
    centres = np.array([[s.pose.position.x, s.pose.position.y] for s in shared.spheres])
    np.testing.assert_allclose(centres, record.mean_xy_m[1, steps], atol=1e-5)

    forecasts = [m for topic, _, m in messages if topic == "/iv_0/forecasts"]
    fusion_summaries = [m for m in forecasts if m["setting"] == "fusion"]
    assert [(m["tick"], m["n_targets"], m["n_category_s"], m["horizon_steps"]) for m in fusion_summaries] == [(1, 2, 1, H), (2, 2, 1, H)]

    packets = [(t, m) for topic, t, m in messages if topic == "/iv_0/packets"]
    assert [m["size_bytes"] for _, m in packets] == [300, 310, 320, 330]
    lost_time, lost = next((t, m) for t, m in packets if m["dropped"])
    assert lost["sequence"] == 2 and lost["arrival_gps_ns"] == -1 and lost_time == PACKETS["channel_send_gps_ns"][2]
    assert [t for t, m in packets if not m["dropped"]] == [t for t in PACKETS["channel_arrival_gps_ns"].tolist() if t >= 0]
    (metrics,) = [m for topic, _, m in messages if topic == "/metrics"]
    assert metrics["scenario"] == "test:mcap"
    assert metrics["vehicles"]["iv_0"]["settings"]["fusion_S"] == {"ade_m": 0.5, "mr": None}  # JSON has no NaN


def test_covariance_steps_cover_the_horizon() -> None:
    assert covariance_steps(0) == []
    assert covariance_steps(1) == [0]
    assert covariance_steps(30) == [7, 14, 22, 29]


def test_cli_export_and_its_refusals(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli.mcap"
    runner = CliRunner()
    result = runner.invoke(app, ["export", str(run_dir), "--mcap", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert f"wrote {out}" in result.output and "/iv_0/packets: 4" in result.output
    again = runner.invoke(app, ["export", str(run_dir), "--mcap", str(out), "--no-progress"])
    assert again.exit_code == 1 and "exists" in again.output  # never overwritten unless asked
    assert runner.invoke(app, ["export", str(run_dir), "--mcap", str(out), "--overwrite", "--no-progress"]).exit_code == 0
    assert sorted(path.name for path in tmp_path.glob("cli.mcap*")) == ["cli.mcap"]  # no partial file left
    unknown = runner.invoke(app, ["export", str(run_dir), "--mcap", str(tmp_path / "x.mcap"), "--vehicle", "iv_7", "--no-progress"])
    assert unknown.exit_code == 2 and "iv_7" in unknown.output
    (run_dir / "scenario.npz").unlink()
    broken = runner.invoke(app, ["export", str(run_dir), "--mcap", str(tmp_path / "y.mcap"), "--no-progress"])
    assert broken.exit_code == 2 and "scenario.npz" in broken.output
