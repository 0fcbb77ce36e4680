"""Trajectory-forecast metrics of paper section 4.5: matching, ADE, FDE, MR and TSR.

Per timestamp t, ground-truth boxes are matched one-to-one to forecast boxes by greedy IoU
matching; ADE/FDE are averaged over the matched targets, MR is the unmatched fraction of the
ground truth and TSR is the fraction of the ground truth that is matched *and* ends within
`tsr_threshold_m` of the truth. Reported numbers are means of these per-timestamp values. With the
forecasts' variances, the calibration (share of matched forecast steps whose truth lies inside the
1- and 2-sigma ellipses) is pooled over all timestamps.

All functions are pure: they read their arguments and return new values.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from vehicle_agent.scenario.model import ObjectClass
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

UNMATCHED = -1
TSR_THRESHOLD_M = 0.5
_JSON_DECIMALS = 6


def greedy_match(iou: NDArrayFloat, threshold: float) -> NDArrayInt:
    """Match ground-truth boxes to forecast boxes one-to-one, best IoU first.

    Pairs are visited in descending IoU order; a pair is taken when both its ground truth and
    its forecast are still free and its IoU >= `threshold`. This differs from the paper's
    per-ground-truth argmax only where that argmax would hand one forecast to two targets.
    Equal IoUs are visited in row-major order (lower ground-truth index, then lower forecast
    index first), so the result is deterministic. NaN IoUs are never eligible.

    Args:
        iou: (G, P) IoU of ground-truth box g with forecast box p.
        threshold: lambda_match in (0, 1].

    Returns:
        (G,) int64: the forecast index matched to each ground-truth box, or -1 (UNMATCHED).

    Raises:
        ValueError: `iou` is not 2-D, or `threshold` is outside (0, 1].
    """
    iou = np.asarray(iou, dtype=np.float64)
    if iou.ndim != 2:
        raise ValueError(f"iou must have shape (G, P); got shape {iou.shape}.")
    # `not (0 < t <= 1)` also rejects NaN.
    if not (0.0 < threshold <= 1.0):
        raise ValueError(f"threshold must lie in (0, 1]; got {threshold!r}.")

    num_gt, num_forecast = iou.shape
    match = np.full(num_gt, UNMATCHED, dtype=np.int64)
    eligible_gt, eligible_forecast = np.nonzero(iou >= threshold)  # row-major order
    if eligible_gt.size == 0:
        return match
    order = np.argsort(-iou[eligible_gt, eligible_forecast], kind="stable")

    forecast_taken = np.zeros(num_forecast, dtype=np.bool_)
    num_matched = 0
    max_matches = min(num_gt, num_forecast)
    # Greedy assignment is inherently sequential; the loop runs over eligible pairs only.
    for g, p in zip(eligible_gt[order].tolist(), eligible_forecast[order].tolist()):
        if match[g] != UNMATCHED or forecast_taken[p]:
            continue
        match[g] = p
        forecast_taken[p] = True
        num_matched += 1
        if num_matched == max_matches:
            break
    return match


@dataclasses.dataclass(frozen=True)
class TimestampMetrics:
    """Metrics at one timestamp t.

    ade_m / fde_m are NaN when nothing contributes to them (no matched target, or no valid
    step); mr / tsr are NaN when there is no ground truth at t.
    """

    ade_m: float
    fde_m: float
    mr: float
    tsr: float
    n_gt: int
    n_matched: int
    # calibration of the forecasts' variances over the matched targets' valid steps: how many lie
    # inside the 1- and 2-sigma ellipses (0 / 0 / 0 when no variances were given)
    n_steps_scored: int = 0
    n_in_1_sigma: int = 0
    n_in_2_sigma: int = 0
    # (T,) mean displacement at each horizon step over the matched targets valid there (NaN: none)
    error_by_step_m: NDArrayFloat = dataclasses.field(default_factory=lambda: np.zeros(0))
    # the same metrics over the ground truth of each object class present at t (by class name)
    by_class: dict[str, TimestampMetrics] = dataclasses.field(default_factory=dict)


def coverage_counts(
    gt_future_xy: NDArrayFloat,
    forecast_future_xy: NDArrayFloat,
    forecast_var_xy: NDArrayFloat,
    match: NDArrayInt,
    gt_future_valid: NDArrayBool | None = None,
) -> tuple[int, int, int]:
    """(steps scored, steps inside 1 sigma, inside 2 sigma) of the matched targets: the truth's squared
    Mahalanobis distance m2 = dx^2 / vx + dy^2 / vy under each forecast step's per-axis variances,
    inside k sigma when m2 <= k^2 (a calibrated 2-D Gaussian puts 39.3 % / 86.5 % there)."""
    rows = np.flatnonzero(np.asarray(match) != UNMATCHED)
    if rows.size == 0:
        return 0, 0, 0
    diff = np.asarray(forecast_future_xy, dtype=np.float64)[match[rows]] - np.asarray(gt_future_xy, dtype=np.float64)[rows]
    var = np.maximum(np.asarray(forecast_var_xy, dtype=np.float64)[match[rows]], 1e-12)
    m2 = np.sum(diff * diff / var, axis=-1)
    valid = np.ones(m2.shape, dtype=bool) if gt_future_valid is None else np.asarray(gt_future_valid)[rows]
    m2 = m2[valid]
    return int(m2.size), int(np.count_nonzero(m2 <= 1.0)), int(np.count_nonzero(m2 <= 4.0))


def _validate_match(match: NDArrayInt, num_gt: int, num_forecast: int) -> NDArrayInt:
    array = np.asarray(match)
    if array.shape != (num_gt,):
        raise ValueError(f"match must have shape ({num_gt},) to pair with gt_future_xy; got shape {array.shape}.")
    if array.size and not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"match of shape {array.shape} must hold integers; got dtype {array.dtype}.")
    array = array.astype(np.int64)
    if np.any((array < UNMATCHED) | (array >= num_forecast)):
        raise ValueError(
            f"match of shape {array.shape} must hold -1 or forecast indices in "
            f"[0, {num_forecast}); got values in [{array.min()}, {array.max()}]."
        )
    matched = array[array != UNMATCHED]
    if np.unique(matched).size != matched.size:
        raise ValueError(f"match of shape {array.shape} assigns one forecast to several ground-truth targets; matching must be one-to-one.")
    return array


def timestamp_metrics(
    gt_future_xy: NDArrayFloat,
    forecast_future_xy: NDArrayFloat,
    match: NDArrayInt,
    tsr_threshold_m: float = TSR_THRESHOLD_M,
    gt_future_valid: NDArrayBool | None = None,
) -> TimestampMetrics:
    """ADE, FDE, MR and TSR at one timestamp t.

    With K matched targets and every step valid:
        ADE = sum_k sum_s ||f_k(s) - g_k(s)|| / (K T),   FDE = sum_k ||f_k(T) - g_k(T)|| / K,
        MR = (G - K) / G,   TSR = #{k matched : ||f_k(T) - g_k(T)|| <= tsr_threshold_m} / G.

    Missing ground truth (`gt_future_valid` False at a step), chosen so that a gap in the
    annotations never counts as an error of the forecast:
      * ADE pools the valid steps of all matched targets: the sum of their errors divided by
        their count (this is the paper's 1/(K T) when all steps are valid). NaN if no matched
        target has a valid step.
      * FDE averages only over matched targets whose final step (t+T) is valid; NaN if none.
      * TSR keeps all G ground-truth targets in the denominator; a matched target with an
        invalid final step cannot be checked and counts as a failure.
      * MR depends only on the matching and ignores the mask.
    Positions at invalid ground-truth steps are ignored and may be NaN.

    Args:
        gt_future_xy: (G, T, 2) true positions of the ground-truth targets at t+1..t+T [m].
        forecast_future_xy: (P, T, 2) forecast positions at the same timestamps [m].
        match: (G,) int, forecast index per ground-truth target or -1, e.g. from greedy_match.
        tsr_threshold_m: lambda_tsr, final-displacement success threshold (inclusive) [m].
        gt_future_valid: optional (G, T) bool, True where the ground truth exists.

    Raises:
        ValueError: a shape does not fit, `match` is out of range or not one-to-one,
            `tsr_threshold_m` is negative or non-finite, or a position that is used is not finite.
    """
    gt_xy = np.asarray(gt_future_xy, dtype=np.float64)
    forecast_xy = np.asarray(forecast_future_xy, dtype=np.float64)
    if gt_xy.ndim != 3 or gt_xy.shape[2] != 2 or gt_xy.shape[1] < 1:
        raise ValueError(f"gt_future_xy must have shape (G, T, 2) with T >= 1; got shape {gt_xy.shape}.")
    num_gt, horizon = gt_xy.shape[:2]
    if forecast_xy.ndim != 3 or forecast_xy.shape[1:] != (horizon, 2):
        raise ValueError(
            f"forecast_future_xy must have shape (P, {horizon}, 2) to match gt_future_xy {gt_xy.shape}; got shape {forecast_xy.shape}."
        )
    match = _validate_match(match, num_gt, forecast_xy.shape[0])
    if not (math.isfinite(tsr_threshold_m) and tsr_threshold_m >= 0.0):
        raise ValueError(f"tsr_threshold_m must be a finite value >= 0; got {tsr_threshold_m!r}.")
    if gt_future_valid is None:
        valid = np.ones((num_gt, horizon), dtype=np.bool_)
    else:
        valid = np.asarray(gt_future_valid)
        if valid.shape != (num_gt, horizon) or valid.dtype != np.bool_:
            raise ValueError(
                f"gt_future_valid must be a bool array of shape ({num_gt}, {horizon}); got shape {valid.shape} and dtype {valid.dtype}."
            )

    is_matched = match != UNMATCHED
    num_matched = int(np.count_nonzero(is_matched))
    matched_valid = valid[is_matched]  # (K, T)
    matched_gt_xy = gt_xy[is_matched]
    matched_forecast_xy = forecast_xy[match[is_matched]]
    if not np.all(np.isfinite(matched_gt_xy[matched_valid])):
        raise ValueError(f"gt_future_xy of shape {gt_xy.shape} has non-finite values at valid steps.")
    if not np.all(np.isfinite(matched_forecast_xy[matched_valid])):
        raise ValueError(f"forecast_future_xy of shape {forecast_xy.shape} has non-finite values at steps used by matched targets.")

    # Invalid steps are zeroed before the norm so NaN placeholders cannot leak into sums.
    diff_m = np.where(matched_valid[..., None], matched_forecast_xy - matched_gt_xy, 0.0)
    error_m = np.linalg.norm(diff_m, axis=-1)  # (K, T)

    num_valid_steps = int(np.count_nonzero(matched_valid))
    ade_m = float(error_m.sum() / num_valid_steps) if num_valid_steps else math.nan

    final_valid = matched_valid[:, -1]
    final_error_m = error_m[final_valid, -1]
    fde_m = float(final_error_m.mean()) if final_error_m.size else math.nan

    if num_gt:
        mr = (num_gt - num_matched) / num_gt
        tsr = int(np.count_nonzero(final_error_m <= tsr_threshold_m)) / num_gt
    else:
        mr = tsr = math.nan
    valid_per_step = matched_valid.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        error_by_step_m = np.where(valid_per_step > 0, error_m.sum(axis=0) / valid_per_step, math.nan)
    return TimestampMetrics(ade_m=ade_m, fde_m=fde_m, mr=mr, tsr=tsr, n_gt=num_gt, n_matched=num_matched, error_by_step_m=error_by_step_m)


def grouped_timestamp_metrics(
    gt_future_xy: NDArrayFloat,
    forecast_future_xy: NDArrayFloat,
    match: NDArrayInt,
    group: NDArrayInt,
    tsr_threshold_m: float = TSR_THRESHOLD_M,
    forecast_var_xy: NDArrayFloat | None = None,
) -> dict[int, TimestampMetrics]:
    """`timestamp_metrics` (with `coverage_counts` where variances are given) over the ground truth
    of each group value present, in one vectorized pass: the same numbers as calling them on each
    group's rows (the matching stays the one over all groups), for ground truth valid at every
    step (the evaluation scores only such targets). group: (G,) int labels, e.g. object classes."""
    gt_xy = np.asarray(gt_future_xy, dtype=np.float64)
    forecast_xy = np.asarray(forecast_future_xy, dtype=np.float64)
    num_gt, horizon = gt_xy.shape[:2]
    match = _validate_match(match, num_gt, forecast_xy.shape[0])
    labels, group_of_row = np.unique(np.asarray(group), return_inverse=True)
    group_of_row = group_of_row.reshape(-1)
    n_groups = labels.size
    is_matched = match != UNMATCHED
    rows = np.flatnonzero(is_matched)
    diff = forecast_xy[match[rows]] - gt_xy[rows]  # (K, T, 2)
    error_m = np.linalg.norm(diff, axis=-1)  # (K, T)
    in_group = group_of_row[rows]
    n_gt = np.bincount(group_of_row, minlength=n_groups)
    n_matched = np.bincount(in_group, minlength=n_groups)
    step_sums = np.zeros((n_groups, horizon))
    np.add.at(step_sums, in_group, error_m)
    final_sum = np.bincount(in_group, weights=error_m[:, -1], minlength=n_groups) if rows.size else np.zeros(n_groups)
    successes = np.bincount(in_group[error_m[:, -1] <= tsr_threshold_m], minlength=n_groups) if rows.size else np.zeros(n_groups)
    in_1 = in_2 = np.zeros(n_groups, dtype=np.int64)
    if forecast_var_xy is not None and rows.size:
        var = np.maximum(np.asarray(forecast_var_xy, dtype=np.float64)[match[rows]], 1e-12)
        m2 = np.sum(diff * diff / var, axis=-1)  # (K, T)
        in_1 = np.bincount(in_group, weights=np.count_nonzero(m2 <= 1.0, axis=1), minlength=n_groups).astype(np.int64)
        in_2 = np.bincount(in_group, weights=np.count_nonzero(m2 <= 4.0, axis=1), minlength=n_groups).astype(np.int64)
    out = {}
    for g, label in enumerate(labels.tolist()):
        k = int(n_matched[g])
        scored = k * horizon if forecast_var_xy is not None else 0
        out[int(label)] = TimestampMetrics(
            ade_m=float(step_sums[g].sum() / (k * horizon)) if k else math.nan,
            fde_m=float(final_sum[g] / k) if k else math.nan,
            mr=(int(n_gt[g]) - k) / int(n_gt[g]),
            tsr=int(successes[g]) / int(n_gt[g]),
            n_gt=int(n_gt[g]),
            n_matched=k,
            n_steps_scored=scored,
            n_in_1_sigma=int(in_1[g]),
            n_in_2_sigma=int(in_2[g]),
            error_by_step_m=step_sums[g] / k if k else np.full(horizon, math.nan),
        )
    return out


def _json_float(value: float) -> float | None:
    return None if math.isnan(value) else round(value, _JSON_DECIMALS)


@dataclasses.dataclass(frozen=True)
class AggregateMetrics:
    """Means of per-timestamp metrics over the timestamps where each is defined.

    tsr_0_5 is the mean of TimestampMetrics.tsr, which is TSR_0.5 when those were computed
    with the default tsr_threshold_m = 0.5. n_gt / n_matched are totals over all timestamps.
    """

    ade_m: float
    fde_m: float
    mr: float
    tsr_0_5: float
    n_gt: int
    n_matched: int
    n_timestamps: int
    in_1_sigma: float = math.nan  # share of the matched targets' forecast steps whose truth is inside 1 sigma
    in_2_sigma: float = math.nan
    # (H,) ADE at each horizon step: per step, the mean over timestamps where it is defined, as ADE
    ade_by_step_m: tuple[float, ...] = ()
    # the same aggregate per object class, over the timestamps where that class had ground truth
    by_class: dict[str, AggregateMetrics] = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The reported numbers: floats rounded to 6 decimals, NaN as None (JSON null); `by_class`
        only when some class was scored."""
        out: dict[str, Any] = {
            "ade_m": _json_float(self.ade_m),
            "fde_m": _json_float(self.fde_m),
            "mr": _json_float(self.mr),
            "tsr_0_5": _json_float(self.tsr_0_5),
            "n_gt": self.n_gt,
            "n_matched": self.n_matched,
            "in_1_sigma": _json_float(self.in_1_sigma),
            "in_2_sigma": _json_float(self.in_2_sigma),
            "ade_by_step_m": [_json_float(value) for value in self.ade_by_step_m],
        }
        if self.by_class:
            out["by_class"] = {name: metrics.to_json() for name, metrics in self.by_class.items()}
        return out


def _mean_where_defined(values: NDArrayFloat) -> float:
    defined = values[~np.isnan(values)]
    return float(defined.mean()) if defined.size else math.nan


def aggregate(per_timestamp: Sequence[TimestampMetrics]) -> AggregateMetrics:
    """The paper's "averages over timestamps".

    Each metric is the unweighted mean of its per-timestamp values over the timestamps where
    it is defined (not NaN), so a timestamp with many targets weighs as much as one with few.
    A metric defined at no timestamp (or an empty sequence) is NaN. Each class of `by_class` is
    aggregated the same way over the timestamps where that class had ground truth.
    """

    def column(name: str) -> NDArrayFloat:
        return np.array([getattr(m, name) for m in per_timestamp], dtype=np.float64)

    scored = sum(m.n_steps_scored for m in per_timestamp)
    # Records of one setting normally share a horizon; shorter ones count at their own steps only.
    n_steps = max((m.error_by_step_m.size for m in per_timestamp), default=0)
    by_step = np.full((len(per_timestamp), n_steps), np.nan)
    for row, m in enumerate(per_timestamp):
        by_step[row, : m.error_by_step_m.size] = m.error_by_step_m
    return AggregateMetrics(
        ade_m=_mean_where_defined(column("ade_m")),
        fde_m=_mean_where_defined(column("fde_m")),
        mr=_mean_where_defined(column("mr")),
        tsr_0_5=_mean_where_defined(column("tsr")),
        n_gt=sum(m.n_gt for m in per_timestamp),
        n_matched=sum(m.n_matched for m in per_timestamp),
        n_timestamps=len(per_timestamp),
        # pooled over every scored step (the forecasts' calibration, not a per-timestamp score)
        in_1_sigma=sum(m.n_in_1_sigma for m in per_timestamp) / scored if scored else math.nan,
        in_2_sigma=sum(m.n_in_2_sigma for m in per_timestamp) / scored if scored else math.nan,
        ade_by_step_m=tuple(_mean_where_defined(by_step[:, k]) for k in range(n_steps)),
        by_class=_aggregate_by_class(per_timestamp),
    )


def _aggregate_by_class(per_timestamp: Sequence[TimestampMetrics]) -> dict[str, AggregateMetrics]:
    classes: dict[str, list[TimestampMetrics]] = {}
    for m in per_timestamp:
        for name, metrics in m.by_class.items():
            classes.setdefault(name, []).append(metrics)
    order = {cls.name.lower(): cls.value for cls in ObjectClass}
    return {name: aggregate(classes[name]) for name in sorted(classes, key=lambda name: (order.get(name, len(order)), name))}
