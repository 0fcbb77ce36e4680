"""The collector's storage without Zenoh: each numbered record once and in order, receipts that
say what is stored, and a restart that reads back its files (a torn last record cut off)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from launcher.collector import Collector, CollectorConfig
from vehicle_agent.transport.messages import DoneRecord, ForecastRecord, encode_message
from vehicle_agent.transport.records import read_records


def _record(index: int, vehicle: str = "iv_0") -> bytes:
    k, h = 2, 3
    record = ForecastRecord(
        vehicle=vehicle,
        setting="individual",
        tick=index,
        gps_ns=index * 100_000_000,
        frame_index=index,
        prediction_time_ns=index * 100_000_000,
        step_s=0.1,
        target_id=np.arange(k),
        target_class=np.zeros(k, dtype=np.int8),
        size_m=np.ones((k, 3), dtype=np.float32),
        state_xy_m=np.zeros((k, 2)),
        yaw_rad=np.zeros(k, dtype=np.float32),
        mean_xy_m=np.zeros((k, h, 2), dtype=np.float32),
        index=index,
    )
    return encode_message(record)


def _collector(tmp_path: Path) -> Collector:
    return Collector(CollectorConfig("r1", "tcp/127.0.0.1:1", ("iv_0",), str(tmp_path / "collected")))


def test_each_record_is_stored_once_in_order(tmp_path: Path) -> None:
    collector = _collector(tmp_path)
    for index in (0, 1, 3, 1, 2, 3):  # 3 early (left for the resend), 1 twice (a resend)
        collector.handle("iv_0", _record(index))
    assert collector.records["iv_0"] == 4 and collector.duplicates == 1 and collector.out_of_order == 1
    collector.handle("iv_0", encode_message(DoneRecord("iv_0", n_forecast_records=5)))
    assert "iv_0" not in collector.done  # record 4 is missing: not stored, the receipt says so
    collector.handle("iv_0", _record(4))
    collector.handle("iv_0", encode_message(DoneRecord("iv_0", n_forecast_records=5)))
    assert collector.complete
    for writer in collector.writers.values():
        writer.close()
    assert len(list(read_records(tmp_path / "collected" / "iv_0.rec"))) == 6  # five records and the final one


def test_a_restarted_collector_reads_back_its_files_and_cuts_a_torn_record(tmp_path: Path) -> None:
    first = _collector(tmp_path)
    for index in range(3):
        first.handle("iv_0", _record(index))
    for writer in first.writers.values():
        writer.close()
    path = tmp_path / "collected" / "iv_0.rec"
    with open(path, "ab") as file:
        file.write(b"\xff\x00\x00\x00partial")  # killed in the middle of a write
    second = _collector(tmp_path)
    assert second.recovered == 3 and second.records["iv_0"] == 3
    second.handle("iv_0", _record(2))  # the agent resends from its oldest unconfirmed record
    second.handle("iv_0", _record(3))
    assert second.records["iv_0"] == 4 and second.duplicates == 1
    for writer in second.writers.values():
        writer.close()
    assert len(list(read_records(path))) == 4 and path.stat().st_size == sum(4 + len(p) for p in read_records(path))
