"""Self-describing records (JSON header + raw arrays) and the length-prefixed record file."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from vehicle_agent.transport.records import RecordError, RecordWriter, decode_record, encode_record, read_records


def _arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "f64": rng.normal(size=(3, 4, 2)),
        "f32": rng.normal(size=5).astype(np.float32),
        "i64": np.arange(-6, 6, dtype=np.int64).reshape(3, 4),
        "u8": np.array([0, 1, 255], dtype=np.uint8),
        "i16_be": np.array([1, -2, 300], dtype=">i2"),  # byte order is part of the dtype string
        "bool": np.array([[True, False], [False, True]]),
        "empty": np.zeros((0, 3)),
        "empty_int": np.zeros(0, dtype=np.int32),
        "strings": np.array(["iv_0", "iv_12"]),
        "transposed": np.arange(6.0).reshape(2, 3).T,  # non-contiguous input
    }


def _assert_same(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> None:
    assert list(got) == list(want)
    for name, array in want.items():
        assert got[name].dtype == array.dtype, name
        assert got[name].shape == array.shape, name
        np.testing.assert_array_equal(got[name], array, err_msg=name)


def test_round_trip_header_and_arrays() -> None:
    header = {"kind": "forecast", "vehicle": "iv_0", "tick": 12, "nested": {"a": [1, 2.5, None]}}
    arrays = _arrays()
    got_header, got_arrays = decode_record(encode_record(header, arrays))
    assert got_header == header
    _assert_same(got_arrays, arrays)


@pytest.mark.parametrize("arrays", [None, {}], ids=["none", "empty-dict"])
def test_header_only_record(arrays: dict[str, np.ndarray] | None) -> None:
    header, got = decode_record(encode_record({"kind": "done", "n": 3}, arrays))
    assert header == {"kind": "done", "n": 3}
    assert got == {}


def test_zero_dimensional_array_keeps_its_shape() -> None:
    _, got = decode_record(encode_record({}, {"scalar": np.array(3.5)}))
    assert got["scalar"].shape == ()
    assert got["scalar"] == 3.5


def test_record_ending_in_empty_array() -> None:
    arrays = {"a": np.arange(3.0), "z": np.zeros((2, 0), dtype=np.int16)}
    _, got = decode_record(encode_record({}, arrays))
    _assert_same(got, arrays)


def test_writer_and_reader_across_records(tmp_path: Path) -> None:
    path = tmp_path / "iv_0.records"
    records = [encode_record({"i": i}, {"x": np.full((i, 2), float(i))}) for i in range(5)]
    writer = RecordWriter(path)
    for record in records:
        writer.append(record)
    writer.close()
    read = list(read_records(path))
    assert read == records
    for i, record in enumerate(read):
        header, arrays = decode_record(record)
        assert header == {"i": i}
        np.testing.assert_array_equal(arrays["x"], np.full((i, 2), float(i)))


def test_writer_appends_to_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "out.records"
    for i in range(2):  # two writer sessions, as after a collector restart
        writer = RecordWriter(path)
        writer.append(encode_record({"i": i}))
        writer.close()
    assert [decode_record(r)[0]["i"] for r in read_records(path)] == [0, 1]


def test_empty_file_has_no_records(tmp_path: Path) -> None:
    path = tmp_path / "empty.records"
    path.write_bytes(b"")
    assert list(read_records(path)) == []


def test_truncated_tail_yields_only_complete_records(tmp_path: Path) -> None:
    path = tmp_path / "crash.records"
    records = [encode_record({"i": i}, {"v": np.arange(i + 1)}) for i in range(3)]
    writer = RecordWriter(path)
    for record in records:
        writer.append(record)
    writer.close()
    full = path.read_bytes()
    last_start = len(full) - (4 + len(records[-1]))
    # Every cut inside the last framed record (prefix included) drops just that record.
    for cut in range(last_start, len(full)):
        path.write_bytes(full[:cut])
        assert list(read_records(path)) == records[:2], f"cut at {cut}"
    path.write_bytes(full)
    assert list(read_records(path)) == records


@pytest.mark.parametrize(
    "buffer",
    [
        b"",
        b"\x01\x00",
        struct.pack("<I", 100) + b"{}",  # header length overruns the buffer
        struct.pack("<I", 3) + b"{x}",  # not JSON
        struct.pack("<I", 2) + b"\xff\xfe",  # not UTF-8
        struct.pack("<I", 2) + b"{}",  # JSON but no header/arrays keys
        struct.pack("<I", 2) + b"[]",  # JSON of the wrong type
        struct.pack("<I", 15) + b'{"header":{}}  ',  # arrays key missing
    ],
    ids=["empty", "short-prefix", "header-overrun", "not-json", "not-utf8", "missing-keys", "json-list", "no-arrays-key"],
)
def test_corrupt_header_raises_record_error(buffer: bytes) -> None:
    with pytest.raises(RecordError):
        decode_record(buffer)


def test_array_overrunning_record_raises_record_error() -> None:
    record = encode_record({"k": 1}, {"x": np.arange(10, dtype=np.float64)})
    for cut in (1, 8, 79):  # the 80-byte payload is cut short
        with pytest.raises(RecordError, match="overruns"):
            decode_record(record[: len(record) - cut])


def _with_specs(specs: object, payload: bytes = b"") -> bytes:
    head = json.dumps({"header": {}, "arrays": specs}).encode()
    return struct.pack("<I", len(head)) + head + payload


@pytest.mark.parametrize(
    "specs",
    [[["x", "<g8", [1]]], [["x", "<f8"]], "garbage", [["x", "<f8", "ab"]]],
    ids=["unknown-dtype", "spec-not-a-triple", "specs-not-a-list", "shape-not-ints"],
)
def test_corrupt_array_specs_raise_record_error(specs: object) -> None:
    with pytest.raises(RecordError):
        decode_record(_with_specs(specs, b"\x00" * 8))


def test_record_bytes_are_the_header_then_each_arrays_c_order_bytes() -> None:
    arrays = {"t": np.arange(6.0).reshape(2, 3).T, "s": np.array(2.5), "b": np.array([True, False]), "e": np.zeros((0, 2), np.int8)}
    record = encode_record({"k": 1}, arrays)
    (head_len,) = struct.unpack_from("<I", record)
    head = json.loads(record[4 : 4 + head_len])
    assert head["arrays"] == [["t", "<f8", [3, 2]], ["s", "<f8", []], ["b", "|b1", [2]], ["e", "|i1", [0, 2]]]
    assert record[4 + head_len :] == b"".join(np.ascontiguousarray(a).tobytes() for a in arrays.values())
