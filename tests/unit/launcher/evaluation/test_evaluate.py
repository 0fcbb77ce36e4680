"""Scoring collected forecast records against a hand-built scenario."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from launcher.evaluation.evaluate import EvaluationConfig, evaluate_forecast_records, ground_truth_positions, score_record
from vehicle_agent.scenario.model import Scenario
from vehicle_agent.transport.messages import ForecastRecord

DT_NS = 100_000_000


def _scenario() -> Scenario:
    """Ego (id 0, an IV) at the origin; target 1 drives +x at 10 m/s from (10, 0); target 2 is
    parked at (0, 30), out of a 20 m evaluation range; 40 frames at 10 Hz."""
    t, n = 40, 3
    time_s = np.arange(t) * 0.1
    position = np.zeros((t, n, 3))
    position[:, 1, 0] = 10.0 + 10.0 * time_s
    position[:, 2, 1] = 30.0
    velocity = np.zeros((t, n, 2))
    velocity[:, 1, 0] = 10.0
    return Scenario(
        name="test:eval",
        timestamps_ns=np.arange(t, dtype=np.int64) * DT_NS,
        object_ids=np.arange(n, dtype=np.int64),
        object_class=np.zeros(n, dtype=np.int64),
        size_m=np.tile([4.0, 2.0, 1.5], (n, 1)),
        position_m=position,
        yaw_rad=np.zeros((t, n)),
        velocity_mps=velocity,
        valid=np.ones((t, n), dtype=bool),
        iv_ids=(0,),
    )


def _record(
    frame: int, state_xy: np.ndarray, mean_xy: np.ndarray, step_s: float = 0.1, setting: str = "individual", **fields: object
) -> ForecastRecord:
    k = state_xy.shape[0]
    return ForecastRecord(
        vehicle="iv_0",
        setting=setting,
        tick=frame,
        gps_ns=frame * DT_NS,
        frame_index=frame,
        prediction_time_ns=frame * DT_NS,
        step_s=step_s,
        target_id=np.arange(k),
        target_class=np.zeros(k, dtype=np.int8),
        size_m=np.tile([4.0, 2.0, 1.5], (k, 1)).astype(np.float32),
        state_xy_m=state_xy,
        yaw_rad=np.zeros(k, dtype=np.float32),
        mean_xy_m=mean_xy.astype(np.float32),
        **fields,  # type: ignore[arg-type]
    )


def test_interpolates_between_frames_and_flags_the_end() -> None:
    scenario = _scenario()
    positions, valid = ground_truth_positions(scenario, np.array([5 * DT_NS, 5 * DT_NS + DT_NS // 2, 45 * DT_NS]))
    assert positions[1, 0, 0] == pytest.approx(15.0)
    assert positions[1, 1, 0] == pytest.approx(15.5)
    assert valid[:, :2].all() and not valid[:, 2].any()


def test_perfect_forecast_scores_zero_error_and_full_success() -> None:
    scenario = _scenario()
    steps = np.arange(1, 11) * 0.1
    records = []
    for frame in range(20):
        x0 = 10.0 + frame
        mean = np.stack([x0 + 10.0 * steps, np.zeros(10)], axis=1)[None]
        records.append(_record(frame, np.array([[x0, 0.0]]), mean))
    result = evaluate_forecast_records(scenario, 0, records, eval_range_m=20.0, config=EvaluationConfig())["individual"]
    # Target 1 is within 20 m while x0 <= 20 (frames 0..10); the parked target is out of range.
    assert result.ade_m == pytest.approx(0.0, abs=1e-5) and result.fde_m == pytest.approx(0.0, abs=1e-5)
    assert result.mr == 0.0 and result.tsr_0_5 == 1.0
    assert result.n_gt == 11 and result.n_matched == 11
    # Frames 11..19 have no ground truth in range: they are skipped, not counted as zero.
    assert result.n_timestamps == 20


def test_constant_offset_forecast_and_missed_target() -> None:
    scenario = _scenario()
    steps = np.arange(1, 11) * 0.1
    mean = np.stack([10.0 + 10.0 * steps + 0.3, np.full(10, 0.4)], axis=1)[None]  # 0.5 m off everywhere
    with_target = _record(0, np.array([[10.0, 0.0]]), mean)
    without_target = _record(1, np.zeros((0, 2)), np.zeros((0, 10, 2)))
    result = evaluate_forecast_records(scenario, 0, [with_target, without_target], eval_range_m=20.0, config=EvaluationConfig())[
        "individual"
    ]
    assert result.ade_m == pytest.approx(0.5, abs=1e-5) and result.fde_m == pytest.approx(0.5, abs=1e-5)
    assert result.mr == pytest.approx(0.5)  # matched at frame 0, missed at frame 1
    assert result.tsr_0_5 == pytest.approx(0.5, abs=1e-6)  # FDE 0.5 <= 0.5 counts at frame 0


def test_forecast_box_far_from_truth_is_a_miss() -> None:
    scenario = _scenario()
    far = _record(0, np.array([[13.0, 0.0]]), np.zeros((1, 10, 2)))  # 3 m off: IoU 1/7 < 0.5
    result = evaluate_forecast_records(scenario, 0, [far], eval_range_m=20.0, config=EvaluationConfig())["individual"]
    assert result.mr == 1.0 and result.n_matched == 0 and np.isnan(result.ade_m)
    loose = evaluate_forecast_records(scenario, 0, [far], eval_range_m=20.0, config=EvaluationConfig(iou_threshold=0.1))["individual"]
    assert loose.n_matched == 1


def test_evaluation_config_rejects_bad_thresholds() -> None:
    with pytest.raises(ValueError, match="iou_threshold"):
        EvaluationConfig(iou_threshold=0.0)
    with pytest.raises(ValueError, match="tsr_threshold_m"):
        EvaluationConfig(tsr_threshold_m=-1.0)


def test_fusion_breakdown_is_scored_on_its_matched_nodes_only() -> None:
    """A fusion record with one L node (pooled, its local forecast 0.5 m off, its fused one exact)
    and no S node: the breakdown reports ADE/FDE/matched count and the calibration, never an MR or
    TSR (the matched ground truth is its denominator, so they would say nothing)."""
    scenario = _scenario()
    steps = np.arange(1, 11) * 0.1
    truth = np.stack([10.0 + 10.0 * steps, np.zeros(10)], axis=1)[None]
    record = _record(
        0, np.array([[10.0, 0.0]]), truth, setting="fusion",
        var_xy_m2=np.full((1, 10, 2), 0.01, dtype=np.float32),
        category=np.array([0], dtype=np.int8),
        pooled=np.array([True]),
        gate_open=np.array([True]),
        local_mean_xy_m=(truth + [0.3, 0.4]).astype(np.float32),
        local_var_xy_m2=np.full((1, 10, 2), 0.01, dtype=np.float32),
    )  # fmt: skip
    result = evaluate_forecast_records(scenario, 0, [record], eval_range_m=20.0, config=EvaluationConfig())
    assert result["fusion"].mr == 0.0 and result["fusion"].in_2_sigma == 1.0
    ego, fused = result["fusion_L_ego"], result["fusion_L_fused"]
    assert ego.ade_m == pytest.approx(0.5, abs=1e-5) and fused.ade_m == pytest.approx(0.0, abs=1e-5)
    assert ego.n_matched == fused.n_matched == 1
    assert np.isnan(ego.mr) and np.isnan(ego.tsr_0_5) and np.isnan(fused.mr)
    assert ego.in_2_sigma == 0.0 and fused.in_2_sigma == 1.0  # 0.5 m off at 0.1 m std: outside
    assert ego.to_json()["mr"] is None and result["fusion_S"].n_matched == 0


# --- forecasts anchored between frames (vehicles out of phase with the scenario) ----------------

PHASE_NS = 37_000_000


def _perfect_at(anchor_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Target 1's true state and 10-step future from GPS time `anchor_ns` (10 m/s along +x)."""
    x0 = 10.0 + 10.0 * anchor_ns / 1e9
    steps = np.arange(1, 11) * 0.1
    return np.array([[x0, 0.0]]), np.stack([x0 + 10.0 * steps, np.zeros(10)], axis=1)[None]


def test_forecast_anchored_between_frames_is_scored_at_its_capture_time() -> None:
    scenario = _scenario()
    anchor_ns = 5 * DT_NS + PHASE_NS
    state, mean = _perfect_at(anchor_ns)
    record = _record(5, state, mean, frame_gps_ns=anchor_ns)
    metrics = score_record(scenario, 0, record, 20.0, EvaluationConfig())["individual"]
    assert metrics.n_gt == 1 and metrics.n_matched == 1
    assert metrics.ade_m == pytest.approx(0.0, abs=1e-5) and metrics.fde_m == pytest.approx(0.0, abs=1e-5)
    # Anchored at its scenario frame instead (a record of an older agent), it is 0.37 m off.
    at_frame = score_record(scenario, 0, dataclasses.replace(record, frame_gps_ns=None), 20.0, EvaluationConfig())["individual"]
    assert at_frame.ade_m == pytest.approx(0.37, abs=1e-5)


def test_anchor_at_a_frame_timestamp_scores_as_a_record_without_it() -> None:
    scenario = _scenario()
    state, mean = _perfect_at(5 * DT_NS)
    with_time = score_record(scenario, 0, _record(5, state + 0.2, mean + 0.3, frame_gps_ns=5 * DT_NS), 20.0, EvaluationConfig())
    without = score_record(scenario, 0, _record(5, state + 0.2, mean + 0.3), 20.0, EvaluationConfig())
    assert repr(with_time) == repr(without)


def test_ground_truth_between_frames_needs_the_object_at_both_frames() -> None:
    """Target 3 appears at frame 6: at a time between frames 5 and 6 it is not ground truth yet."""
    base = _scenario()
    position = np.concatenate([base.position_m, np.zeros((base.n_frames, 1, 3))], axis=1)
    position[:, 3, :2] = [5.0, 5.0]
    valid = np.concatenate([base.valid, (np.arange(base.n_frames) >= 6)[:, None]], axis=1)
    scenario = dataclasses.replace(
        base,
        object_ids=np.arange(4, dtype=np.int64),
        object_class=np.zeros(4, dtype=np.int64),
        size_m=np.tile([4.0, 2.0, 1.5], (4, 1)),
        position_m=position,
        yaw_rad=np.zeros((base.n_frames, 4)),
        velocity_mps=np.zeros((base.n_frames, 4, 2)),
        valid=valid,
    )
    state, mean = _perfect_at(5 * DT_NS + PHASE_NS)
    for frame_gps_ns, n_gt in ((5 * DT_NS + PHASE_NS, 1), (6 * DT_NS, 2), (6 * DT_NS + PHASE_NS, 2)):
        metrics = score_record(scenario, 0, _record(5, state, mean, frame_gps_ns=frame_gps_ns), 20.0, EvaluationConfig())
        assert metrics["individual"].n_gt == n_gt, frame_gps_ns


def test_record_anchored_outside_the_scenario_is_rejected_naming_it() -> None:
    state, mean = _perfect_at(0)
    with pytest.raises(ValueError, match=r"individual record of iv_0 at tick 39: its sensor frame's GPS time 3950000000 ns is outside"):
        score_record(_scenario(), 0, _record(39, state, mean, frame_gps_ns=3_950_000_000), 20.0, EvaluationConfig())


def test_metrics_per_object_class_over_each_class_ground_truth() -> None:
    """Target 1 (a car) is forecast perfectly; target 2, made a pedestrian and brought into range,
    has no forecast: the car scores full success, the pedestrian a full miss, the total is half."""
    base = _scenario()
    position = base.position_m.copy()
    position[:, 2, 1] = 5.0
    scenario = dataclasses.replace(base, position_m=position, object_class=np.array([0, 0, 5]))
    steps = np.arange(1, 11) * 0.1
    records = []
    for frame in range(5):
        x0 = 10.0 + frame
        mean = np.stack([x0 + 10.0 * steps, np.zeros(10)], axis=1)[None]
        records.append(_record(frame, np.array([[x0, 0.0]]), mean))
    per_record = score_record(scenario, 0, records[0], 20.0, EvaluationConfig())["individual"]
    assert set(per_record.by_class) == {"car", "pedestrian"}
    result = evaluate_forecast_records(scenario, 0, records, eval_range_m=20.0, config=EvaluationConfig())["individual"]
    assert result.mr == pytest.approx(0.5) and result.tsr_0_5 == pytest.approx(0.5)
    car, pedestrian = result.by_class["car"], result.by_class["pedestrian"]
    assert (car.mr, car.tsr_0_5, car.ade_m, car.n_gt) == (0.0, 1.0, pytest.approx(0.0, abs=1e-5), 5)
    assert (pedestrian.mr, pedestrian.tsr_0_5, pedestrian.n_gt, pedestrian.n_matched) == (1.0, 0.0, 5, 0)
    assert np.isnan(pedestrian.ade_m)
    as_json = result.to_json()
    assert list(as_json["by_class"]) == ["car", "pedestrian"]  # ObjectClass order, only classes present
    assert as_json["by_class"]["pedestrian"]["ade_m"] is None and "by_class" not in as_json["by_class"]["car"]


def test_classes_absent_from_the_ground_truth_are_not_reported() -> None:
    scenario = _scenario()  # all cars; target 2 out of range
    mean = np.stack([10.0 + np.arange(1, 11), np.zeros(10)], axis=1)[None]
    result = evaluate_forecast_records(scenario, 0, [_record(0, np.array([[10.0, 0.0]]), mean)], 20.0, EvaluationConfig())
    assert list(result["individual"].by_class) == ["car"]
