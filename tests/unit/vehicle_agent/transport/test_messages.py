"""The typed messages between a run's processes: every kind round-trips, and a payload that is
not a valid message is refused with an error that names what is wrong."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vehicle_agent.transport.messages import (
    MESSAGE_TYPES,
    Ack,
    Collaborate,
    DoneRecord,
    Failed,
    Finished,
    ForecastRecord,
    MessageError,
    Receipt,
    Start,
    Stop,
    Tick,
    decode_message,
    encode_message,
    json_fields,
)
from vehicle_agent.transport.records import encode_record


def _forecast(**fields: object) -> ForecastRecord:
    k, h = 3, 4
    values: dict[str, object] = {
        "vehicle": "iv_1",
        "setting": "fusion",
        "tick": 7,
        "gps_ns": 1_700_000_000_123_456_789,
        "frame_index": 7,
        "prediction_time_ns": 1_700_000_000_100_000_000,
        "step_s": 0.1,
        "target_id": np.array([4, 9, 11]),
        "target_class": np.array([0, 1, 0], dtype=np.int8),
        "size_m": np.ones((k, 3), dtype=np.float32),
        "state_xy_m": np.arange(2 * k, dtype=np.float64).reshape(k, 2),
        "yaw_rad": np.zeros(k, dtype=np.float32),
        "mean_xy_m": np.arange(k * h * 2, dtype=np.float32).reshape(k, h, 2),
        "var_xy_m2": np.full((k, h, 2), 0.25, dtype=np.float32),
        "category": np.array([0, 1, 0], dtype=np.int8),
        "pooled": np.array([True, False, True]),
        "gate_open": np.array([True, False, False]),
        "local_mean_xy_m": np.zeros((k, h, 2), dtype=np.float32),
        "local_var_xy_m2": np.ones((k, h, 2), dtype=np.float32),
    }
    values.update(fields)
    return ForecastRecord(**values)  # type: ignore[arg-type]


def _done() -> DoneRecord:
    return DoneRecord(
        vehicle="iv_0", pid=4242, n_forecast_records=20, detections_seen=130, ego_missing_frames=0, collaboration={"fused_l": 3},
        tracking={"mota": 0.8, "tracker": "mot"}, rss_mb=210.5, packets={"sent": 10, "rejected": {}}, runtime_ms={"individual_p50": 1.5},
        callback_errors=0, individual_runtime_ms=np.array([1.0, 2.0]), collaborative_runtime_ms=np.array([2.0, 3.0]),
        sent_bytes=np.array([900, 1100], dtype=np.int32), channel_size_bytes=np.array([900], dtype=np.int32),
        channel_delay_ms=np.array([12.5]), channel_dropped=np.array([False]), channel_out_of_range=np.array([False]),
        channel_sender=np.array(["iv_1"]), channel_sequence=np.array([4]), channel_send_gps_ns=np.array([10]),
        channel_arrival_gps_ns=np.array([30]), channel_used_cycle=np.array([2], dtype=np.int32),
        deadlines={"frames": 200, "missed": 0, "lag_ms_p95": 1.5}, clock={"sync": "gnss", "sync_error_ms_mean": 0.0},
    )  # fmt: skip


EXAMPLES = [
    Tick(12, 1_700_000_001_200_000_000, 1_700_000_001_200_000_000, 1_700_000_001_211_000_000, 10, {"iv_0": 11, "iv_1": -1}),
    Collaborate(12, {"iv_0": 11, "iv_1": -1}),
    Start(1_800_000_000_000_000_000, 1_700_000_000_000_000_000, 1_700_000_020_000_000_000),
    Stop("end_of_run", {"iv_0": 199}, ["iv_3"]),
    Receipt("iv_1", 42, done=True),
    Ack("iv_0", 12, "tick", 11),
    Finished("iv_1", 199, 3),
    Failed("iv_2", "RuntimeError('boom')"),
    _forecast(),
    _done(),
]


def _same(a: object, b: object) -> bool:
    if type(a) is not type(b):
        return False
    for field in dataclasses.fields(a):  # type: ignore[arg-type]
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and x.dtype == y.dtype and np.array_equal(x, y)):
                return False
        elif x != y:
            return False
    return True


def test_every_message_type_has_an_example() -> None:
    assert {type(m) for m in EXAMPLES} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("message", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(message: object) -> None:
    decoded = decode_message(encode_message(message))  # type: ignore[arg-type]
    assert _same(decoded, message)


def test_optional_arrays_are_left_out_and_read_back_as_none() -> None:
    record = _forecast(
        var_xy_m2=None, category=None, pooled=None, gate_open=None, local_mean_xy_m=None, local_var_xy_m2=None, setting="individual"
    )
    decoded = decode_message(encode_message(record), ForecastRecord)
    assert decoded.var_xy_m2 is None and decoded.category is None and decoded.mean_xy_m.shape == (3, 4, 2)


def test_a_final_record_of_an_older_agent_reads_with_not_reported_defaults() -> None:
    decoded = decode_message(encode_record({"kind": "done", "vehicle": "iv_0", "packets": {}}), DoneRecord)
    assert decoded.tracking is None and decoded.rss_mb is None and decoded.callback_errors == 0 and decoded.sent_bytes is None


@pytest.mark.parametrize(
    ("header", "arrays", "match"),
    [
        ({"kind": "tock"}, {}, "unknown message kind 'tock'"),
        ({"type": "tick", "tick": 1}, {}, "unknown message kind None"),
        ({"kind": "tick", "cycle": 1, "capture_gps_ns": 2}, {}, "Tick message lacks field 'start_gps_ns'"),
        (
            {"kind": "ack", "vehicle": "a", "cycle": 1, "stage": "tick", "last_seq": 0, "last_sequence": 0},
            {},
            r"unknown field\(s\) \['last_sequence'\]",
        ),
        ({"kind": "ack", "vehicle": "a", "cycle": "1", "stage": "tick", "last_seq": 0}, {}, "Ack field 'cycle' is '1'"),
        ({"kind": "ack", "vehicle": "a", "cycle": True, "stage": "tick", "last_seq": 0}, {}, "Ack field 'cycle' is True"),
        ({"kind": "collaborate", "cycle": 1, "expected": []}, {}, "Collaborate field 'expected'"),
        ({"kind": "done", "vehicle": "a"}, {"unknown_samples": np.zeros(2)}, r"unknown field\(s\) \['unknown_samples'\]"),
    ],
    ids=["unknown-kind", "no-kind", "missing", "renamed", "string-int", "bool-int", "list-dict", "unknown-array"],
)
def test_bad_messages_are_refused_by_name(header: dict, arrays: dict, match: str) -> None:
    with pytest.raises(MessageError, match=match):
        decode_message(encode_record(header, arrays))


def test_a_payload_that_is_no_record_is_refused() -> None:
    with pytest.raises(MessageError, match="not a message"):
        decode_message(b'{"type": "tick"}')


def test_the_receiver_names_the_kinds_it_accepts() -> None:
    with pytest.raises(MessageError, match="Ack message where Tick or Stop was expected"):
        decode_message(encode_message(Ack("iv_0", 1, "collaborate", 0)), (Tick, Stop))


def test_only_message_types_encode() -> None:
    with pytest.raises(TypeError, match="not a message type"):
        encode_message({"kind": "tick"})  # type: ignore[arg-type]


def test_json_fields_are_the_header_without_the_arrays() -> None:
    done = _done()
    fields = json_fields(done)
    assert fields["vehicle"] == "iv_0" and fields["rss_mb"] == 210.5 and "sent_bytes" not in fields and "kind" not in fields
