"""Per-vehicle tracking entries: from the agents' final records into metrics.json and metrics.md."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from launcher.evaluation.evaluate import attach_tracking, tracking_entry
from launcher.evaluation.report import tracking_lines, write_reports
from vehicle_agent.transport.messages import DoneRecord, ForecastRecord, encode_message
from vehicle_agent.transport.records import RecordWriter

TRACKING = {
    "tracker": "mot",
    "detector": "noisy",
    "mota": 0.75,
    "motp_m": 0.12,
    "id_switches": 3,
    "false_negatives": 20,
    "false_positives": 2,
    "gt_count": 100,
    "matches": 80,
    "frames": 10,
    "match_threshold_m": 2.0,
}


def _metrics(*vehicles: str) -> dict[str, Any]:
    entry = {
        "pid": 1,
        "object_id": 3,
        "settings": {"individual": {"ade_m": 0.1, "fde_m": 0.2, "mr": 0.3, "tsr_0_5": 0.4, "n_gt": 10, "n_matched": 7}},
        "packets": {"sent": 5, "received": 6, "bytes_mean": 100.0},
        "runtime_ms": {"individual_p50": 1.0, "collaborative_p50": 0.0},
    }
    return {
        "scenario": "test",
        "seed": 0,
        "mode": "lockstep",
        "timing": {"wall_s": 2.0, "sim_s": 1.0, "startup_s": 0.5},
        "vehicles": {v: dict(entry) for v in vehicles},
    }


def _collected(run_dir: Path, vehicle: str, done: dict[str, Any] | None) -> None:
    (run_dir / "collected").mkdir(parents=True, exist_ok=True)
    writer = RecordWriter(run_dir / "collected" / f"{vehicle}.rec")
    one = np.zeros(1)
    forecast = ForecastRecord(
        vehicle, "individual", 0, 0, 0, 0, 0.1, one, one.astype(np.int8), np.zeros((1, 3)), np.zeros((1, 2)), one, np.zeros((1, 2, 2))
    )
    writer.append(encode_message(forecast))
    if done is not None:
        writer.append(encode_message(DoneRecord(vehicle, individual_runtime_ms=np.ones(3), **done)))
    writer.close()


@pytest.mark.parametrize(
    ("done", "expected"),
    [({"tracking": TRACKING}, TRACKING), ({"packets": {}}, None), (None, None)],
    ids=["reported", "older-agent", "no-record"],
)
def test_tracking_entry(done: dict[str, Any] | None, expected: dict[str, Any] | None) -> None:
    assert tracking_entry(None if done is None else DoneRecord("iv_0", **done)) == expected


def test_attach_tracking_reads_each_vehicles_final_record(tmp_path: Path) -> None:
    _collected(tmp_path, "iv_0", {"tracking": TRACKING})
    _collected(tmp_path, "iv_1", {})  # an agent that reported none
    metrics = _metrics("iv_0", "iv_1", "iv_2")  # iv_2 has no record file
    attach_tracking(metrics, tmp_path)
    assert metrics["vehicles"]["iv_0"]["tracking"] == TRACKING
    assert "tracking" not in metrics["vehicles"]["iv_1"] and "tracking" not in metrics["vehicles"]["iv_2"]


def test_attach_tracking_keeps_an_entry_the_scorer_made(tmp_path: Path) -> None:
    _collected(tmp_path, "iv_0", {"tracking": TRACKING})
    metrics = _metrics("iv_0")
    metrics["vehicles"]["iv_0"]["tracking"] = {"mota": 0.1}
    attach_tracking(metrics, tmp_path)
    assert metrics["vehicles"]["iv_0"]["tracking"] == {"mota": 0.1}


def test_write_reports_puts_tracking_in_metrics_json_and_markdown(tmp_path: Path) -> None:
    _collected(tmp_path, "iv_0", {"tracking": TRACKING})
    metrics = _metrics("iv_0")
    write_reports(metrics, tmp_path)
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written["vehicles"]["iv_0"]["tracking"] == TRACKING
    markdown = (tmp_path / "metrics.md").read_text()
    assert "iv_0: noisy + mot: MOTA 0.750, ID switches 3, FN 20, FP 2, GT 100" in markdown
    assert markdown.count("| individual |") == 1  # one results row per vehicle, as before
    assert "- individual: " in markdown  # and one legend line


def test_tracking_lines_handle_missing_and_undefined_scores() -> None:
    metrics = _metrics("iv_0", "iv_1")
    metrics["vehicles"]["iv_1"]["tracking"] = {**TRACKING, "mota": None, "motp_m": None}
    assert tracking_lines(metrics) == ["iv_1: noisy + mot: MOTA -, ID switches 3, FN 20, FP 2, GT 100, MOTP - m"]


def test_timelines_and_deadline_warnings_reach_the_reports(tmp_path: Path) -> None:
    from launcher.evaluation.report import timeline_lines
    from launcher.scoring import deadline_warnings

    metrics = _metrics("iv_0", "iv_1", "iv_2")
    vehicles = metrics["vehicles"]
    cycle = {"rate_hz": 10.0, "phase_s": 0.0266, "latency_median_ms": 10.0, "latency_sigma": 0.6}
    vehicles["iv_0"] |= {"cycle": cycle, "deadlines": {"frames": 250, "missed": 2, "lag_ms_p95": 0.0}}
    vehicles["iv_1"] |= {"cycle": cycle, "deadlines": {"frames": 250, "missed": 3, "lag_ms_p95": 12.5}}
    vehicles["iv_1"]["clock"] = {"sync": "ntp", "sync_error_ms_mean": 4.2, "sync_error_ms_abs_max": 9.0}
    # iv_2: a run of an earlier version, without timelines: no line, no warning
    metrics["warnings"] = deadline_warnings(vehicles)
    assert metrics["warnings"] == [
        "iv_1 missed 3 of 250 frame deadlines (1.2%; cycle start lag p95 12.5 ms): its cycles overran the next frame"
    ]  # 2 of 250 is below the 1 % that warns
    lines = timeline_lines(metrics)
    assert len(lines) == 2 and lines[0].startswith("iv_0: phase 26.6 ms, latency median 10 ms (sigma 0.6); 250 frames, 2 missed")
    assert lines[1].endswith("clock sync ntp, error mean 4.2 ms")
    write_reports(metrics, tmp_path)
    markdown = (tmp_path / "metrics.md").read_text()
    assert "Timelines (phase, compute latency, deadlines, clock):" in markdown and "**Warning:** iv_1 missed 3 of 250" in markdown


def test_a_vehicle_that_never_got_its_peers_packets_is_named() -> None:
    from launcher.scoring import sequence_gap_warnings

    vehicles = _metrics("iv_0", "iv_1", "iv_2")["vehicles"]
    vehicles["iv_0"]["packets"] = {"received": 990, "sequence_gaps": 10}  # 1 %: no warning
    vehicles["iv_1"]["packets"] = {"received": 900, "sequence_gaps": 100}
    # iv_2: a run of an earlier version, without the count: no warning
    (warning,) = sequence_gap_warnings(vehicles)
    assert warning.startswith("iv_1 never got 100 of its peers' packets (10.0%, gaps in their sequence numbers)")
