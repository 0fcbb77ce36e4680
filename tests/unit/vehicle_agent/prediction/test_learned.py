"""LSTM and Transformer predictors: shapes, positive variances, the kinematic fit, the history
resampling from the tracker, and the ForecastSet the agent gets (short histories included)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vehicle_agent.perception.tracker import HISTORY_FRAMES, TrackBank
from vehicle_agent.prediction.learned import (
    LearnedPredictor,
    base_features,
    build_network,
    expand_features,
    forecast_windows,
    gaussian_steps,
    history_resampler,
    kinematic_fit,
)
from vehicle_agent.prediction.model_config import ModelConfig


def _config(kind: str, **overrides: object) -> ModelConfig:
    return ModelConfig(
        kind=kind, history_steps=10, horizon_steps=20, step_s=0.1, hidden_size=16, num_heads=4, feedforward_size=32, **overrides
    )  # type: ignore[arg-type]


def _histories(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    velocity = rng.normal(scale=5.0, size=(n, 1, 2))
    history = rng.normal(scale=20.0, size=(n, 1, 2)) + velocity * (np.arange(10) * 0.1)[None, :, None]
    valid = np.ones((n, 10), dtype=bool)
    valid[0, :7] = False  # a young track: three positions
    valid[1, :9] = False  # a newborn track: one position
    return history, valid


@pytest.mark.parametrize("kind", ["lstm", "transformer"])
def test_output_shapes_and_positive_variances(kind: str) -> None:
    config = _config(kind)
    torch.manual_seed(0)
    network = build_network(config).eval()
    history, valid = _histories(7)
    mean, var = forecast_windows(network, config, history, valid, np.zeros(7), np.zeros(7, dtype=np.int64))
    assert mean.shape == (7, 20, 2) and var.shape == (7, 20, 2)
    assert np.all(np.isfinite(mean)) and np.all(var > 0)
    # Integrated variances grow along the horizon.
    assert np.all(np.diff(var, axis=1) > 0)
    raw = network(torch.zeros(3, 10, config.n_features), torch.ones(3, 10, dtype=torch.bool))
    assert raw.shape == (3, 20, 4)


@pytest.mark.parametrize("kind", ["lstm", "transformer"])
def test_an_untrained_network_with_zero_output_weights_is_the_kinematic_skip(kind: str) -> None:
    config = _config(kind, kinematic_skip="cv")
    network = build_network(config).eval()
    with torch.no_grad():
        last = network.head[-1]
        last.weight.zero_()
        last.bias.zero_()
    # Straight at 10 m/s along the heading: constant velocity continues it exactly.
    history = np.stack([np.arange(10) * 1.0, np.zeros(10)], axis=-1)[None] + np.array([3.0, 4.0])
    mean, _ = forecast_windows(network, config, history, np.ones((1, 10), dtype=bool), np.zeros(1), np.zeros(1, dtype=np.int64))
    np.testing.assert_allclose(mean[0, :, 0], 3.0 + 9.0 + np.arange(1, 21), atol=1e-4)
    np.testing.assert_allclose(mean[0, :, 1], 4.0, atol=1e-4)


def test_kinematic_fit_recovers_constant_acceleration_and_degrades_with_fewer_rows() -> None:
    tau = torch.arange(-9, 1, dtype=torch.float64)
    positions = torch.stack([2.0 * tau + 0.5 * 0.3 * tau**2, -1.0 * tau], dim=-1)[None]
    valid = torch.ones(1, 10, dtype=torch.bool)
    v, a = kinematic_fit(positions, valid)
    torch.testing.assert_close(v, torch.tensor([[2.0, -1.0]], dtype=torch.float64))
    torch.testing.assert_close(a, torch.tensor([[0.3, 0.0]], dtype=torch.float64))
    two = valid.clone()
    two[0, :8] = False  # rows tau = -1 and 0: a straight line, no acceleration
    v, a = kinematic_fit(positions, two)
    torch.testing.assert_close(v, positions[:, 8] / -1.0)  # through the current position and tau = -1
    assert torch.all(a == 0)
    one = valid.clone()
    one[0, :9] = False
    v, a = kinematic_fit(positions, one)
    assert torch.all(v == 0) and torch.all(a == 0)


def test_constant_acceleration_skip_continues_the_fitted_motion() -> None:
    config = _config("lstm", kinematic_skip="ca")
    tau = np.arange(-9, 1) * 1.0
    history = np.stack([1.0 * tau + 0.5 * 0.2 * tau**2, np.zeros(10)], axis=-1)[None]
    base, _, _ = base_features(config, history, np.ones((1, 10), dtype=bool), np.zeros(1), np.zeros(1, dtype=np.int64))
    _, skip = expand_features(torch.from_numpy(base), torch.ones(1, 10, dtype=torch.bool), config)
    steps = skip.numpy()[0, :3, 0] * config.displacement_scale_m
    np.testing.assert_allclose(steps, [1.0 + 0.2 * 0.5, 1.0 + 0.2 * 1.5, 1.0 + 0.2 * 2.5], atol=1e-9)


def test_variance_floor_holds_for_any_network_output() -> None:
    config = _config("lstm", min_step_std_m=0.02, displacement_scale_m=0.5)
    network = build_network(config).eval()
    with torch.no_grad():
        network.head[-1].weight.zero_()
        network.head[-1].bias.fill_(-100.0)  # log-variance far below the clamp
        _, var = gaussian_steps(network, torch.zeros(2, 10, 3 + config.n_classes), torch.ones(2, 10, dtype=torch.bool), config)
    var_m2 = var.numpy() * 0.5**2
    np.testing.assert_allclose(var_m2, np.exp(config.logvar_min) * 0.25 + 0.02**2, rtol=1e-5)


def test_model_config_validation() -> None:
    with pytest.raises(ValueError, match="kind"):
        ModelConfig(kind="gru", history_steps=10, horizon_steps=20, step_s=0.1)
    with pytest.raises(ValueError, match="multiple of num_heads"):
        ModelConfig(kind="transformer", history_steps=10, horizon_steps=20, step_s=0.1, hidden_size=30, num_heads=4)
    with pytest.raises(ValueError, match="kinematic_skip"):
        ModelConfig(kind="lstm", history_steps=10, horizon_steps=20, step_s=0.1, kinematic_skip="jerk")


def test_history_resampler_is_the_identity_at_the_model_rate_and_interpolates_otherwise() -> None:
    weights, oldest = history_resampler(0.1, 0.1, 10)
    np.testing.assert_array_equal(weights[:, -10:], np.eye(10))
    np.testing.assert_array_equal(oldest, np.arange(HISTORY_FRAMES - 10, HISTORY_FRAMES))
    weights, _ = history_resampler(0.2, 0.1, 10)  # 5 Hz tracker: every other model sample falls between frames
    rows = np.arange(HISTORY_FRAMES, dtype=float)
    np.testing.assert_allclose(weights @ rows, HISTORY_FRAMES - 1 - (9 - np.arange(10)) * 0.5)
    with pytest.raises(ValueError, match="longer than the tracker keeps"):
        history_resampler(0.1, 0.1, HISTORY_FRAMES + 1)


def _bank(history_valid: list[int]) -> TrackBank:
    k = len(history_valid)
    bank = TrackBank.empty(5)
    history = np.zeros((k, HISTORY_FRAMES, 2))
    for row, count in enumerate(history_valid):
        history[row, HISTORY_FRAMES - count :, 0] = 5.0 * np.arange(count) * 0.1 + 10.0 * row  # 5 m/s along x
    x = np.zeros((k, 6))
    x[:, :2] = history[:, -1]
    x[:, 2] = 5.0
    return (
        TrackBank(
            track_id=np.arange(k, dtype=np.int64) + 100,
            object_class=np.zeros(k, dtype=np.int64),
            state=x,
            covariance=np.tile(np.eye(6), (k, 1, 1)),
            last_update_ns=np.zeros(k, dtype=np.int64),
            size_m=np.ones((k, 3)),
            yaw_rad=np.zeros(k),
            hits=np.ones(k, dtype=np.int64),
            age_frames=np.zeros(k, dtype=np.int64),
            streak=np.zeros(k, dtype=np.int64),
            cov_trace_history=np.full((k, 5), np.nan),
            history_xy_m=history,
            history_valid=np.asarray(history_valid, dtype=np.int64),
        )
        if k
        else bank
    )


@pytest.mark.parametrize("kind", ["lstm", "transformer"])
def test_learned_predictor_forecasts_every_track_including_short_histories(kind: str) -> None:
    config = _config(kind)
    torch.manual_seed(0)
    predictor = LearnedPredictor(build_network(config), config, frame_period_s=0.1)
    tracks = _bank([30, 10, 3, 1])
    forecast = predictor.predict(tracks, 123, 0.1, 20)
    assert forecast.n_targets == 4 and forecast.n_steps == 20 and forecast.prediction_time_ns == 123
    np.testing.assert_array_equal(forecast.target_id, tracks.track_id)
    np.testing.assert_array_equal(forecast.state_xy_m, tracks.state[:, :2])
    assert np.all(np.isfinite(forecast.mean_xy_m)) and np.all(forecast.var_xy_m2 > 0)
    # A shorter horizon is the first steps of the model's.
    shorter = predictor.predict(tracks, 123, 0.1, 5)
    np.testing.assert_allclose(shorter.mean_xy_m, forecast.mean_xy_m[:, :5])
    assert predictor.predict(_bank([]), 5, 0.1, 20).n_targets == 0


def test_padding_reads_only_the_filled_history_rows() -> None:
    config = _config("lstm")
    torch.manual_seed(0)
    predictor = LearnedPredictor(build_network(config), config, frame_period_s=0.1)
    tracks = _bank([3])
    clean = predictor.predict(tracks, 0, 0.1, 20).mean_xy_m
    tracks.history_xy_m[0, : HISTORY_FRAMES - 3] = 1e6  # garbage in the unfilled rows must not matter
    np.testing.assert_allclose(predictor.predict(tracks, 0, 0.1, 20).mean_xy_m, clean)


def test_learned_predictor_refuses_a_step_or_horizon_it_was_not_trained_for() -> None:
    config = _config("lstm")
    predictor = LearnedPredictor(build_network(config), config, frame_period_s=0.1)
    with pytest.raises(ValueError, match="differs from the lstm checkpoint's step"):
        predictor.check_output(0.2, 10)
    with pytest.raises(ValueError, match="exceeds the lstm checkpoint's 20 steps"):
        predictor.check_output(0.1, 30)


def test_kalman_skip_is_the_kalman_predictors_rollout_of_the_same_history() -> None:
    from vehicle_agent.config import TrackerConfig
    from vehicle_agent.prediction.encoding import integrate_displacements, to_world
    from vehicle_agent.prediction.evaluation import filtered_tracks
    from vehicle_agent.prediction.kalman_predictor import KalmanPredictor

    rng = np.random.default_rng(3)
    t = np.arange(10)[None, :, None] * 0.1
    history = (
        rng.normal(scale=20.0, size=(6, 1, 2)) + rng.normal(scale=5.0, size=(6, 1, 2)) * t + rng.normal(scale=1.0, size=(6, 1, 2)) * t**2
    )
    history += rng.normal(scale=0.05, size=history.shape)
    yaw, object_class = rng.uniform(-3, 3, size=6), np.zeros(6, dtype=np.int64)
    config = _config("lstm", kinematic_skip="kf")
    for rows in (10, 4):  # a full and a padded history
        valid = np.zeros((6, 10), dtype=bool)
        valid[:, 10 - rows :] = True
        base, origin, heading = base_features(config, history, valid, yaw, object_class)
        _, skip = expand_features(torch.from_numpy(base), torch.from_numpy(valid), config)
        offsets, _ = integrate_displacements(skip.numpy() * config.displacement_scale_m, np.ones((6, 20, 2)))
        mean, _ = to_world(offsets, np.ones((6, 20, 2)), origin, heading)
        bank = filtered_tracks(history[:, 10 - rows :], 0.1, TrackerConfig(), yaw, object_class)
        np.testing.assert_allclose(mean, KalmanPredictor(1.0).predict(bank, 0, 0.1, 20).mean_xy_m, atol=1e-8)


def test_correction_ramp_starts_the_networks_correction_at_zero() -> None:
    config = _config("lstm", kinematic_skip="none", correction_ramp=True)
    network = build_network(config).eval()
    with torch.no_grad():
        network.head[-1].weight.zero_()
        network.head[-1].bias.fill_(1.0)  # a correction of 1 on every step before the ramp
        mean, _ = gaussian_steps(network, torch.zeros(1, 10, 3 + config.n_classes), torch.ones(1, 10, dtype=torch.bool), config)
    np.testing.assert_allclose(mean.numpy()[0, :, 0], np.arange(1, 21) / 20, rtol=1e-6)


def test_tracker_skip_is_the_kalman_predictors_rollout_of_the_filtered_history_the_agent_feeds() -> None:
    """The agent hands the network the tracker's filtered positions: the "tracker" skip recovers the
    tracker's own state from them (the "kf" skip would filter them again and lag)."""
    from vehicle_agent.config import TrackerConfig
    from vehicle_agent.prediction.evaluation import filtered_tracks
    from vehicle_agent.prediction.kalman_predictor import KalmanPredictor

    rng = np.random.default_rng(4)
    t = np.arange(10)[None, :, None] * 0.1
    history = (
        rng.normal(scale=20.0, size=(6, 1, 2)) + rng.normal(scale=5.0, size=(6, 1, 2)) * t + rng.normal(scale=2.0, size=(6, 1, 2)) * t**2
    )
    history += rng.normal(scale=0.05, size=history.shape)
    yaw, object_class = rng.uniform(-3, 3, size=6), np.zeros(6, dtype=np.int64)
    errors = {}
    for skip in ("tracker", "kf"):
        config = _config("lstm", kinematic_skip=skip)
        network = build_network(config).eval()
        with torch.no_grad():
            network.head[-1].weight.zero_()
            network.head[-1].bias.zero_()
        for rows in (10, 3):  # a full and a young track
            bank = filtered_tracks(history[:, 10 - rows :], 0.1, TrackerConfig(), yaw, object_class)
            learned = LearnedPredictor(network, config, frame_period_s=0.1).predict(bank, 0, 0.1, 20).mean_xy_m
            kalman = KalmanPredictor(1.0).predict(bank, 0, 0.1, 20).mean_xy_m
            errors[skip, rows] = float(np.abs(learned - kalman).max())
    assert errors["tracker", 10] < 1e-4 and errors["tracker", 3] < 1e-4  # float32 network arithmetic
    assert errors["kf", 10] > 1e-2  # filtering the filtered history again is not the baseline


def test_correction_ramp_power_keeps_the_network_off_the_first_steps() -> None:
    config = _config("lstm", kinematic_skip="none", correction_ramp=True, correction_ramp_power=2.0)
    network = build_network(config).eval()
    with torch.no_grad():
        network.head[-1].weight.zero_()
        network.head[-1].bias.fill_(1.0)
        mean, _ = gaussian_steps(network, torch.zeros(1, 10, 3 + config.n_classes), torch.ones(1, 10, dtype=torch.bool), config)
    np.testing.assert_allclose(mean.numpy()[0, :, 0], (np.arange(1, 21) / 20) ** 2, rtol=1e-6)
    with pytest.raises(ValueError, match="correction_ramp_power"):
        _config("lstm", correction_ramp_power=0.0)
