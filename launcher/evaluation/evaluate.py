"""Score the collected forecasts of a run against the scenario's ground truth.

For every forecast record of a vehicle (one prediction time t, at scenario frame f):
the ground truth B_g(t) is every non-IV object valid at f, within the vehicle's evaluation
range of its own true position, whose true future is known at all forecast sample times
(objects leaving the scene within the horizon are left out so that every metric covers the
full horizon). Ground-truth and forecast boxes are matched by greedy rotated-BEV IoU, then
ADE/FDE/MR/TSR follow paper section 4.5 per timestamp and are averaged over timestamps.
"""

from __future__ import annotations

import collections
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from launcher.evaluation.iou import rotated_bev_iou
from launcher.evaluation.metrics import TSR_THRESHOLD_M, AggregateMetrics, TimestampMetrics, aggregate, greedy_match, timestamp_metrics
from vehicle_agent.scenario.model import NS_PER_S, Scenario
from vehicle_agent.transport.records import decode_record, read_records
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

DEFAULT_IOU_THRESHOLD = 0.5


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    iou_threshold: float = DEFAULT_IOU_THRESHOLD
    tsr_threshold_m: float = TSR_THRESHOLD_M

    def __post_init__(self) -> None:
        if not 0.0 < self.iou_threshold <= 1.0:
            raise ValueError(f"iou_threshold must be in (0, 1], got {self.iou_threshold}")
        if self.tsr_threshold_m <= 0:
            raise ValueError(f"tsr_threshold_m must be positive, got {self.tsr_threshold_m}")


@dataclasses.dataclass
class VehicleOutputs:
    """Everything the collector stored for one vehicle."""

    forecasts: dict[str, list[tuple[dict[str, Any], dict[str, np.ndarray]]]]  # by setting
    done: dict[str, Any] | None


def load_vehicle_outputs(path: Path) -> VehicleOutputs:
    forecasts: dict[str, list[tuple[dict[str, Any], dict[str, np.ndarray]]]] = collections.defaultdict(list)
    done = None
    for record in read_records(path):
        header, arrays = decode_record(record)
        if header.get("kind") == "forecast":
            forecasts[header["setting"]].append((header, arrays))
        elif header.get("kind") == "done":
            done = header
    return VehicleOutputs(forecasts=dict(forecasts), done=done)


def ground_truth_positions(scenario: Scenario, times_ns: NDArrayInt) -> tuple[NDArrayFloat, NDArrayBool]:
    """(N, H, 2) true positions of every object at (H,) times, linearly interpolated between
    frames, and the (N, H) mask of samples where both bracketing frames are valid."""
    t = scenario.timestamps_ns
    right = np.clip(np.searchsorted(t, times_ns, side="left"), 1, scenario.n_frames - 1)
    left = right - 1
    inside = (times_ns >= t[0]) & (times_ns <= t[-1])
    weight = ((times_ns - t[left]) / (t[right] - t[left]))[None, :, None]
    xy = scenario.xy  # (T, N, 2)
    positions = (1.0 - weight) * np.swapaxes(xy[left], 0, 1) + weight * np.swapaxes(xy[right], 0, 1)
    exact = times_ns == t[right]
    valid_left = np.where(exact[None, :], True, scenario.valid[left].T)
    valid = inside[None, :] & scenario.valid[right].T & valid_left
    return positions, valid


def evaluate_forecast_records(
    scenario: Scenario,
    ego_object_id: int,
    records: list[tuple[dict[str, Any], dict[str, np.ndarray]]],
    eval_range_m: float,
    config: EvaluationConfig,
) -> AggregateMetrics:
    ego = scenario.index_of(ego_object_id)
    is_target = ~scenario.is_iv
    per_timestamp: list[TimestampMetrics] = []
    for header, arrays in records:
        frame = int(header["frame_index"])
        mean_xy = arrays["mean_xy_m"].astype(np.float64)
        n_steps = mean_xy.shape[1]
        # The forecast's physical anchor is the frame it was made from, whatever its clock said.
        offsets_ns = np.round(np.arange(1, n_steps + 1) * float(header["step_s"]) * NS_PER_S).astype(np.int64)
        sample_times = scenario.timestamps_ns[frame] + offsets_ns
        future_xy, future_valid = ground_truth_positions(scenario, sample_times)
        in_range = np.linalg.norm(scenario.xy[frame] - scenario.xy[frame, ego], axis=1) <= eval_range_m
        gt = np.flatnonzero(scenario.valid[frame] & is_target & in_range & future_valid.all(axis=1))
        gt_boxes = np.column_stack([scenario.xy[frame, gt], scenario.size_m[gt, :2], scenario.yaw_rad[frame, gt]])
        forecast_boxes = np.column_stack([arrays["state_xy_m"], arrays["size_m"][:, :2].astype(np.float64), arrays["yaw_rad"].astype(np.float64)])
        match = greedy_match(rotated_bev_iou(gt_boxes, forecast_boxes), config.iou_threshold)
        per_timestamp.append(timestamp_metrics(future_xy[gt], mean_xy, match, config.tsr_threshold_m))
    return aggregate(per_timestamp)
