"""Offline predictor evaluation on windows: displacement errors and calibration per horizon step.

Every predictor sees a window exactly as the agent would: a constant-acceleration Kalman filter
(the tracker's, with the tracker config's noise settings) runs over the window's H history
positions; the Kalman baseline rolls that filter forward (the project's KalmanPredictor), and a
learned predictor reads the filter's position history (what the tracker's `history_xy_m`
holds in the agent) through the same `LearnedPredictor.predict` the agent calls.

Calibration: for a forecast with per-axis variances (vx, vy) the squared Mahalanobis distance
of the truth is m2 = dx^2 / vx + dy^2 / vy; it lies inside the k-sigma ellipse when m2 <= k^2.
For a calibrated 2-D Gaussian m2 is chi-square with 2 dof, so the expected shares are
1 - exp(-1/2) = 39.3 % (1 sigma) and 1 - exp(-2) = 86.5 % (2 sigma).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vehicle_agent.config import TrackerConfig
from vehicle_agent.perception import kalman
from vehicle_agent.perception.tracker import HISTORY_FRAMES, TrackBank
from vehicle_agent.prediction.forecast import Predictor
from vehicle_agent.prediction.windows import Windows
from vehicle_agent.typing import NDArrayBool, NDArrayFloat

EXPECTED_IN_1_SIGMA = 1.0 - math.exp(-0.5)  # 0.3935
EXPECTED_IN_2_SIGMA = 1.0 - math.exp(-2.0)  # 0.8647
CHUNK_WINDOWS = 4096  # windows per predictor call (bounds the memory of the filter bank)


def displacement_errors_m(mean_xy_m: NDArrayFloat, truth_xy_m: NDArrayFloat) -> NDArrayFloat:
    """(W, F) Euclidean errors of (W, F, 2) forecasts."""
    return np.linalg.norm(mean_xy_m - truth_xy_m, axis=-1)


def mahalanobis_sq(mean_xy_m: NDArrayFloat, var_xy_m2: NDArrayFloat, truth_xy_m: NDArrayFloat) -> NDArrayFloat:
    """(W, F) squared Mahalanobis distances of the truth under axis-aligned Gaussians (m, m^2)."""
    return np.sum((truth_xy_m - mean_xy_m) ** 2 / var_xy_m2, axis=-1)


@dataclasses.dataclass(frozen=True)
class StepScores:
    """Scores of one predictor on a set of windows, per horizon step k = 1..F."""

    n_windows: int
    step_s: float
    error_m: NDArrayFloat  # (F,) mean displacement error
    in_1_sigma: NDArrayFloat  # (F,) share of truths inside the 1-sigma ellipse
    in_2_sigma: NDArrayFloat  # (F,)

    @property
    def ade_m(self) -> float:
        return float(np.mean(self.error_m))

    @property
    def fde_m(self) -> float:
        return float(self.error_m[-1])

    def at_s(self, horizon_s: float) -> int:
        """Index of the step at `horizon_s` after the prediction time."""
        k = int(round(horizon_s / self.step_s)) - 1
        if not 0 <= k < self.error_m.shape[0]:
            raise ValueError(f"horizon {horizon_s} s is outside the forecast (1..{self.error_m.shape[0]} steps of {self.step_s} s)")
        return k

    def to_json(self) -> dict[str, object]:
        return {
            "windows": self.n_windows,
            "step_s": self.step_s,
            "ade_m": self.ade_m,
            "fde_m": self.fde_m,
            "error_m": self.error_m.tolist(),
            "in_1_sigma": self.in_1_sigma.tolist(),
            "in_2_sigma": self.in_2_sigma.tolist(),
        }


def aggregate(errors_m: NDArrayFloat, m2: NDArrayFloat, step_s: float, rows: NDArrayBool | None = None) -> StepScores:
    """Per-step means over the windows `rows` (all when None) of (W, F) errors and squared distances."""
    if rows is not None:
        errors_m, m2 = errors_m[rows], m2[rows]
    n = errors_m.shape[0]
    if n == 0:
        nan = np.full(errors_m.shape[1], np.nan)
        return StepScores(0, step_s, nan, nan, nan)
    return StepScores(n, step_s, errors_m.mean(axis=0), (m2 <= 1.0).mean(axis=0), (m2 <= 4.0).mean(axis=0))


def filtered_tracks(
    history_xy_m: NDArrayFloat, step_s: float, tracker: TrackerConfig, yaw_rad: NDArrayFloat, object_class: np.ndarray
) -> TrackBank:
    """A track bank as the tracker would hold it after perceiving each window's H history positions.

    Args:
        history_xy_m: (W, H, 2) positions, oldest first, one per step of `step_s`.
    """
    w, h, _ = history_xy_m.shape
    if h > HISTORY_FRAMES:
        raise ValueError(f"a {h}-step history is longer than the tracker's {HISTORY_FRAMES} frames")
    x = np.zeros((w, kalman.STATE_DIM))
    x[:, :2] = history_xy_m[:, 0]
    p = kalman.initial_covariance(w, tracker.measurement_std, tracker.initial_velocity_std_mps, tracker.initial_accel_std_mps2)
    filtered = np.zeros((w, HISTORY_FRAMES, 2))
    filtered[:, HISTORY_FRAMES - h] = x[:, :2]
    dt_s = np.full(w, step_s)
    for step in range(1, h):
        x, p = kalman.predict(x, p, dt_s, tracker.accel_noise_std_mps2)
        x, p = kalman.update(x, p, history_xy_m[:, step], tracker.measurement_std)
        filtered[:, HISTORY_FRAMES - h + step] = x[:, :2]
    return TrackBank(
        track_id=np.arange(w, dtype=np.int64),
        object_class=np.asarray(object_class, dtype=np.int64).copy(),
        state=x,
        covariance=p,
        last_update_ns=np.zeros(w, dtype=np.int64),
        size_m=np.ones((w, 3)),
        yaw_rad=np.asarray(yaw_rad, dtype=np.float64).copy(),
        hits=np.full(w, h, dtype=np.int64),
        age_frames=np.full(w, h - 1, dtype=np.int64),
        streak=np.zeros(w, dtype=np.int64),
        cov_trace_history=np.full((w, 1), np.nan),
        history_xy_m=filtered,
        history_valid=np.full(w, h, dtype=np.int64),
    )


def score_predictor(predictor: Predictor, windows: Windows, step_s: float, tracker: TrackerConfig) -> tuple[NDArrayFloat, NDArrayFloat]:
    """(W, F) displacement errors and squared Mahalanobis distances of `predictor` on `windows`."""
    errors, m2 = [], []
    for start in range(0, len(windows), CHUNK_WINDOWS):
        part = windows.select(np.arange(start, min(start + CHUNK_WINDOWS, len(windows))))
        bank = filtered_tracks(part.history_xy_m, step_s, tracker, part.yaw_rad, part.object_class)
        forecast = predictor.predict(bank, 0, step_s, part.horizon_steps)
        errors.append(displacement_errors_m(forecast.mean_xy_m, part.future_xy_m))
        m2.append(mahalanobis_sq(forecast.mean_xy_m, np.maximum(forecast.var_xy_m2, 1e-12), part.future_xy_m))
    if not errors:
        return np.zeros((0, windows.horizon_steps)), np.zeros((0, windows.horizon_steps))
    return np.concatenate(errors), np.concatenate(m2)


@dataclasses.dataclass(frozen=True, eq=False)
class ScoredWindows:
    """Per-window scores of several predictors on one set of windows (pooled by `concat`)."""

    errors_m: dict[str, NDArrayFloat]  # predictor -> (W, F)
    m2: dict[str, NDArrayFloat]  # predictor -> (W, F) squared Mahalanobis distances
    speed_mps: NDArrayFloat  # (W,) speed over the last history step

    def subset(self, predictor: str, step_s: float, min_speed_mps: float | None = None) -> StepScores:
        """Scores of `predictor` on all windows, or on those moving at least `min_speed_mps`."""
        rows = None if min_speed_mps is None else self.speed_mps >= min_speed_mps
        return aggregate(self.errors_m[predictor], self.m2[predictor], step_s, rows)

    @staticmethod
    def concat(parts: list[ScoredWindows]) -> ScoredWindows:
        names = list(parts[0].errors_m)
        return ScoredWindows(
            {n: np.concatenate([p.errors_m[n] for p in parts]) for n in names},
            {n: np.concatenate([p.m2[n] for p in parts]) for n in names},
            np.concatenate([p.speed_mps for p in parts]),
        )


def score_predictors(predictors: dict[str, Predictor], windows: Windows, step_s: float, tracker: TrackerConfig) -> ScoredWindows:
    """Every predictor of `predictors` (name -> predictor) on the same windows, through the same filter."""
    errors, m2 = {}, {}
    for name, predictor in predictors.items():
        errors[name], m2[name] = score_predictor(predictor, windows, step_s, tracker)
    return ScoredWindows(errors, m2, windows.current_speed_mps(step_s))
