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

A run's records are scored in batches (`score_records`: the ground truth of all their (time, object)
pairs gathered at once, every record's candidate box pairs in one IoU call, one greedy pass), with
the numbers of scoring each record alone bit for bit: each sum runs over the same values in the
same order as the per-timestamp functions of metrics.py, which stay the reference.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from launcher.evaluation.iou import paired_bev_iou
from launcher.evaluation.metrics import TSR_THRESHOLD_M, UNMATCHED, AggregateMetrics, TimestampMetrics, aggregate, grouped_timestamp_metrics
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


# How much a batch of records may gather: its (time, object) ground-truth samples plus its candidate
# (object, forecast) box pairs, summed over its records (the default scenario's 83 objects and
# 20-step horizon: some 600 records a batch, about 20 MB of arrays at its peak).
BATCH_ELEMENTS = 2_000_000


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
    own setting also carries its metrics per object class of the ground truth (`by_class`).
    """
    return score_records(scenario, ego_index, [record], eval_range_m, config)[0]


def score_records(
    scenario: Scenario,
    ego_index: int,
    records: Sequence[ForecastRecord],
    eval_range_m: float,
    config: EvaluationConfig,
) -> list[dict[str, TimestampMetrics]]:
    """`score_record` of each record, in order, computed in batches: the records of one kind (setting,
    horizon, step, which variances they carry) are scored together (BATCH_ELEMENTS bounds a batch), with
    the ground truth of all their (time, object) pairs gathered in one call and their boxes matched
    in one IoU call. The numbers are bit for bit those of scoring each record alone: every sum runs
    over the same values in the same order as `timestamp_metrics`; the per-class metrics are
    `grouped_timestamp_metrics` itself."""
    results: list[dict[str, TimestampMetrics] | None] = [None] * len(records)
    kinds: dict[tuple[Any, ...], list[int]] = collections.defaultdict(list)
    for index, record in enumerate(records):
        kinds[_batch_kind(record)].append(index)
    is_iv = scenario.is_iv
    for indices in kinds.values():
        for chunk in _batches(scenario, [records[i] for i in indices], indices):
            scored = _score_batch(scenario, is_iv, ego_index, [records[i] for i in chunk], eval_range_m, config)
            for index, metrics in zip(chunk, scored, strict=True):
                results[index] = metrics
    return [metrics for metrics in results if metrics is not None]


def _batch_kind(record: ForecastRecord) -> tuple[Any, ...]:
    """What records must share to be scored together."""
    return (
        record.setting,
        record.mean_xy_m.shape[1],
        record.step_s,
        record.var_xy_m2 is None,
        record.local_var_xy_m2 is None,
    )


def _batches(scenario: Scenario, records: list[ForecastRecord], indices: list[int]) -> list[list[int]]:
    """`indices` (of `records`, in order) cut into runs of at most BATCH_ELEMENTS gathered elements
    (at least one record each): a record gathers horizon x objects samples and up to objects x
    forecasts pairs."""
    batches: list[list[int]] = [[]]
    elements = 0
    for index, record in zip(indices, records, strict=True):
        n_forecasts, horizon = record.mean_xy_m.shape[:2]
        size = scenario.n_objects * (horizon + n_forecasts)
        if batches[-1] and elements + size > BATCH_ELEMENTS:
            batches.append([])
            elements = 0
        batches[-1].append(index)
        elements += size
    return [batch for batch in batches if batch]


def _segments(owner: NDArrayInt, n_records: int) -> NDArrayInt:
    """(R + 1,) bounds of each record's rows in `owner`, rows sorted by record."""
    return np.searchsorted(owner, np.arange(n_records + 1))


@dataclasses.dataclass(frozen=True)
class _Rows:
    """Matched (ground truth, forecast) rows of a batch, sorted by record: their errors at each
    horizon step and, with variances, their squared Mahalanobis distances."""

    record: NDArrayInt  # (K,) the record of each row
    error_m: NDArrayFloat  # (K, H)
    m2: NDArrayFloat | None  # (K, H)

    def select(self, keep: NDArrayInt) -> _Rows:
        return _Rows(self.record[keep], self.error_m[keep], None if self.m2 is None else self.m2[keep])


def _matched_rows(record: NDArrayInt, gt_future: NDArrayFloat, forecast: NDArrayFloat, variance: NDArrayFloat | None, name: str) -> _Rows:
    """The rows' errors as timestamp_metrics and coverage_counts compute them (gt_future: (K, H, 2)
    truth, forecast: (K, H, 2) matched forecast, variance: its (K, H, 2) variances or None)."""
    if not np.all(np.isfinite(forecast)):
        raise ValueError(f"{name} has non-finite values at steps used by matched targets.")
    diff = forecast - gt_future
    m2 = None
    if variance is not None:
        m2 = np.sum(diff * diff / np.maximum(variance, 1e-12), axis=-1)
    return _Rows(record=record, error_m=np.linalg.norm(diff, axis=-1), m2=m2)


def _timestamp_metrics(
    rows: _Rows, n_gt: NDArrayInt, tsr_threshold_m: float, horizon: int, by_class: list[dict[str, TimestampMetrics]] | None = None
) -> list[TimestampMetrics]:
    """timestamp_metrics (with coverage_counts where the rows have variances) of each record of a
    batch, from its matched rows and its (R,) ground-truth count, every step valid."""
    n_records = n_gt.size
    bounds = _segments(rows.record, n_records).tolist()
    final_m = np.ascontiguousarray(rows.error_m[:, -1])
    successes = np.bincount(rows.record[final_m <= tsr_threshold_m], minlength=n_records).tolist()
    in_1 = in_2 = [0] * n_records
    if rows.m2 is not None:
        in_1 = np.bincount(rows.record, weights=np.count_nonzero(rows.m2 <= 1.0, axis=1), minlength=n_records).astype(np.int64).tolist()
        in_2 = np.bincount(rows.record, weights=np.count_nonzero(rows.m2 <= 4.0, axis=1), minlength=n_records).astype(np.int64).tolist()
    no_steps = np.full(horizon, math.nan)
    out = []
    for r, num_gt in enumerate(n_gt.tolist()):
        lo, hi = bounds[r], bounds[r + 1]
        k = hi - lo
        if k:
            error_m = rows.error_m[lo:hi]
            ade_m, fde_m, by_step_m = float(error_m.sum() / (k * horizon)), float(final_m[lo:hi].mean()), error_m.sum(axis=0) / k
        else:
            ade_m, fde_m, by_step_m = math.nan, math.nan, no_steps.copy()
        scored = (k * horizon, in_1[r], in_2[r]) if rows.m2 is not None and k else (0, 0, 0)
        out.append(
            TimestampMetrics(
                ade_m=ade_m,
                fde_m=fde_m,
                mr=(num_gt - k) / num_gt if num_gt else math.nan,
                tsr=successes[r] / num_gt if num_gt else math.nan,
                n_gt=num_gt,
                n_matched=k,
                n_steps_scored=scored[0],
                n_in_1_sigma=scored[1],
                n_in_2_sigma=scored[2],
                error_by_step_m=by_step_m,
                by_class=by_class[r] if by_class is not None else {},
            )
        )
    return out


def _class_metrics(
    n_records: int,
    gt_record: NDArrayInt,
    gt_class: NDArrayInt,
    gt_future: NDArrayFloat,
    mean_xy: NDArrayFloat,
    var_xy: NDArrayFloat | None,
    match: NDArrayInt,
    tsr_threshold_m: float,
) -> list[dict[str, TimestampMetrics]]:
    """Each record's metrics per object class of its ground truth (by lower-case class name):
    grouped_timestamp_metrics over (record, class) groups of the batch, whose matching stays the
    one over all classes (a class's MR is the share of its ground truth no forecast matched, its TSR
    has that class's ground truth as denominator)."""
    n_classes = len(_CLASS_NAMES)
    grouped = grouped_timestamp_metrics(gt_future, mean_xy, match, gt_record * n_classes + gt_class, tsr_threshold_m, var_xy)
    out: list[dict[str, TimestampMetrics]] = [{} for _ in range(n_records)]
    for label, metrics in grouped.items():
        out[label // n_classes][_CLASS_NAMES[label % n_classes]] = metrics
    return out


_CLASS_NAMES = tuple(cls.name.lower() for cls in sorted(ObjectClass))  # by class value


def _greedy_match_pairs(
    pair_record: NDArrayInt, pair_gt: NDArrayInt, pair_forecast: NDArrayInt, iou: NDArrayFloat, threshold: float, n_gt: int
) -> NDArrayInt:
    """greedy_match of every record of a batch at once: (n_gt,) the (batch-wide) forecast row matched
    to each ground-truth row, or UNMATCHED. The candidate pairs come in row-major order per record;
    each record's eligible pairs are visited best IoU first, ties in that order, as greedy_match does."""
    eligible = np.flatnonzero(iou >= threshold)  # NaN never
    order = eligible[np.lexsort((eligible, -iou[eligible], pair_record[eligible]))]
    match = [UNMATCHED] * n_gt
    taken = set()
    for g, p in zip(pair_gt[order].tolist(), pair_forecast[order].tolist(), strict=True):
        if match[g] == UNMATCHED and p not in taken:
            match[g] = p
            taken.add(p)
    return np.array(match, dtype=np.int64)


def _score_batch(
    scenario: Scenario,
    is_iv: NDArrayBool,
    ego_index: int,
    records: list[ForecastRecord],
    eval_range_m: float,
    config: EvaluationConfig,
) -> list[dict[str, TimestampMetrics]]:
    """score_record of records of one kind (`_batch_kind`), batched."""
    n_records = len(records)
    step_s, horizon = records[0].step_s, records[0].mean_xy_m.shape[1]
    # The forecast's physical anchor is the capture time of the sensor frame it was made from,
    # whatever its clock said.
    anchors_ns = np.array([anchor_time_ns(scenario, record) for record in records], dtype=np.int64)
    t = scenario.timestamps_ns
    outside = np.flatnonzero((anchors_ns < t[0]) | (anchors_ns > t[-1]))
    if outside.size:
        record, anchor_ns = records[int(outside[0])], int(anchors_ns[outside[0]])
        raise ValueError(
            f"{record.setting} record of {record.vehicle} at tick {record.tick}: its sensor frame's GPS time {anchor_ns} ns "
            f"is outside scenario {scenario.name!r}'s span [{int(t[0])}, {int(t[-1])}] ns"
        )
    xy_m, yaw_rad, valid = scenario.poses_at(anchors_ns)  # (R, N, 2), (R, N), (R, N)
    offsets_ns = np.round(np.arange(1, horizon + 1) * step_s * NS_PER_S).astype(np.int64)
    future_xy, future_valid = scenario.positions_at((anchors_ns[:, None] + offsets_ns).reshape(-1))
    future_xy = future_xy.reshape(n_records, horizon, -1, 2)
    in_range = np.linalg.norm(xy_m - xy_m[:, ego_index : ego_index + 1], axis=-1) <= eval_range_m
    scored = valid & ~is_iv & in_range & future_valid.reshape(n_records, horizon, -1).all(axis=1)
    history_steps = int(np.ceil(config.min_history_s / step_s - 1e-9))
    if history_steps > 0:  # the protocol's past: present at every step back (never before the timeline)
        back_ns = np.round(np.arange(1, history_steps + 1) * step_s * NS_PER_S).astype(np.int64)
        _, past_valid = scenario.positions_at((anchors_ns[:, None] - back_ns).reshape(-1))
        scored &= past_valid.reshape(n_records, history_steps, -1).all(axis=1)
    gt_record, gt_object = np.nonzero(scored)  # record-major, objects in order: each record's flatnonzero
    gt_future = future_xy[gt_record, :, gt_object]  # (G, H, 2)
    gt_boxes = np.column_stack([xy_m[gt_record, gt_object], scenario.size_m[gt_object, :2], yaw_rad[gt_record, gt_object]])

    n_forecasts = np.array([record.mean_xy_m.shape[0] for record in records], dtype=np.int64)
    forecast_start = np.concatenate([[0], np.cumsum(n_forecasts)])
    forecast_boxes = np.column_stack(
        [
            np.concatenate([record.state_xy_m for record in records]),
            np.concatenate([record.size_m[:, :2] for record in records]).astype(np.float64),
            np.concatenate([record.yaw_rad for record in records]).astype(np.float64),
        ]
    )
    mean_xy = np.concatenate([record.mean_xy_m for record in records]).astype(np.float64)
    var_xy = None if records[0].var_xy_m2 is None else np.concatenate([record.var_xy_m2 for record in records]).astype(np.float64)

    # Every (ground truth, forecast) pair of each record, row-major as rotated_bev_iou's matrix.
    n_gt = np.bincount(gt_record, minlength=n_records)
    gt_start = np.concatenate([[0], np.cumsum(n_gt)])
    n_pairs = n_gt * n_forecasts
    pair_record = np.repeat(np.arange(n_records), n_pairs)
    local = np.arange(pair_record.size) - np.repeat(np.cumsum(n_pairs) - n_pairs, n_pairs)
    width = n_forecasts[pair_record]  # > 0 wherever a record has pairs
    pair_gt = gt_start[pair_record] + local // width
    pair_forecast = forecast_start[pair_record] + local % width
    iou = paired_bev_iou(gt_boxes, forecast_boxes, pair_gt, pair_forecast)
    match = _greedy_match_pairs(pair_record, pair_gt, pair_forecast, iou, config.iou_threshold, int(gt_record.size))

    matched = match != UNMATCHED
    gt_rows = np.flatnonzero(matched)
    rows = _matched_rows(
        gt_record[gt_rows],
        gt_future[gt_rows],
        mean_xy[match[gt_rows]],
        None if var_xy is None else var_xy[match[gt_rows]],
        "forecast_future_xy",
    )
    setting = records[0].setting
    gt_class = scenario.object_class[gt_object].astype(np.int64)
    by_class = _class_metrics(n_records, gt_record, gt_class, gt_future, mean_xy, var_xy, match, config.tsr_threshold_m)
    own = _timestamp_metrics(rows, n_gt, config.tsr_threshold_m, horizon, by_class)
    results = [{setting: metrics} for metrics in own]
    if setting == "fusion":
        for name, values in _breakdown(records, match[gt_rows], rows, gt_future[gt_rows], config, horizon).items():
            for result, metrics in zip(results, values, strict=True):
                result[name] = metrics
    return results


def _breakdown(
    records: list[ForecastRecord], forecast_of_row: NDArrayInt, rows: _Rows, gt_future: NDArrayFloat, config: EvaluationConfig, horizon: int
) -> dict[str, list[TimestampMetrics]]:
    """The node breakdown (BREAKDOWN_SETTINGS) of fusion records, each over the batch's matched rows
    (`rows`, their (K,) forecast rows and (K, H, 2) truth) whose forecast is one of its nodes."""
    for record in records:
        if record.category is None or record.pooled is None or record.local_mean_xy_m is None:
            raise MessageError(
                f"fusion record of {record.vehicle} at tick {record.tick} lacks its node flags (category, pooled, local_mean_xy_m)"
            )
    category = np.concatenate([record.category for record in records])
    pooled = np.concatenate([record.pooled for record in records]).astype(bool)
    local_l = np.flatnonzero(((category == _CATEGORY_L) & pooled)[forecast_of_row])
    local_s = np.flatnonzero((category == _CATEGORY_S)[forecast_of_row])
    # The L nodes' own (local) forecasts: errors of their own; the fused ones are the rows' errors.
    local_forecast = forecast_of_row[local_l]
    local_mean = np.concatenate([record.local_mean_xy_m for record in records]).astype(np.float64)[local_forecast]
    local_var = None
    if records[0].local_var_xy_m2 is not None:
        local_var = np.concatenate([record.local_var_xy_m2 for record in records]).astype(np.float64)[local_forecast]
    subsets = {
        "fusion_L_ego": _matched_rows(rows.record[local_l], gt_future[local_l], local_mean, local_var, "local_mean_xy_m"),
        "fusion_L_fused": rows.select(local_l),
        "fusion_S": rows.select(local_s),
    }
    return {
        name: _timestamp_metrics(subset, np.bincount(subset.record, minlength=len(records)), config.tsr_threshold_m, horizon)
        for name, subset in subsets.items()
    }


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
    for scored in score_records(scenario, ego, records, eval_range_m, config):
        for setting, metrics in scored.items():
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
