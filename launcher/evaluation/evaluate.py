"""Score the collected forecasts of a run against the scenario's ground truth.

For every forecast record of a vehicle, anchored at the true GPS capture time a of the sensor
frame it was made from (`ForecastRecord.frame_gps_ns`; for records of older agents, which lack
it, the timestamp of its scenario frame `frame_index`): the ground truth B_g is the world at a
(objects interpolated between the scenario's frames, `Scenario.state_at`): every non-IV object
valid at a, within the vehicle's evaluation range of its own true position at a, whose true
future is known at all forecast sample times a + k * step_s, k = 1..H (objects leaving the scene
within the horizon are left out so that every metric covers the full horizon); its boxes are
at the interpolated positions and headings at a. Ground-truth and forecast boxes are matched by
greedy rotated-BEV IoU, then ADE/FDE/MR/TSR follow paper section 4.5 per timestamp and are
averaged over timestamps.
"""

from __future__ import annotations

import collections
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from launcher.evaluation.iou import rotated_bev_iou
from launcher.evaluation.metrics import (
    TSR_THRESHOLD_M,
    AggregateMetrics,
    TimestampMetrics,
    aggregate,
    coverage_counts,
    greedy_match,
    grouped_timestamp_metrics,
    timestamp_metrics,
)
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, Scenario
from vehicle_agent.transport.messages import DoneRecord, ForecastRecord, MessageError, decode_record_message
from vehicle_agent.transport.records import read_records
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

DEFAULT_IOU_THRESHOLD = 0.5


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    """How forecasts are scored. min_history_s: an agent is scored at an anchor time only if it
    exists at every forecast step back over this much past (launcher/protocols.py; 0: any agent);
    protocol: the name of the protocol that set it (metrics.json says which), or None."""

    iou_threshold: float = DEFAULT_IOU_THRESHOLD
    tsr_threshold_m: float = TSR_THRESHOLD_M
    min_history_s: float = 0.0
    protocol: str | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.iou_threshold <= 1.0:
            raise ValueError(f"iou_threshold must be in (0, 1], got {self.iou_threshold}")
        if self.tsr_threshold_m <= 0:
            raise ValueError(f"tsr_threshold_m must be positive, got {self.tsr_threshold_m}")
        if not self.min_history_s >= 0.0:
            raise ValueError(f"min_history_s must be zero or positive, got {self.min_history_s}")


@dataclasses.dataclass
class VehicleOutputs:
    """Everything the collector stored for one vehicle."""

    forecasts: dict[str, list[ForecastRecord]]  # by setting
    done: DoneRecord | None


def load_vehicle_outputs(path: Path) -> VehicleOutputs:
    """The records of one vehicle's collector file (MessageError, naming the file, on one that is not a record)."""
    forecasts: dict[str, list[ForecastRecord]] = collections.defaultdict(list)
    done = None
    for index, payload in enumerate(read_records(path)):
        try:
            record = decode_record_message(payload)
        except MessageError as error:
            raise MessageError(f"{path}: record {index}: {error}") from error
        if isinstance(record, ForecastRecord):
            forecasts[record.setting].append(record)
        else:
            done = record
    return VehicleOutputs(forecasts=dict(forecasts), done=done)


def ground_truth_positions(scenario: Scenario, times_ns: NDArrayInt) -> tuple[NDArrayFloat, NDArrayBool]:
    """(N, H, 2) true positions of every object at (H,) times, linearly interpolated between
    frames, and the (N, H) mask of samples valid there (Scenario.positions_at, object-major)."""
    positions, valid = scenario.positions_at(times_ns)
    return np.swapaxes(positions, 0, 1), valid.T


def anchor_time_ns(scenario: Scenario, record: ForecastRecord) -> int:
    """The GPS time a record's forecasts are anchored at: the capture time of its sensor frame, or
    for a record of an older agent (no frame_gps_ns) its scenario frame's timestamp."""
    if record.frame_gps_ns is not None:
        return int(record.frame_gps_ns)
    return int(scenario.timestamps_ns[record.frame_index])


# Node categories in fusion records (vehicle_agent.collaboration.prediction_map.Category).
_CATEGORY_L, _CATEGORY_S = 0, 1
# The node breakdown of a fusion record (paper Table 3): scored on the ground truth matched to
# those nodes only, so their miss rate is 0 and their TSR has another denominator by construction;
# they report ADE, FDE, the matched count and the calibration, and null for MR and TSR.
BREAKDOWN_SETTINGS = {
    "fusion_L_ego": "L nodes that received shares, their own (local) forecast: scored on the ground truth matched to them only",
    "fusion_L_fused": "the same L nodes and ground truth, their fused forecast",
    "fusion_S": "S nodes (known from shares only), fused: scored on the ground truth matched to them only",
}


def _steps_back(anchor_ns: int, step_s: float, n_steps: int) -> NDArrayInt:
    """The GPS times anchor - k * step_s, k = 1..n_steps."""
    return anchor_ns - np.round(np.arange(1, n_steps + 1) * step_s * NS_PER_S).astype(np.int64)


def _with_coverage(metrics: TimestampMetrics, counts: tuple[int, int, int]) -> TimestampMetrics:
    return dataclasses.replace(metrics, n_steps_scored=counts[0], n_in_1_sigma=counts[1], n_in_2_sigma=counts[2])


def score_record(
    scenario: Scenario,
    ego_index: int,
    record: ForecastRecord,
    eval_range_m: float,
    config: EvaluationConfig,
) -> dict[str, TimestampMetrics]:
    """Metrics of one forecast record at its anchor time (`anchor_time_ns`), per setting it
    contributes to.

    An `individual` record gives `individual`. A `fusion` record gives `fusion` (every node of
    the fused map) and the node breakdown of paper Table 3 (BREAKDOWN_SETTINGS), each over the
    ground truth matched to that breakdown's nodes: `fusion_L_ego` / `fusion_L_fused` (L nodes that
    received shares, before / after fusion, so both are scored on the same targets) and `fusion_S`.
    With the records' variances, each also counts its calibration (`coverage_counts`). The record's
    own setting also carries its metrics per object class of the ground truth (`_class_metrics`).
    """
    mean_xy = record.mean_xy_m.astype(np.float64)
    n_steps = mean_xy.shape[1]
    # The forecast's physical anchor is the capture time of the sensor frame it was made from,
    # whatever its clock said.
    anchor_ns = anchor_time_ns(scenario, record)
    if not scenario.covers(anchor_ns):
        t = scenario.timestamps_ns
        raise ValueError(
            f"{record.setting} record of {record.vehicle} at tick {record.tick}: its sensor frame's GPS time {anchor_ns} ns "
            f"is outside scenario {scenario.name!r}'s span [{int(t[0])}, {int(t[-1])}] ns"
        )
    state = scenario.state_at(anchor_ns)
    offsets_ns = np.round(np.arange(1, n_steps + 1) * record.step_s * NS_PER_S).astype(np.int64)
    future_xy, future_valid = ground_truth_positions(scenario, anchor_ns + offsets_ns)
    in_range = np.linalg.norm(state.xy_m - state.xy_m[ego_index], axis=1) <= eval_range_m
    scored = state.valid & ~scenario.is_iv & in_range & future_valid.all(axis=1)
    history_steps = int(np.ceil(config.min_history_s / record.step_s - 1e-9))
    if history_steps > 0:  # the protocol's past: present at every step back (never before the timeline)
        _, past_valid = scenario.positions_at(_steps_back(anchor_ns, record.step_s, history_steps))
        scored &= past_valid.all(axis=0)
    gt = np.flatnonzero(scored)
    gt_boxes = np.column_stack([state.xy_m[gt], scenario.size_m[gt, :2], state.yaw_rad[gt]])
    forecast_boxes = np.column_stack([record.state_xy_m, record.size_m[:, :2].astype(np.float64), record.yaw_rad.astype(np.float64)])
    match = greedy_match(rotated_bev_iou(gt_boxes, forecast_boxes), config.iou_threshold)
    gt_future = future_xy[gt]
    setting = record.setting
    var_xy = record.var_xy_m2.astype(np.float64) if record.var_xy_m2 is not None else None
    results = {setting: timestamp_metrics(gt_future, mean_xy, match, config.tsr_threshold_m)}
    if var_xy is not None:
        results[setting] = _with_coverage(results[setting], coverage_counts(gt_future, mean_xy, var_xy, match))
    results[setting] = dataclasses.replace(
        results[setting], by_class=_class_metrics(scenario.object_class[gt], gt_future, mean_xy, var_xy, match, config)
    )
    if setting == "fusion":
        category, pooled, local_mean = record.category, record.pooled, record.local_mean_xy_m
        if category is None or pooled is None or local_mean is None:
            raise MessageError(
                f"fusion record of {record.vehicle} at tick {record.tick} lacks its node flags (category, pooled, local_mean_xy_m)"
            )
        local_l = (category == _CATEGORY_L) & pooled.astype(bool)
        local_var = record.local_var_xy_m2.astype(np.float64) if record.local_var_xy_m2 is not None else None
        subsets = {
            "fusion_L_ego": (local_l, local_mean.astype(np.float64), local_var),
            "fusion_L_fused": (local_l, mean_xy, var_xy),
            "fusion_S": (category == _CATEGORY_S, mean_xy, var_xy),
        }
        for name, (node_mask, means, variances) in subsets.items():
            rows = np.flatnonzero((match >= 0) & node_mask[np.maximum(match, 0)])
            metrics = timestamp_metrics(gt_future[rows], means, match[rows], config.tsr_threshold_m)
            if variances is not None:
                metrics = _with_coverage(metrics, coverage_counts(gt_future[rows], means, variances, match[rows]))
            results[name] = metrics
    return results


def _class_metrics(
    gt_class: NDArrayInt,
    gt_future: NDArrayFloat,
    mean_xy: NDArrayFloat,
    var_xy: NDArrayFloat | None,
    match: NDArrayInt,
    config: EvaluationConfig,
) -> dict[str, TimestampMetrics]:
    """The timestamp metrics over the ground truth of each object class present (by lower-case
    class name): the matching stays the one over all classes, so a class's MR is the share of its
    ground truth that no forecast matched and its TSR has that class's ground truth as denominator."""
    by_class = grouped_timestamp_metrics(gt_future, mean_xy, match, gt_class, config.tsr_threshold_m, var_xy)
    return {ObjectClass(value).name.lower(): metrics for value, metrics in by_class.items()}


def evaluate_forecast_records(
    scenario: Scenario,
    ego_object_id: int,
    records: list[ForecastRecord],
    eval_range_m: float,
    config: EvaluationConfig,
) -> dict[str, AggregateMetrics]:
    """Per-setting metrics of a vehicle's records, averaged over timestamps (the node breakdown's MR
    and TSR are NaN: see BREAKDOWN_SETTINGS)."""
    ego = scenario.index_of(ego_object_id)
    per_setting: dict[str, list[TimestampMetrics]] = collections.defaultdict(list)
    for record in records:
        for setting, metrics in score_record(scenario, ego, record, eval_range_m, config).items():
            per_setting[setting].append(metrics)
    out = {setting: aggregate(values) for setting, values in per_setting.items()}
    for setting in BREAKDOWN_SETTINGS:
        if setting in out:
            out[setting] = dataclasses.replace(out[setting], mr=float("nan"), tsr_0_5=float("nan"))
    return out


# --- tracking (CLEAR MOT, computed by each agent against the ground truth in its range) ---------


def tracking_entry(done: DoneRecord | None) -> dict[str, Any] | None:
    """The per-vehicle `tracking` entry of metrics.json from the agent's final record:
    {tracker, detector, mota, motp_m, id_switches, false_negatives, false_positives, gt_count,
    matches, frames, match_threshold_m} (see vehicle_agent/perception/tracking_metrics.py);
    None when the record has none (an agent of an older version)."""
    return dict(done.tracking) if done is not None and done.tracking is not None else None


def attach_tracking(metrics: dict[str, Any], run_dir: Path) -> None:
    """Give every vehicle of `metrics` its `tracking` entry, read from its final record in
    `<run_dir>/collected/<vehicle>.rec`, unless the scorer already put one there."""
    for vehicle_id, vehicle in metrics.get("vehicles", {}).items():
        if "tracking" in vehicle:
            continue
        path = Path(run_dir) / "collected" / f"{vehicle_id}.rec"
        if not path.is_file():
            continue
        entry = tracking_entry(load_vehicle_outputs(path).done)
        if entry is not None:
            vehicle["tracking"] = entry
