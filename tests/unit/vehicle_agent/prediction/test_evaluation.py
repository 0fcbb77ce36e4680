"""Predictor evaluation: errors, calibration against chi-square(2), the filtered history and the KF baseline."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle_agent.config import TrackerConfig
from vehicle_agent.prediction.evaluation import (
    EXPECTED_IN_1_SIGMA,
    EXPECTED_IN_2_SIGMA,
    ScoredWindows,
    aggregate,
    displacement_errors_m,
    filtered_tracks,
    mahalanobis_sq,
    score_predictors,
)
from vehicle_agent.prediction.kalman_predictor import KalmanPredictor
from vehicle_agent.prediction.windows import Windows


def test_expected_shares_are_the_chi_square_2_dof_values() -> None:
    assert EXPECTED_IN_1_SIGMA == pytest.approx(0.3935, abs=1e-4)
    assert EXPECTED_IN_2_SIGMA == pytest.approx(0.8647, abs=1e-4)


def test_a_perfectly_calibrated_gaussian_covers_39_and_86_percent() -> None:
    rng = np.random.default_rng(0)
    n, f = 20000, 5
    mean = rng.normal(size=(n, f, 2))
    var = rng.uniform(0.1, 4.0, size=(n, f, 2))  # anisotropic and varying per sample
    truth = mean + rng.normal(size=(n, f, 2)) * np.sqrt(var)
    scores = aggregate(displacement_errors_m(mean, truth), mahalanobis_sq(mean, var, truth), 0.1)
    np.testing.assert_allclose(scores.in_1_sigma, EXPECTED_IN_1_SIGMA, atol=0.012)
    np.testing.assert_allclose(scores.in_2_sigma, EXPECTED_IN_2_SIGMA, atol=0.008)
    # Overconfident (variances 4x too small) covers far less.
    tight = aggregate(displacement_errors_m(mean, truth), mahalanobis_sq(mean, var / 4, truth), 0.1)
    assert np.all(tight.in_2_sigma < 0.45)


def test_errors_and_distances_by_hand() -> None:
    mean = np.array([[[0.0, 0.0], [1.0, 1.0]]])
    truth = np.array([[[3.0, 4.0], [1.0, 3.0]]])
    var = np.array([[[9.0, 16.0], [1.0, 4.0]]])
    np.testing.assert_allclose(displacement_errors_m(mean, truth), [[5.0, 2.0]])
    np.testing.assert_allclose(mahalanobis_sq(mean, var, truth), [[2.0, 1.0]])
    scores = aggregate(displacement_errors_m(mean, truth), mahalanobis_sq(mean, var, truth), 0.5)
    assert scores.ade_m == pytest.approx(3.5) and scores.fde_m == pytest.approx(2.0)
    np.testing.assert_allclose(scores.in_1_sigma, [0.0, 1.0])
    np.testing.assert_allclose(scores.in_2_sigma, [1.0, 1.0])
    assert scores.at_s(1.0) == 1
    with pytest.raises(ValueError, match="outside the forecast"):
        scores.at_s(1.5)


def _constant_velocity_windows(n: int = 8) -> Windows:
    rng = np.random.default_rng(1)
    velocity = rng.normal(scale=5.0, size=(n, 1, 2))
    t = np.arange(-9, 21)[None, :, None] * 0.1
    xy = rng.normal(scale=30.0, size=(n, 1, 2)) + velocity * t
    return Windows(xy[:, :10], xy[:, 10:], np.zeros(n), np.zeros(n, dtype=np.int64), np.arange(n), np.zeros(n, dtype=np.int64), ("test",))


def test_filtered_tracks_look_like_the_trackers_bank() -> None:
    windows = _constant_velocity_windows()
    bank = filtered_tracks(windows.history_xy_m, 0.1, TrackerConfig(), windows.yaw_rad, windows.object_class)
    assert len(bank) == 8 and np.all(bank.history_valid == 10)
    np.testing.assert_allclose(bank.history_xy_m[:, -10:], windows.history_xy_m, atol=0.05)
    np.testing.assert_array_equal(bank.history_xy_m[:, -1], bank.state[:, :2])
    np.testing.assert_allclose(bank.state[:, 2:4], (windows.history_xy_m[:, -1] - windows.history_xy_m[:, -2]) / 0.1, atol=0.5)


def test_kalman_baseline_on_constant_velocity_is_nearly_exact_and_covers_the_truth() -> None:
    windows = _constant_velocity_windows()
    scored = score_predictors({"kf": KalmanPredictor(1.0)}, windows, 0.1, TrackerConfig())
    scores = scored.subset("kf", 0.1)
    assert scores.n_windows == 8 and scores.fde_m < 0.3
    assert scores.in_2_sigma[-1] == 1.0
    moving = scored.subset("kf", 0.1, min_speed_mps=100.0)
    assert moving.n_windows == 0 and np.isnan(moving.ade_m)
    pooled = ScoredWindows.concat([scored, scored])
    assert pooled.subset("kf", 0.1).n_windows == 16
