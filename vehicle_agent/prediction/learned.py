"""Learned predictors (LSTM, Transformer): batched inference and the agent's predictor (their
configuration: vehicle_agent/prediction/model_config.py).

Each network maps a track's recent history (vehicle_agent/prediction/encoding.py) and its class
to per-step Gaussian displacements; positions and variances integrate them. `LearnedPredictor`
produces the same `ForecastSet` as the Kalman predictor, batched over all tracks in one
forward pass, on CPU under `torch.inference_mode()`.

History: the tracker keeps the last HISTORY_FRAMES positions of every track (its filtered
estimates, one per perceived frame). They are resampled onto the model's time step by linear
interpolation (the identity when the frame period equals the step). A track with fewer valid
positions than the model's history is PADDED: the missing older rows are masked, as in
training, where histories are randomly truncated so the model learns to forecast from as
little as one position (then it has only the class to go on and says so with a wide variance).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import nn

from vehicle_agent.perception import kalman
from vehicle_agent.perception.tracker import HISTORY_FRAMES, TrackBank
from vehicle_agent.prediction.encoding import class_one_hot, encode_history, integrate_displacements, to_world
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.prediction.lstm import LstmNet
from vehicle_agent.prediction.model_config import ModelConfig
from vehicle_agent.prediction.transformer import TransformerNet
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt


def build_network(config: ModelConfig) -> nn.Module:
    if config.kind == "lstm":
        return LstmNet(config)
    return TransformerNet(config)


def base_features(
    config: ModelConfig, history_xy_m: NDArrayFloat, valid: NDArrayBool, yaw_rad: NDArrayFloat, object_class: NDArrayInt
) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """(B, H, 3 + n_classes) base input [x, y (model frame / position_scale_m), valid, class one-hot],
    (B, 2) origin and (B,) heading of absolute histories.

    Args:
        history_xy_m: (B, H, 2) absolute positions on the model step, oldest first.
        valid: (B, H) mask (current row valid).
        yaw_rad: (B,) box yaw; object_class: (B,) ObjectClass values.
    """
    relative, origin, heading = encode_history(history_xy_m, valid, yaw_rad, config.rotate_to_heading)
    b, h = valid.shape
    base = np.empty((b, h, 3 + config.n_classes))
    base[..., 0:2] = relative / config.position_scale_m
    base[..., 2] = valid
    base[..., 3:] = class_one_hot(object_class, config.n_classes)[:, None, :]
    return base, origin, heading


def kinematic_fit(positions: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares velocity and acceleration at the current row, (B, 2) each, per step and per step^2.

    Fits p(tau) = v tau + a tau^2 / 2 through the current position (tau = 0, the newest row) to
    the valid rows at tau = -1, -2, ...: quadratic with three or more valid rows, linear with
    two, zero with one. Differentiable in `positions` (B, H, 2)."""
    h = positions.shape[1]
    tau = torch.arange(-(h - 1), 1, dtype=positions.dtype)[None, :]  # oldest first
    w = valid.to(positions.dtype)
    s2, s3, s4 = (w * tau**2).sum(1), (w * tau**3).sum(1), (w * tau**4).sum(1)
    y1 = (w[..., None] * tau[..., None] * positions).sum(1)
    y2 = (w[..., None] * tau[..., None] ** 2 * positions).sum(1)
    count = valid.sum(1)
    det = s2 * s4 - s3**2
    quadratic = (count >= 3)[:, None]
    safe_det = torch.where(count >= 3, det, torch.ones_like(det))[:, None]
    v_quad = (s4[:, None] * y1 - s3[:, None] * y2) / safe_det
    half_a_quad = (s2[:, None] * y2 - s3[:, None] * y1) / safe_det
    v_line = y1 / torch.clamp(s2, min=1.0)[:, None]  # s2 = 0 (one row) gives y1 = 0: v = 0
    v = torch.where(quadratic, v_quad, v_line)
    a = torch.where(quadratic, 2.0 * half_a_quad, torch.zeros_like(half_a_quad))
    return v, a


def _impulse_filter(
    m: int, step_s: float, measurement_std_m: float, accel_noise_std_mps2: float, velocity_std_mps: float, accel_std_mps2: float
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """The CA Kalman filter run from its first row over m rows of unit impulses (impulse j on x
    at row j, one filter per impulse): (m, STATE_DIM) final states and (m, m) filtered
    positions, [j, i] the position after row i for the impulse at row j."""
    impulses = np.zeros((m, m, 2))
    impulses[np.arange(m), np.arange(m), 0] = 1.0  # impulse j on x at row j
    x = np.zeros((m, kalman.STATE_DIM))
    x[:, :2] = impulses[:, 0]  # filter row 0 starts at it
    p = kalman.initial_covariance(m, measurement_std_m, velocity_std_mps, accel_std_mps2)
    filtered = np.zeros((m, m))
    filtered[:, 0] = x[:, 0]
    for row in range(1, m):
        x, p = kalman.predict(x, p, np.full(m, step_s), accel_noise_std_mps2)
        x, p = kalman.update(x, p, impulses[:, row], measurement_std_m)
        filtered[:, row] = x[:, 0]
    return x, filtered


@functools.lru_cache(maxsize=8)
def kalman_gains(
    history_steps: int, step_s: float, measurement_std_m: float, accel_noise_std_mps2: float, velocity_std_mps: float, accel_std_mps2: float
) -> NDArrayFloat:
    """(H, H, 3) weights W[m - 1, j] of history row j (oldest first) in the CA Kalman filter's
    [position, velocity, acceleration] (one axis; m, m/s, m/s^2 per m of input) at the current
    row, after filtering the newest m rows.

    The filter starts at the first of its rows, as a new track does, and its covariances do not
    depend on the measurements, so its estimate is linear in them: running it on unit impulses
    gives the weights (the axes are decoupled and alike)."""
    weights = np.zeros((history_steps, history_steps, 3))
    for m in range(1, history_steps + 1):
        x, _ = _impulse_filter(m, step_s, measurement_std_m, accel_noise_std_mps2, velocity_std_mps, accel_std_mps2)
        weights[m - 1, history_steps - m :, :] = x[:, [0, 2, 4]]
    return weights


@functools.lru_cache(maxsize=8)
def tracker_gains(
    history_steps: int, step_s: float, measurement_std_m: float, accel_noise_std_mps2: float, velocity_std_mps: float, accel_std_mps2: float
) -> NDArrayFloat:
    """(H, H, 3) weights like `kalman_gains`, but of the filter's OWN position estimates: the
    tracker's [position, velocity, acceleration] recovered from the filtered history it keeps.

    The agent's tracker hands the predictor its filtered positions, not the raw measurements.
    Running the filter again over them (`kalman_gains`) smooths twice and lags the Kalman
    baseline's state. The filtered positions are a lower-triangular linear map L of the
    measurements (first row 1, then the position gain of each update, all positive), so the
    tracker's state G z is G L^-1 of them: exactly the state the Kalman baseline rolls out."""
    raw = kalman_gains(history_steps, step_s, measurement_std_m, accel_noise_std_mps2, velocity_std_mps, accel_std_mps2)
    weights = np.zeros_like(raw)
    for m in range(1, history_steps + 1):
        _, filtered = _impulse_filter(m, step_s, measurement_std_m, accel_noise_std_mps2, velocity_std_mps, accel_std_mps2)
        state_of_raw = raw[m - 1, history_steps - m :, :]  # (m, 3)
        # state = G z and positions = L z with L = filtered^T, so state = G L^-1 positions.
        weights[m - 1, history_steps - m :, :] = np.linalg.solve(filtered, state_of_raw)
    return weights


def _kalman_state(positions: torch.Tensor, valid: torch.Tensor, config: ModelConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The Kalman filter's current (B, 2) position, velocity per step and acceleration per step^2
    (in the units of `positions`), from the valid rows (a suffix of the history): a filter run
    over them ("kf") or the tracker state they were filtered with ("tracker", see tracker_gains)."""
    gain_fn = tracker_gains if config.kinematic_skip == "tracker" else kalman_gains
    gains = gain_fn(
        config.history_steps,
        config.step_s,
        config.kf_measurement_std_m,
        config.kf_accel_noise_std_mps2,
        config.kf_initial_velocity_std_mps,
        config.kf_initial_accel_std_mps2,
    )
    rows = torch.from_numpy(gains).to(positions.dtype)[valid.sum(1) - 1]  # (B, H, 3)
    state = torch.einsum("bhs,bha->bsa", rows, positions)  # (B, 3, 2)
    dt = config.step_s
    return state[:, 0], state[:, 1] * dt, state[:, 2] * dt * dt


def expand_features(base: torch.Tensor, valid: torch.Tensor, config: ModelConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Network input (B, H, n_features) and kinematic skip means (B, F, 2), from base features.

    Everything derived is computed here, in torch, from the base position channels, so a
    perturbation of the positions (the FGSM term) carries into every channel. Per row the
    network reads: position, step displacement since the previous row, the fitted velocity and
    acceleration (the same on every row), valid flag, class; displacements, velocity and
    acceleration are in step-displacement units (displacement_scale_m per step), like the outputs."""
    to_steps = config.position_scale_m / config.displacement_scale_m
    positions = base[..., 0:2]
    pair = (valid[:, 1:] & valid[:, :-1])[..., None].to(base.dtype)
    steps = (positions[:, 1:] - positions[:, :-1]) * to_steps * pair
    steps = torch.cat([torch.zeros_like(steps[:, :1]), steps], dim=1)
    offset = torch.zeros_like(positions[:, 0])
    if config.kinematic_skip in ("kf", "tracker"):
        offset, v, a = _kalman_state(positions, valid, config)
        offset = offset * to_steps
    else:
        v, a = kinematic_fit(positions, valid)
    v, a = v * to_steps, a * to_steps
    h = base.shape[1]
    kinematics = torch.cat([v, a], dim=-1)[:, None, :].expand(-1, h, -1)
    features = torch.cat([positions, steps, kinematics, base[..., 2:]], dim=-1)
    k = torch.arange(1, config.horizon_steps + 1, dtype=base.dtype)[None, :, None]
    if config.kinematic_skip in ("kf", "tracker"):
        # The Kalman predictor's rollout F^k x as step displacements: from its position estimate
        # (the first step also closes the gap to it) on at constant acceleration.
        skip = v[:, None, :] + a[:, None, :] * (k - 0.5)
        skip = torch.cat([skip[:, :1] + offset[:, None, :], skip[:, 1:]], dim=1)
    elif config.kinematic_skip == "ca":
        skip = v[:, None, :] + a[:, None, :] * (k - 0.5)  # exact step displacements of constant acceleration
    elif config.kinematic_skip == "cv":
        skip = v[:, None, :].expand(-1, config.horizon_steps, -1)
    else:
        skip = torch.zeros(base.shape[0], config.horizon_steps, 2, dtype=base.dtype)
    return features, skip


def gaussian_steps(
    network: nn.Module, base: torch.Tensor, valid: torch.Tensor, config: ModelConfig, skip_base: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised step-displacement means and variances, (B, F, 2) each, of (B, H, C) base features
    (the skip from `skip_base` instead when given: the training attack perturbs only what the network reads).

    The network's mean is a correction to the kinematic skip (`kinematic_skip`: "tracker" the
    rollout of the tracker state behind the filtered history the agent feeds, exactly the Kalman
    baseline's mean; "kf" a CA Kalman filter run over the history as given (the baseline's mean
    only for raw measurements: over filtered ones it smooths twice and lags); "cv"/"ca"
    the least-squares fit continued at constant velocity/acceleration; "none"): "keep going" is
    the starting point and the network learns the braking, turning and noise it sees."""
    features, skip = expand_features(base, valid, config)
    if skip_base is not None:
        skip = expand_features(skip_base, valid, config)[1]
    raw = network(features, valid)
    correction = raw[..., :2]
    if config.correction_ramp:
        # Deviations from the kinematic continuation build up with the horizon: start them at zero,
        # so the first steps keep the skip's precision instead of the network's output noise.
        # A power above 1 keeps the network off the first few steps, where the tracker's rollout
        # of clean 10 Hz tracks is near exact (see checkpoints/RECIPE.md).
        ramp = (torch.arange(1, config.horizon_steps + 1, dtype=raw.dtype) / config.horizon_steps) ** config.correction_ramp_power
        correction = correction * ramp[None, :, None]
    floor = (config.min_step_std_m / config.displacement_scale_m) ** 2
    return correction + skip, torch.exp(torch.clamp(raw[..., 2:], config.logvar_min, config.logvar_max)) + floor


def forecast_windows(
    network: nn.Module, config: ModelConfig, history_xy_m: NDArrayFloat, valid: NDArrayBool, yaw_rad: NDArrayFloat, object_class: NDArrayInt
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Batched inference: (B, F, 2) world-frame mean positions and per-axis variances (m^2).

    Inputs as in `base_features`."""
    if valid.shape[0] == 0:
        return np.zeros((0, config.horizon_steps, 2)), np.zeros((0, config.horizon_steps, 2))
    base, origin, heading = base_features(config, history_xy_m, valid, yaw_rad, object_class)
    with torch.inference_mode():
        mean_norm, var_norm = gaussian_steps(network, torch.from_numpy(base.astype(np.float32)), torch.from_numpy(valid), config)
        mean_step = mean_norm.double().numpy() * config.displacement_scale_m
        var_step = var_norm.double().numpy() * config.displacement_scale_m**2
    mean_offset, var_offset = integrate_displacements(mean_step, var_step)
    return to_world(mean_offset, var_offset, origin, heading)


def history_resampler(frame_period_s: float, step_s: float, history_steps: int) -> tuple[NDArrayFloat, NDArrayInt]:
    """Linear interpolation from the tracker's history rows onto the model's history samples.

    Returns (history_steps, HISTORY_FRAMES) weights and, per model sample, the oldest tracker row
    it reads (a sample is valid when that row is filled).

    Raises:
        ValueError: the model's history reaches further back than the tracker keeps.
    """
    newest = HISTORY_FRAMES - 1
    ages_s = (history_steps - 1 - np.arange(history_steps)) * step_s  # oldest first
    rows = newest - ages_s / frame_period_s
    if rows[0] < -1e-9:
        raise ValueError(
            f"the predictor's {history_steps}-step history ({(history_steps - 1) * step_s:.2f} s) is longer than the tracker keeps "
            f"({HISTORY_FRAMES} frames at {frame_period_s:.3f} s = {(HISTORY_FRAMES - 1) * frame_period_s:.2f} s)"
        )
    rows = np.clip(rows, 0.0, newest)
    lower = np.floor(rows + 1e-9).astype(np.int64)
    upper = np.minimum(lower + 1, newest)
    frac = np.clip(rows - lower, 0.0, 1.0)
    weights = np.zeros((history_steps, HISTORY_FRAMES))
    weights[np.arange(history_steps), lower] += 1.0 - frac
    weights[np.arange(history_steps), upper] += frac
    return weights, lower  # the lower row is the older of the two a sample reads


class LearnedPredictor:
    """The agent's predictor for `predictor = "lstm"` or `"transformer"`: same contract as KalmanPredictor."""

    def __init__(self, network: nn.Module, config: ModelConfig, frame_period_s: float) -> None:
        self.network = network.eval()
        self.config = config
        self._weights, self._oldest_row = history_resampler(frame_period_s, config.step_s, config.history_steps)

    def check_output(self, step_s: float, n_steps: int) -> None:
        """Fail at start-up, not at the first tick, if the agent asks for what the model cannot give."""
        if not math.isclose(step_s, self.config.step_s, rel_tol=1e-6):
            raise ValueError(
                f"prediction.step_s {step_s} s differs from the {self.config.kind} checkpoint's step of {self.config.step_s} s"
            )
        if n_steps > self.config.horizon_steps:
            raise ValueError(
                f"prediction horizon of {n_steps} steps ({n_steps * step_s:.1f} s) exceeds the {self.config.kind} checkpoint's "
                f"{self.config.horizon_steps} steps ({self.config.horizon_s:.1f} s)"
            )

    def predict(self, tracks: TrackBank, prediction_time_ns: int, step_s: float, n_steps: int) -> ForecastSet:
        """Forecast every track from its history up to `prediction_time_ns` (one batched forward pass)."""
        self.check_output(step_s, n_steps)
        if len(tracks) == 0:
            return ForecastSet.empty(prediction_time_ns, step_s, n_steps)
        history = np.einsum("hf,kfa->kha", self._weights, tracks.history_xy_m)
        first_filled = HISTORY_FRAMES - tracks.history_valid  # rows before this one are empty
        valid = self._oldest_row[None, :] >= first_filled[:, None]
        valid[:, -1] = True  # the current position always exists
        mean_xy, var_xy = forecast_windows(self.network, self.config, history, valid, tracks.yaw_rad, tracks.object_class)
        return ForecastSet.of_tracks(
            tracks, prediction_time_ns, step_s, np.ascontiguousarray(mean_xy[:, :n_steps]), np.ascontiguousarray(var_xy[:, :n_steps])
        )
