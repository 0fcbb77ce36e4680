"""The batched scoring (`score_records`) against a per-record reference built from the public metric
functions (rotated_bev_iou, greedy_match, timestamp_metrics, coverage_counts,
grouped_timestamp_metrics): every number equal bit for bit, on random scenes and records of every
kind mixed in one list (settings, horizons, steps, with and without variances)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from launcher.evaluation import evaluate
from launcher.evaluation.evaluate import EvaluationConfig, anchor_time_ns, score_records
from launcher.evaluation.iou import paired_bev_iou, rotated_bev_iou
from launcher.evaluation.metrics import TimestampMetrics, coverage_counts, greedy_match, grouped_timestamp_metrics, timestamp_metrics
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, Scenario
from vehicle_agent.transport.messages import ForecastRecord

DT_NS = 100_000_000


def _scenario(rng: np.random.Generator, n_frames: int = 60, n_objects: int = 14) -> Scenario:
    """Objects of every class on straight, turning paths near the origin; some appear late or leave early."""
    time_s = np.arange(n_frames) * 0.1
    start = rng.uniform(-25.0, 25.0, (n_objects, 2))
    speed = rng.uniform(-8.0, 8.0, (n_objects, 2))
    yaw = rng.uniform(-np.pi, np.pi, n_objects)[None] + np.outer(time_s, rng.uniform(-1.5, 1.5, n_objects))
    position = np.zeros((n_frames, n_objects, 3))
    position[..., :2] = start + time_s[:, None, None] * speed
    valid = np.ones((n_frames, n_objects), dtype=bool)
    for n in range(3, n_objects, 3):
        valid[: rng.integers(0, 20), n] = False
        valid[rng.integers(35, n_frames) :, n] = False
    return Scenario(
        name="test:batched",
        timestamps_ns=np.arange(n_frames, dtype=np.int64) * DT_NS,
        object_ids=np.arange(n_objects, dtype=np.int64),
        object_class=rng.integers(0, len(ObjectClass), n_objects).astype(np.int64),
        size_m=np.column_stack([rng.uniform(1.0, 6.0, n_objects), rng.uniform(0.8, 2.5, n_objects), np.full(n_objects, 1.5)]),
        position_m=position,
        yaw_rad=(yaw + np.pi) % (2 * np.pi) - np.pi,
        velocity_mps=np.broadcast_to(speed, (n_frames, n_objects, 2)).copy(),
        valid=valid,
        iv_ids=(0, 1),
    )


def _record(rng: np.random.Generator, scenario: Scenario, setting: str, horizon: int, step_s: float, with_var: bool) -> ForecastRecord:
    """Noisy forecasts of a random subset of the objects (some duplicated, some spurious)."""
    frame = int(rng.integers(0, 30))
    anchor_ns = frame * DT_NS + int(rng.choice([0, 37_000_000]))
    xy, yaw, valid = scenario.poses_at(np.array([anchor_ns]))
    objects = np.flatnonzero(valid[0])
    picked = rng.choice(objects, size=int(rng.integers(0, objects.size + 1)), replace=True)
    # (a fused map without nodes is left out: the reference, the scoring before batching, cannot index it)
    k = picked.size + int(rng.integers(1 if setting == "fusion" else 0, 3))
    state = np.concatenate([xy[0, picked], rng.uniform(-25.0, 25.0, (k - picked.size, 2))]) + rng.normal(0.0, 0.3, (k, 2))
    sizes = np.concatenate([scenario.size_m[picked], np.tile([4.0, 2.0, 1.5], (k - picked.size, 1))])
    headings = np.concatenate([yaw[0, picked], np.zeros(k - picked.size)]) + rng.normal(0.0, 0.2, k)
    future_ns = anchor_ns + np.round(np.arange(1, horizon + 1) * step_s * NS_PER_S).astype(np.int64)
    truth, _ = scenario.positions_at(future_ns)
    mean = np.concatenate([truth[:, picked].swapaxes(0, 1), np.zeros((k - picked.size, horizon, 2))])
    mean = np.nan_to_num(mean) + rng.normal(0.0, 0.8, (k, horizon, 2))
    fields: dict[str, object] = {}
    if with_var:
        fields["var_xy_m2"] = rng.uniform(0.05, 2.0, (k, horizon, 2)).astype(np.float32)
    if setting == "fusion":
        fields |= {
            "category": rng.integers(0, 2, k).astype(np.int8),
            "pooled": rng.random(k) < 0.7,
            "gate_open": np.ones(k, dtype=bool),
            "local_mean_xy_m": (mean + rng.normal(0.0, 0.5, mean.shape)).astype(np.float32),
            "local_var_xy_m2": rng.uniform(0.05, 2.0, (k, horizon, 2)).astype(np.float32) if with_var else None,
        }
    return ForecastRecord(
        vehicle="iv_0",
        setting=setting,
        tick=frame,
        gps_ns=anchor_ns,
        frame_index=frame,
        prediction_time_ns=anchor_ns,
        step_s=step_s,
        target_id=np.arange(k),
        target_class=np.zeros(k, dtype=np.int8),
        size_m=sizes.astype(np.float32),
        state_xy_m=state,
        yaw_rad=headings.astype(np.float32),
        mean_xy_m=mean.astype(np.float32),
        frame_gps_ns=anchor_ns if rng.random() < 0.8 else None,
        **fields,  # type: ignore[arg-type]
    )


def _reference(
    scenario: Scenario, ego: int, record: ForecastRecord, eval_range_m: float, config: EvaluationConfig
) -> dict[str, TimestampMetrics]:
    """One record scored alone, with the metric functions one call per record (the scoring before batching)."""
    mean_xy = record.mean_xy_m.astype(np.float64)
    horizon = mean_xy.shape[1]
    anchor_ns = anchor_time_ns(scenario, record)
    state = scenario.state_at(anchor_ns)
    future_xy, future_valid = scenario.positions_at(
        anchor_ns + np.round(np.arange(1, horizon + 1) * record.step_s * NS_PER_S).astype(np.int64)
    )
    in_range = np.linalg.norm(state.xy_m - state.xy_m[ego], axis=1) <= eval_range_m
    scored = state.valid & ~scenario.is_iv & in_range & future_valid.all(axis=0)
    history_steps = int(np.ceil(config.min_history_s / record.step_s - 1e-9))
    if history_steps > 0:
        back_ns = anchor_ns - np.round(np.arange(1, history_steps + 1) * record.step_s * NS_PER_S).astype(np.int64)
        scored &= scenario.positions_at(back_ns)[1].all(axis=0)
    gt = np.flatnonzero(scored)
    gt_boxes = np.column_stack([state.xy_m[gt], scenario.size_m[gt, :2], state.yaw_rad[gt]])
    boxes = np.column_stack([record.state_xy_m, record.size_m[:, :2].astype(np.float64), record.yaw_rad.astype(np.float64)])
    match = greedy_match(rotated_bev_iou(gt_boxes, boxes), config.iou_threshold)
    gt_future = np.swapaxes(future_xy, 0, 1)[gt]
    var_xy = None if record.var_xy_m2 is None else record.var_xy_m2.astype(np.float64)

    def with_coverage(metrics: TimestampMetrics, rows: np.ndarray, means: np.ndarray, variances: np.ndarray | None) -> TimestampMetrics:
        if variances is None:
            return metrics
        counts = coverage_counts(gt_future[rows], means, variances, match[rows])
        return dataclasses.replace(metrics, n_steps_scored=counts[0], n_in_1_sigma=counts[1], n_in_2_sigma=counts[2])

    every = np.arange(gt.size)
    own = with_coverage(timestamp_metrics(gt_future, mean_xy, match, config.tsr_threshold_m), every, mean_xy, var_xy)
    by_class = grouped_timestamp_metrics(gt_future, mean_xy, match, scenario.object_class[gt], config.tsr_threshold_m, var_xy)
    results = {record.setting: dataclasses.replace(own, by_class={ObjectClass(c).name.lower(): m for c, m in by_class.items()})}
    if record.setting == "fusion":
        assert record.category is not None and record.pooled is not None and record.local_mean_xy_m is not None
        local_l = (record.category == 0) & record.pooled
        local_var = None if record.local_var_xy_m2 is None else record.local_var_xy_m2.astype(np.float64)
        subsets = {
            "fusion_L_ego": (local_l, record.local_mean_xy_m.astype(np.float64), local_var),
            "fusion_L_fused": (local_l, mean_xy, var_xy),
            "fusion_S": (record.category == 1, mean_xy, var_xy),
        }
        for name, (node_mask, means, variances) in subsets.items():
            rows = np.flatnonzero((match >= 0) & node_mask[np.maximum(match, 0)])
            results[name] = with_coverage(
                timestamp_metrics(gt_future[rows], means, match[rows], config.tsr_threshold_m), rows, means, variances
            )
    return results


def _bits(metrics: TimestampMetrics) -> dict[str, object]:
    """Every field, floats as their bytes (so NaN equals NaN and 0.1 + 0.2 differs from 0.3)."""
    out: dict[str, object] = {}
    for field in dataclasses.fields(metrics):
        value = getattr(metrics, field.name)
        if isinstance(value, np.ndarray):
            out[field.name] = (value.dtype.str, value.shape, value.tobytes())
        elif isinstance(value, float):
            out[field.name] = np.float64(value).tobytes()
        elif isinstance(value, dict):
            out[field.name] = {name: _bits(m) for name, m in value.items()}
        else:
            out[field.name] = (type(value).__name__, value)
    return out


@pytest.mark.parametrize(
    ("seed", "config"),
    [
        (0, EvaluationConfig()),
        (1, EvaluationConfig(iou_threshold=0.1)),
        (2, EvaluationConfig(min_history_s=0.5, tsr_threshold_m=1.5)),
    ],
)
def test_batched_scoring_equals_each_record_scored_alone(seed: int, config: EvaluationConfig) -> None:
    rng = np.random.default_rng(seed)
    scenario = _scenario(rng)
    kinds = [("individual", 10, 0.1, True), ("fusion", 10, 0.1, True), ("fusion", 10, 0.1, False), ("individual", 6, 0.2, False)]
    records = [_record(rng, scenario, *kinds[int(rng.integers(0, len(kinds)))]) for _ in range(120)]
    batched = score_records(scenario, 2, records, 30.0, config)
    assert len(batched) == len(records)
    matched = 0
    for record, scored in zip(records, batched, strict=True):
        expected = _reference(scenario, 2, record, 30.0, config)
        assert list(scored) == list(expected)
        assert {name: _bits(m) for name, m in scored.items()} == {name: _bits(m) for name, m in expected.items()}
        matched += scored[record.setting].n_matched
    assert matched > 60  # the records do match: the comparison covers errors, not only misses


def test_records_split_into_several_batches_score_the_same(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(3)
    scenario = _scenario(rng)
    records = [_record(rng, scenario, "fusion", 8, 0.1, True) for _ in range(25)]
    whole = score_records(scenario, 2, records, 30.0, EvaluationConfig())
    monkeypatch.setattr(evaluate, "BATCH_ELEMENTS", 4 * 14 * (8 + 3))  # some 4 records a batch
    batch_sizes: list[int] = []
    score_batch = evaluate._score_batch

    def counted(*args: Any) -> list[dict[str, TimestampMetrics]]:
        batch_sizes.append(len(args[3]))
        return score_batch(*args)

    monkeypatch.setattr(evaluate, "_score_batch", counted)
    split = score_records(scenario, 2, records, 30.0, EvaluationConfig())
    assert sum(batch_sizes) == 25 and len(batch_sizes) >= 6 and max(batch_sizes) <= 5
    assert [{n: _bits(m) for n, m in s.items()} for s in split] == [{n: _bits(m) for n, m in s.items()} for s in whole]


def test_poses_at_equals_state_at_at_every_time() -> None:
    scenario = _scenario(np.random.default_rng(4))
    times = np.array([0, 37_000_000, 5 * DT_NS, 5 * DT_NS + 1, int(scenario.timestamps_ns[-1])])
    xy, yaw, valid = scenario.poses_at(times)
    for row, time_ns in enumerate(times.tolist()):
        state = scenario.state_at(time_ns)
        np.testing.assert_array_equal(valid[row], state.valid)
        np.testing.assert_array_equal(xy[row][state.valid], state.xy_m[state.valid])
        np.testing.assert_array_equal(yaw[row][state.valid], state.yaw_rad[state.valid])
    with pytest.raises(ValueError, match="GPS time -1 ns is outside"):
        scenario.poses_at(np.array([0, -1]))


def test_paired_iou_is_the_matrix_entry_of_each_pair() -> None:
    rng = np.random.default_rng(5)
    boxes_a = np.column_stack([rng.uniform(-3, 3, (40, 2)), rng.uniform(0.5, 5, (40, 2)), rng.uniform(-np.pi, np.pi, 40)])
    boxes_b = np.column_stack([rng.uniform(-3, 3, (40, 2)), rng.uniform(0.5, 5, (40, 2)), rng.uniform(-np.pi, np.pi, 40)])
    index_a, index_b = np.repeat(np.arange(40), 40), np.tile(np.arange(40), 40)
    paired = paired_bev_iou(boxes_a, boxes_b, index_a, index_b)
    assert np.count_nonzero(paired) > 100
    assert paired.tobytes() == rotated_bev_iou(boxes_a, boxes_b).reshape(-1).tobytes()
    with pytest.raises(ValueError, match="index_b must be a"):
        paired_bev_iou(boxes_a, boxes_b, index_a, index_b[:3])
    with pytest.raises(ValueError, match="index_a must index the 40 rows"):
        paired_bev_iou(boxes_a, boxes_b, index_a + 1, index_b)
