"""Hand-computed cases for launcher.evaluation.metrics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from launcher.evaluation.iou import rotated_bev_iou
from launcher.evaluation.metrics import (
    AggregateMetrics,
    TimestampMetrics,
    aggregate,
    coverage_counts,
    greedy_match,
    timestamp_metrics,
)

NAN = math.nan


# --------------------------------------------------------------------------- greedy_match


@pytest.mark.parametrize(
    ("iou", "threshold", "expected"),
    [
        # Per-GT argmax would give both GTs forecast 0; greedy takes (0, 0) = 0.9 first, then
        # GT 1 falls back to forecast 1 (0.7).
        ([[0.9, 0.1], [0.8, 0.7]], 0.5, [0, 1]),
        # Greedy, not optimal: (0, 0) = 0.9 goes first and leaves GT 1 nothing, although
        # (0, 1) + (1, 0) would match both.
        ([[0.9, 0.8], [0.85, 0.0]], 0.5, [0, -1]),
        ([[0.5]], 0.5, [0]),
        ([[0.5]], 0.5000001, [-1]),
        ([[1.0]], 1.0, [0]),
        ([[0.2, 0.4], [0.49, 0.0]], 0.5, [-1, -1]),
        # All ties: row-major order gives (0, 0) then (1, 1).
        ([[0.6, 0.6], [0.6, 0.6]], 0.5, [0, 1]),
        # More GTs than forecasts.
        ([[0.6], [0.7], [0.8]], 0.5, [-1, -1, 0]),
        # More forecasts than GTs, best forecast not first.
        ([[0.1, 0.3, 0.9, 0.6]], 0.5, [2]),
        ([[NAN, 0.7]], 0.5, [1]),
    ],
    ids=[
        "argmax-would-double-assign",
        "greedy-not-optimal",
        "threshold-equality",
        "just-below-threshold",
        "threshold-one",
        "no-eligible-pairs",
        "ties-row-major",
        "more-gt-than-forecasts",
        "more-forecasts-than-gt",
        "nan-ineligible",
    ],
)
def test_greedy_match(iou: list[list[float]], threshold: float, expected: list[int]) -> None:
    match = greedy_match(np.array(iou), threshold)
    assert match.dtype == np.int64
    np.testing.assert_array_equal(match, expected)


@pytest.mark.parametrize(
    ("shape", "expected"),
    [((0, 3), []), ((3, 0), [-1, -1, -1]), ((0, 0), [])],
    ids=["no-gt", "no-forecasts", "both-empty"],
)
def test_greedy_match_empty(shape: tuple[int, int], expected: list[int]) -> None:
    match = greedy_match(np.zeros(shape), 0.5)
    assert match.shape == (shape[0],)
    np.testing.assert_array_equal(match, expected)


@pytest.mark.parametrize("threshold", [0.0, -0.1, 1.5, NAN], ids=["zero", "negative", "above-one", "nan"])
def test_greedy_match_rejects_threshold(threshold: float) -> None:
    with pytest.raises(ValueError, match="threshold"):
        greedy_match(np.ones((2, 2)), threshold)


def test_greedy_match_rejects_shape() -> None:
    with pytest.raises(ValueError, match=r"iou must have shape \(G, P\); got shape \(3,\)"):
        greedy_match(np.ones(3), 0.5)


# ---------------------------------------------------------------------- timestamp_metrics

# Three ground-truth targets, T = 2 steps.
GT_XY = np.array(
    [
        [[0.0, 0.0], [1.0, 0.0]],
        [[0.0, 5.0], [0.0, 6.0]],
        [[10.0, 10.0], [11.0, 10.0]],
    ]
)
# Forecast 0 follows GT 1: errors (0.6, 0.8) -> 1.0 at step 1, (0, 0.5) -> 0.5 at step 2.
# Forecast 1 follows GT 0: errors 0.3 at step 1, 0.4 at step 2.
FORECAST_XY = np.array(
    [
        [[0.6, 5.8], [0.0, 6.5]],
        [[0.0, 0.3], [1.0, 0.4]],
    ]
)


@pytest.mark.parametrize(
    ("match", "tsr_threshold_m", "expected"),
    [
        # GT 0 <- F1, GT 1 <- F0, GT 2 unmatched.
        # ADE = (0.3 + 0.4 + 1.0 + 0.5) / 4 = 0.55; FDE = (0.4 + 0.5) / 2 = 0.45;
        # MR = 1/3; TSR: 0.4 <= 0.5 and 0.5 <= 0.5 (equality counts) -> 2/3.
        ([1, 0, -1], 0.5, TimestampMetrics(0.55, 0.45, 1 / 3, 2 / 3, 3, 2)),
        # Same errors with a stricter threshold: only 0.4 <= 0.45 -> TSR 1/3.
        ([1, 0, -1], 0.45, TimestampMetrics(0.55, 0.45, 1 / 3, 1 / 3, 3, 2)),
        # Only GT 0 matched: ADE = (0.3 + 0.4) / 2 = 0.35; FDE 0.4; MR 2/3; TSR 1/3.
        ([1, -1, -1], 0.5, TimestampMetrics(0.35, 0.4, 2 / 3, 1 / 3, 3, 1)),
        # Nothing matched: no displacement error is defined, every GT is a miss.
        ([-1, -1, -1], 0.5, TimestampMetrics(NAN, NAN, 1.0, 0.0, 3, 0)),
    ],
    ids=["two-of-three", "tsr-stricter", "one-of-three", "none-matched"],
)
def test_timestamp_metrics(match: list[int], tsr_threshold_m: float, expected: TimestampMetrics) -> None:
    got = timestamp_metrics(GT_XY, FORECAST_XY, np.array(match), tsr_threshold_m)
    _assert_metrics_equal(got, expected)


def _assert_metrics_equal(got: TimestampMetrics, expected: TimestampMetrics) -> None:
    for field in dataclasses.fields(TimestampMetrics):
        if field.name == "error_by_step_m":  # test_ade_by_step_...
            continue
        got_value, expected_value = getattr(got, field.name), getattr(expected, field.name)
        if isinstance(expected_value, float) and math.isnan(expected_value):
            assert math.isnan(got_value), field.name
        else:
            assert got_value == pytest.approx(expected_value, abs=1e-12), field.name


@pytest.mark.parametrize(
    ("final_offset_m", "expected_tsr"),
    [(0.5, 1.0), (0.5 + 1e-9, 0.0), (0.25, 1.0)],
    ids=["equal-to-threshold", "just-above-threshold", "below-threshold"],
)
def test_tsr_threshold_equality(final_offset_m: float, expected_tsr: float) -> None:
    # One target, T = 1; the offset is along x so the error is exactly final_offset_m.
    gt_xy = np.array([[[3.0, 4.0]]])
    forecast_xy = np.array([[[3.0 + final_offset_m, 4.0]]])
    got = timestamp_metrics(gt_xy, forecast_xy, np.array([0]), tsr_threshold_m=0.5)
    assert got.tsr == expected_tsr
    assert got.fde_m == pytest.approx(final_offset_m, abs=1e-12)


def test_no_ground_truth() -> None:
    got = timestamp_metrics(np.zeros((0, 4, 2)), np.zeros((2, 4, 2)), np.zeros(0, dtype=np.int64))
    _assert_metrics_equal(got, TimestampMetrics(NAN, NAN, NAN, NAN, 0, 0))


# T = 3. GT 0 is missing at step 2, GT 1 at its final step (NaN placeholder there).
MASK_GT_XY = np.array(
    [
        [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]],
        [[0.0, 10.0], [0.0, 11.0], [NAN, NAN]],
    ]
)
MASK_VALID = np.array([[True, False, True], [True, True, False]])
# Errors: F0 vs GT 0 = [1, 99 (masked), 0.5]; F1 vs GT 1 = [3, 4, masked].
MASK_FORECAST_XY = np.array(
    [
        [[1.0, 0.0], [100.0, 0.0], [2.0, 0.5]],
        [[0.0, 13.0], [0.0, 15.0], [0.0, 12.0]],
    ]
)


@pytest.mark.parametrize(
    ("valid", "expected"),
    [
        # ADE pools valid steps: (1 + 0.5 + 3 + 4) / 4 = 2.125. FDE only has GT 0: 0.5.
        # TSR: GT 0 succeeds (0.5 <= 0.5); GT 1's final step is missing -> failure: 1/2.
        (MASK_VALID, TimestampMetrics(2.125, 0.5, 0.0, 0.5, 2, 2)),
        # GT 1 has no valid step at all: ADE = (1 + 0.5) / 2 = 0.75, FDE 0.5, TSR 1/2.
        (
            np.array([[True, False, True], [False, False, False]]),
            TimestampMetrics(0.75, 0.5, 0.0, 0.5, 2, 2),
        ),
        # Nothing valid: displacement errors undefined, matching still counts for MR.
        (np.zeros((2, 3), dtype=bool), TimestampMetrics(NAN, NAN, 0.0, 0.0, 2, 2)),
    ],
    ids=["partial-gaps", "one-target-all-missing", "all-missing"],
)
def test_validity_mask(valid: np.ndarray, expected: TimestampMetrics) -> None:
    got = timestamp_metrics(MASK_GT_XY, MASK_FORECAST_XY, np.array([0, 1]), gt_future_valid=valid)
    _assert_metrics_equal(got, expected)


def test_all_valid_mask_equals_no_mask() -> None:
    match = np.array([1, 0, -1])
    with_mask = timestamp_metrics(GT_XY, FORECAST_XY, match, gt_future_valid=np.ones((3, 2), dtype=bool))
    without = timestamp_metrics(GT_XY, FORECAST_XY, match)
    np.testing.assert_array_equal(with_mask.error_by_step_m, without.error_by_step_m)
    assert dataclasses.replace(with_mask, error_by_step_m=None) == dataclasses.replace(without, error_by_step_m=None)


@pytest.mark.parametrize(
    ("gt_xy", "forecast_xy", "match", "kwargs", "message"),
    [
        (np.zeros((3, 2)), np.zeros((1, 2, 2)), [0, -1, -1], {}, r"gt_future_xy .*\(3, 2\)"),
        (np.zeros((3, 0, 2)), np.zeros((1, 0, 2)), [0, -1, -1], {}, "gt_future_xy"),
        (
            np.zeros((3, 2, 2)),
            np.zeros((1, 3, 2)),
            [0, -1, -1],
            {},
            r"forecast_future_xy .*\(1, 3, 2\)",
        ),
        (np.zeros((3, 2, 2)), np.zeros((1, 2, 2)), [0, -1], {}, r"match .*\(2,\)"),
        (np.zeros((3, 2, 2)), np.zeros((1, 2, 2)), [1, -1, -1], {}, "forecast indices"),
        (np.zeros((3, 2, 2)), np.zeros((1, 2, 2)), [-2, -1, -1], {}, "forecast indices"),
        (np.zeros((3, 2, 2)), np.zeros((2, 2, 2)), [0, 0, -1], {}, "one-to-one"),
        (np.zeros((3, 2, 2)), np.zeros((1, 2, 2)), [0.0, -1.0, -1.0], {}, "integers"),
        (
            np.zeros((3, 2, 2)),
            np.zeros((1, 2, 2)),
            [0, -1, -1],
            {"gt_future_valid": np.ones((3, 3), dtype=bool)},
            r"gt_future_valid .*\(3, 3\)",
        ),
        (
            np.zeros((3, 2, 2)),
            np.zeros((1, 2, 2)),
            [0, -1, -1],
            {"tsr_threshold_m": -0.5},
            "tsr_threshold_m",
        ),
        (
            np.full((3, 2, 2), NAN),
            np.zeros((1, 2, 2)),
            [0, -1, -1],
            {},
            "non-finite values at valid steps",
        ),
    ],
    ids=[
        "gt-2d",
        "gt-zero-horizon",
        "horizon-mismatch",
        "match-length",
        "match-out-of-range",
        "match-below-minus-one",
        "match-not-one-to-one",
        "match-float",
        "mask-shape",
        "negative-tsr-threshold",
        "nan-at-valid-step",
    ],
)
def test_timestamp_metrics_validation(
    gt_xy: np.ndarray,
    forecast_xy: np.ndarray,
    match: list[float],
    kwargs: dict[str, object],
    message: str,
) -> None:
    with pytest.raises(ValueError, match=message):
        timestamp_metrics(gt_xy, forecast_xy, np.array(match), **kwargs)


# ------------------------------------------------------------------------------ aggregate

T_FULL = TimestampMetrics(ade_m=1.0, fde_m=2.0, mr=0.0, tsr=1.0, n_gt=2, n_matched=2)
T_NONE_MATCHED = TimestampMetrics(ade_m=NAN, fde_m=NAN, mr=1.0, tsr=0.0, n_gt=3, n_matched=0)
T_NO_GT = TimestampMetrics(ade_m=NAN, fde_m=NAN, mr=NAN, tsr=NAN, n_gt=0, n_matched=0)
T_HALF = TimestampMetrics(ade_m=3.0, fde_m=4.0, mr=0.5, tsr=0.5, n_gt=2, n_matched=1)


@pytest.mark.parametrize(
    ("per_timestamp", "expected"),
    [
        # ADE = (1 + 3) / 2 = 2 and FDE = (2 + 4) / 2 = 3 over the two matched timestamps;
        # MR = (0 + 1 + 0.5) / 3 = 0.5 and TSR = (1 + 0 + 0.5) / 3 = 0.5 over the three with GT.
        (
            [T_FULL, T_NONE_MATCHED, T_NO_GT, T_HALF],
            AggregateMetrics(2.0, 3.0, 0.5, 0.5, n_gt=7, n_matched=3, n_timestamps=4),
        ),
        ([T_NO_GT, T_NO_GT], AggregateMetrics(NAN, NAN, NAN, NAN, 0, 0, 2)),
        ([], AggregateMetrics(NAN, NAN, NAN, NAN, 0, 0, 0)),
    ],
    ids=["skips-nan-timestamps", "all-nan", "empty"],
)
def test_aggregate(per_timestamp: list[TimestampMetrics], expected: AggregateMetrics) -> None:
    got = aggregate(per_timestamp)
    for field in dataclasses.fields(AggregateMetrics):
        if field.name == "ade_by_step_m":  # test_ade_by_step_...
            continue
        got_value, expected_value = getattr(got, field.name), getattr(expected, field.name)
        if isinstance(expected_value, float) and math.isnan(expected_value):
            assert math.isnan(got_value), field.name
        else:
            assert got_value == pytest.approx(expected_value, abs=1e-12), field.name


def test_aggregate_is_unweighted_over_timestamps() -> None:
    # 1 target at ADE 1 m and 9 targets at ADE 3 m: the timestamp mean is 2, not 2.8.
    one = TimestampMetrics(ade_m=1.0, fde_m=1.0, mr=0.0, tsr=1.0, n_gt=1, n_matched=1)
    nine = TimestampMetrics(ade_m=3.0, fde_m=3.0, mr=0.0, tsr=0.0, n_gt=9, n_matched=9)
    assert aggregate([one, nine]).ade_m == pytest.approx(2.0)


def test_to_json() -> None:
    metrics = AggregateMetrics(ade_m=1 / 3, fde_m=NAN, mr=0.25, tsr_0_5=2 / 3, n_gt=12, n_matched=9, n_timestamps=4)
    assert metrics.to_json() == {
        "ade_m": 0.333333,
        "fde_m": None,
        "mr": 0.25,
        "tsr_0_5": 0.666667,
        "n_gt": 12,
        "n_matched": 9,
        "in_1_sigma": None,
        "in_2_sigma": None,
        "ade_by_step_m": [],
    }


def test_coverage_counts_by_hand() -> None:
    """Truths at squared Mahalanobis distances 0.5, 2 and 9 of one forecast (1 inside 1 sigma, 2
    inside 2 sigma) and 0, 0 of another at its 2 valid steps; an unmatched target does not count."""
    gt = np.zeros((3, 3, 2))
    forecast = np.zeros((2, 3, 2))
    var = np.ones((2, 3, 2))
    forecast[0, :, 0] = [np.sqrt(0.5), np.sqrt(2.0), 3.0]
    valid = np.array([[True, True, True], [True, True, True], [True, True, False]])
    assert coverage_counts(gt, forecast, var, np.array([0, -1, 1]), valid) == (5, 3, 4)
    assert coverage_counts(gt, forecast, var, np.array([0, -1, -1])) == (3, 1, 2)
    got = aggregate([dataclasses.replace(TimestampMetrics(1.0, 1.0, 0.0, 1.0, 1, 1), n_steps_scored=3, n_in_1_sigma=1, n_in_2_sigma=2)] * 2)
    assert got.in_1_sigma == pytest.approx(1 / 3) and got.in_2_sigma == pytest.approx(2 / 3)


def test_end_to_end_with_iou() -> None:
    # Two GT boxes, two forecast boxes listed in the opposite order; IoU 1/3 and 1 at the
    # matched pairs, so lambda_match = 0.3 matches both and 0.5 only the exact one.
    gt_boxes = np.array([[0.0, 0.0, 1.0, 1.0, 0.0], [10.0, 0.0, 4.0, 2.0, 0.0]])
    forecast_boxes = np.array([[10.0, 0.0, 4.0, 2.0, 0.0], [0.5, 0.0, 1.0, 1.0, 0.0]])
    iou = rotated_bev_iou(gt_boxes, forecast_boxes)
    np.testing.assert_array_equal(greedy_match(iou, 0.3), [1, 0])
    np.testing.assert_array_equal(greedy_match(iou, 0.5), [-1, 0])


def test_ade_by_step_is_the_displacement_at_each_step_and_averages_to_the_ade() -> None:
    rng = np.random.default_rng(5)
    per_timestamp = []
    for _ in range(4):
        gt = rng.normal(size=(3, 5, 2))
        forecast = gt + rng.normal(scale=0.5, size=gt.shape)
        metrics = timestamp_metrics(gt, forecast, np.arange(3))
        np.testing.assert_allclose(metrics.error_by_step_m, np.linalg.norm(forecast - gt, axis=-1).mean(axis=0))
        assert metrics.error_by_step_m.mean() == pytest.approx(metrics.ade_m)
        per_timestamp.append(metrics)
    overall = aggregate(per_timestamp)
    assert len(overall.ade_by_step_m) == 5 and np.mean(overall.ade_by_step_m) == pytest.approx(overall.ade_m)
    assert len(overall.to_json()["ade_by_step_m"]) == 5  # type: ignore[arg-type]
    # A step no matched target reaches is undefined there, and left out of that step's mean.
    valid = np.ones((3, 5), dtype=bool)
    valid[:, 4] = False
    gaps = timestamp_metrics(np.zeros((3, 5, 2)), np.ones((3, 5, 2)), np.arange(3), gt_future_valid=valid)
    assert np.isnan(gaps.error_by_step_m[4]) and gaps.error_by_step_m[:4] == pytest.approx(math.sqrt(2.0))
    mixed = aggregate([gaps, per_timestamp[0]])
    assert mixed.ade_by_step_m[4] == pytest.approx(per_timestamp[0].error_by_step_m[4])
    assert aggregate([]).ade_by_step_m == ()


@pytest.mark.parametrize("with_variances", [True, False])
def test_grouped_metrics_equal_the_metrics_of_each_groups_rows(with_variances: bool) -> None:
    from launcher.evaluation.metrics import coverage_counts, grouped_timestamp_metrics

    rng = np.random.default_rng(11)
    for trial in range(20):
        n_gt, n_forecast, horizon = int(rng.integers(0, 12)), int(rng.integers(0, 12)), int(rng.integers(1, 6))
        gt = rng.normal(scale=3.0, size=(n_gt, horizon, 2))
        forecast = rng.normal(scale=3.0, size=(n_forecast, horizon, 2))
        variances = rng.uniform(0.1, 4.0, size=(n_forecast, horizon, 2)) if with_variances else None
        match = np.full(n_gt, -1)
        k = min(n_gt, n_forecast, int(rng.integers(0, 12)))
        match[rng.choice(n_gt, k, replace=False)] = rng.choice(n_forecast, k, replace=False)
        group = rng.integers(0, 3, n_gt)
        grouped = grouped_timestamp_metrics(gt, forecast, match, group, 0.5 + trial % 3, variances)
        assert sorted(grouped) == sorted(set(group.tolist()))
        for value, got in grouped.items():
            rows = np.flatnonzero(group == value)
            expected = timestamp_metrics(gt[rows], forecast, match[rows], 0.5 + trial % 3)
            if variances is not None:
                scored, in_1, in_2 = coverage_counts(gt[rows], forecast, variances, match[rows])
                expected = dataclasses.replace(expected, n_steps_scored=scored, n_in_1_sigma=in_1, n_in_2_sigma=in_2)
            for field in dataclasses.fields(TimestampMetrics):
                a, b = getattr(got, field.name), getattr(expected, field.name)
                if field.name == "by_class":  # no nested breakdown in either
                    assert a == b == {}
                    continue
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=field.name)
