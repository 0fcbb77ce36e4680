"""Kalman-filter predictor: each track's CA filter rolled forward over the horizon.

The per-step variance is the filter's propagated position covariance (its diagonal), so the
forecast's uncertainty grows with the horizon and with the time the track has coasted, scaled by
the calibration of `kalman_calibration` (per horizon time, class group and track age) unless it is off.
"""

from __future__ import annotations

import numpy as np

from vehicle_agent.perception import kalman
from vehicle_agent.perception.tracker import TrackBank
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.prediction.kalman_calibration import KalmanCalibration


class KalmanPredictor:
    def __init__(self, accel_noise_std_mps2: float, calibration: KalmanCalibration | None = None) -> None:
        self.accel_noise_std_mps2 = accel_noise_std_mps2
        self.calibration = calibration

    def predict(self, tracks: TrackBank, prediction_time_ns: int, step_s: float, n_steps: int) -> ForecastSet:
        """Forecast every track from its state at `prediction_time_ns` (all tracks share it)."""
        if len(tracks) == 0:
            return ForecastSet.empty(prediction_time_ns, step_s, n_steps)
        mean_xy, var_xy = kalman.rollout(tracks.state, tracks.covariance, step_s, n_steps, self.accel_noise_std_mps2)
        var_xy = np.maximum(var_xy, 0.0)
        if self.calibration is not None:
            var_xy = (
                var_xy
                * self.calibration.scale(tracks.object_class, tracks.hits, np.arange(1, n_steps + 1, dtype=np.float64) * step_s)[:, :, None]
            )
        return ForecastSet.of_tracks(tracks, prediction_time_ns, step_s, mean_xy, var_xy)
