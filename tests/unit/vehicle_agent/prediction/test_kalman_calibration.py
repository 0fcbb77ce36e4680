"""The Kalman predictor's variance calibration (vehicle_agent/prediction/kalman_calibration.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from vehicle_agent.config import AgentConfig, PredictionConfig
from vehicle_agent.prediction.kalman_calibration import (
    ALL_CLASSES,
    SHIPPED_PATH,
    TARGET_IN_2_SIGMA,
    KalmanCalibration,
    fit_calibration,
    load_calibration,
)
from vehicle_agent.scenario.model import ObjectClass


def test_fit_puts_the_target_share_inside_2_sigma_per_step_and_group() -> None:
    rng = np.random.default_rng(0)
    w, f = 4000, 5
    classes = np.where(np.arange(w) % 2 == 0, int(ObjectClass.CAR), int(ObjectClass.PEDESTRIAN))
    # heavy-tailed squared distances, 4x larger for pedestrians and growing with the step
    m2 = rng.standard_cauchy((w, f)) ** 2 * (1 + np.arange(f)) * np.where(classes == int(ObjectClass.PEDESTRIAN), 4.0, 1.0)[:, None]
    cal = fit_calibration(m2, classes, 0.1, {"data": ["synthetic"]})
    np.testing.assert_allclose(cal.times_s, [0.1, 0.2, 0.3, 0.4, 0.5])
    assert set(cal.scales) == {ALL_CLASSES, "vehicle", "pedestrian"}  # no cyclist windows: no group of its own
    scaled = m2 / cal.scale(classes, np.ones(w, dtype=np.int64), cal.times_s)
    for group in (int(ObjectClass.CAR), int(ObjectClass.PEDESTRIAN)):
        share = np.mean(scaled[classes == group] <= 4.0, axis=0)
        np.testing.assert_allclose(share, TARGET_IN_2_SIGMA, atol=2e-3)
    assert cal.meta["data"] == ["synthetic"] and cal.meta["windows"] == w


def test_fit_gives_each_track_age_its_own_scale() -> None:
    rng = np.random.default_rng(1)
    w, f = 3000, 4
    classes = np.full(w, int(ObjectClass.CAR))
    # age 1 (first row) 50x wider than ages 2 and 3, as a one-detection track's unknown velocity makes it
    m2 = rng.chisquare(2, (3, w, f)) * np.array([50.0, 1.0, 1.0])[:, None, None]
    cal = fit_calibration(m2, classes, 0.1)
    np.testing.assert_array_equal(cal.hits, [1, 2, 3])
    assert cal.scales["vehicle"].shape == (3, f)
    hits = np.array([1, 2, 3, 9, 0])  # beyond the last age: its scale; below 1: age 1's
    got = cal.scale(classes[:5], hits, cal.times_s)
    for row, age in enumerate([1, 2, 3, 3, 1]):
        np.testing.assert_allclose(got[row], cal.scales["vehicle"][age - 1])
    assert np.all(got[0] > 20 * got[1])
    for age in range(3):
        np.testing.assert_allclose(np.mean(m2[age] / cal.scales["vehicle"][age] <= 4.0, axis=0), TARGET_IN_2_SIGMA, atol=3e-3)
    with pytest.raises(ValueError, match=r"\(A, W, F\)"):
        fit_calibration(np.zeros((2, 0, 3)), classes[:0], 0.1)
    with pytest.raises(ValueError, match="hits must be"):
        KalmanCalibration(np.array([0.1]), {ALL_CLASSES: np.ones((2, 1))}, hits=np.array([2, 3]))
    with pytest.raises(ValueError, match=r"2 x 1 \(ages x times\)"):
        KalmanCalibration(np.array([0.1]), {ALL_CLASSES: np.ones((3, 1))}, hits=np.array([1, 2]))


def test_scale_interpolates_holds_and_falls_back_to_all_classes() -> None:
    cal = KalmanCalibration(np.array([0.1, 0.2]), {ALL_CLASSES: np.array([1.0, 3.0]), "vehicle": np.array([0.5, 0.7])})
    classes = np.array([int(ObjectClass.BUS), int(ObjectClass.CYCLIST)])
    got = cal.scale(classes, np.array([4, 1]), np.array([0.05, 0.15, 0.4]))
    np.testing.assert_allclose(got, [[0.5, 0.6, 0.7], [1.0, 2.0, 3.0]])


def test_file_round_trip_and_errors_name_the_file(tmp_path: Path) -> None:
    cal = KalmanCalibration(np.array([0.1]), {ALL_CLASSES: np.array([0.01])}, {"note": "x"})
    path = tmp_path / "cal.json"
    cal.save(path)
    back = KalmanCalibration.load(path)
    np.testing.assert_array_equal(back.scales[ALL_CLASSES], [[0.01]])
    assert back.meta == {"note": "x"} and back.hits.tolist() == [1]
    with pytest.raises(FileNotFoundError, match="does not exist"):
        KalmanCalibration.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="bad.json is not valid JSON"):
        KalmanCalibration.load(tmp_path / "bad.json")
    data = json.loads(path.read_text())
    data["scales"][ALL_CLASSES] = [-1.0]
    (tmp_path / "neg.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="neg.json.*finite positive"):
        KalmanCalibration.load(tmp_path / "neg.json")
    (tmp_path / "other.json").write_text(json.dumps({"format": "something"}))
    with pytest.raises(ValueError, match="format must be"):
        KalmanCalibration.load(tmp_path / "other.json")


def test_shipped_calibration_loads_and_shrinks_the_filter_variances() -> None:
    cal = load_calibration("shipped")
    assert cal is not None and load_calibration("off") is None
    assert cal.times_s[-1] >= 2.0 - 1e-9
    assert cal.hits.tolist() == list(range(1, 11))
    for scale in cal.scales.values():
        assert np.all(scale < 1.0)  # the raw filter is overdispersed on every class and age
    # ... but least for one-detection tracks, whose velocity is unknown: a moving car's first
    # forecast stands still and is far off
    vehicle = cal.scales["vehicle"]
    assert np.all(vehicle[0] > 10 * vehicle[-1])
    assert SHIPPED_PATH.is_file() and "calibrate-kalman" in cal.meta["command"]


def test_agent_config_checks_the_calibration_setting() -> None:
    base = {"run_id": "r", "vehicle_id": "v", "object_id": 0, "scenario_path": "s", "router_endpoint": "e", "peers": ()}
    assert AgentConfig(**base).prediction.kalman_calibration == "shipped"
    assert AgentConfig.from_json({**base, "prediction": {"kalman_calibration": "off"}}).prediction.kalman_calibration == "off"
    with pytest.raises(ValueError, match="prediction.kalman_calibration must be"):
        PredictionConfig(kalman_calibration="  ")
    with pytest.raises(ValueError, match="is not the Kalman predictor"):
        PredictionConfig(kind="lstm", kalman_calibration="off")


def test_predictor_scales_its_rollout_variance() -> None:
    from vehicle_agent.perception.tracker import TrackBank
    from vehicle_agent.prediction.kalman_predictor import KalmanPredictor

    x = np.array([[0.0, 0.0, 5.0, 0.0, 0.0, 0.0]])
    tracks = TrackBank(
        track_id=np.array([1]), object_class=np.array([int(ObjectClass.PEDESTRIAN)]), state=x, covariance=np.eye(6)[None] * 0.1,
        last_update_ns=np.zeros(1, dtype=np.int64), size_m=np.ones((1, 3)), yaw_rad=np.zeros(1), hits=np.ones(1, dtype=np.int64),
        age_frames=np.ones(1, dtype=np.int64), streak=np.zeros(1, dtype=np.int64), cov_trace_history=np.full((1, 1), np.nan),
        history_xy_m=np.zeros((1, 10, 2)), history_valid=np.ones(1, dtype=np.int64),
    )  # fmt: skip
    cal = KalmanCalibration(np.array([0.1, 0.2]), {ALL_CLASSES: np.ones(2), "pedestrian": np.array([0.25, 0.5])})
    raw = KalmanPredictor(1.0).predict(tracks, 0, 0.1, 3)
    scaled = KalmanPredictor(1.0, cal).predict(tracks, 0, 0.1, 3)
    np.testing.assert_allclose(scaled.mean_xy_m, raw.mean_xy_m)
    np.testing.assert_allclose(scaled.var_xy_m2[0, :, 0] / raw.var_xy_m2[0, :, 0], [0.25, 0.5, 0.5])
    assert math.isfinite(float(scaled.var_xy_m2.sum()))


def test_scale_is_each_targets_group_and_age_row_interpolated_on_every_grid() -> None:
    # the tables are cached per horizon grid: a second grid, and the first again, give their own values
    rng = np.random.default_rng(3)
    times, hits = np.array([0.5, 1.0, 2.0]), np.array([1, 3])
    scales = {g: rng.uniform(0.1, 2.0, (2, 3)) for g in (ALL_CLASSES, "vehicle", "pedestrian")}
    calibration = KalmanCalibration(times, scales, {}, hits)
    cls = np.array([int(ObjectClass.CAR), int(ObjectClass.PEDESTRIAN), int(ObjectClass.CYCLIST), 99, -1, int(ObjectClass.BUS)])
    ages = np.array([1, 2, 3, 7, 0, 3])
    group = ["vehicle", "pedestrian", ALL_CLASSES, ALL_CLASSES, ALL_CLASSES, "vehicle"]
    row = [0, 0, 1, 1, 0, 1]
    for grid in (np.array([0.25, 0.5, 1.5, 3.0]), np.array([1.0, 2.0]), np.array([0.25, 0.5, 1.5, 3.0])):
        expected = np.stack([np.interp(grid, times, scales[g][r]) for g, r in zip(group, row)])
        np.testing.assert_array_equal(calibration.scale(cls, ages, grid), expected)
    assert calibration.scale(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), times).shape == (0, 3)
