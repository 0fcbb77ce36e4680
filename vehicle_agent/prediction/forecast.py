"""The forecast set: what a predictor outputs, what a packet carries and what the collector scores."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Protocol

import numpy as np

from vehicle_agent.typing import NDArrayFloat, NDArrayInt

if TYPE_CHECKING:
    from vehicle_agent.perception.tracker import TrackBank


@dataclasses.dataclass(frozen=True, eq=False)
class ForecastSet:
    """Forecasts of K targets made at one prediction time, on one time step.

    Attributes:
        prediction_time_ns: (GPS-estimate) time of the targets' current state.
        step_s: sample k of the forecast is at prediction_time + (k + 1) * step_s.
        target_id: (K,) track ids (ground-truth ids under the ground-truth-ID tracker).
        target_class: (K,) ObjectClass values.
        size_m: (K, 3) box length, width, height.
        state_xy_m: (K, 2) current position estimate.
        velocity_mps: (K, 2) current velocity estimate.
        yaw_rad: (K,) current heading estimate.
        mean_xy_m: (K, H, 2) forecast positions.
        var_xy_m2: (K, H, 2) per-step marginal variances of x and y.
    """

    prediction_time_ns: int
    step_s: float
    target_id: NDArrayInt
    target_class: NDArrayInt
    size_m: NDArrayFloat
    state_xy_m: NDArrayFloat
    velocity_mps: NDArrayFloat
    yaw_rad: NDArrayFloat
    mean_xy_m: NDArrayFloat
    var_xy_m2: NDArrayFloat

    def __post_init__(self) -> None:
        k = self.target_id.shape[0]
        h = self.mean_xy_m.shape[1] if self.mean_xy_m.ndim == 3 else -1
        shapes = {
            "target_class": (self.target_class, (k,)),
            "size_m": (self.size_m, (k, 3)),
            "state_xy_m": (self.state_xy_m, (k, 2)),
            "velocity_mps": (self.velocity_mps, (k, 2)),
            "yaw_rad": (self.yaw_rad, (k,)),
            "mean_xy_m": (self.mean_xy_m, (k, h, 2)),
            "var_xy_m2": (self.var_xy_m2, (k, h, 2)),
        }
        for name, (array, shape) in shapes.items():
            if array.shape != shape:
                raise ValueError(f"ForecastSet.{name} has shape {array.shape}, expected {shape}")
        if self.step_s <= 0:
            raise ValueError(f"ForecastSet.step_s must be positive, got {self.step_s}")

    @property
    def n_targets(self) -> int:
        return int(self.target_id.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.mean_xy_m.shape[1])

    def sample_times_ns(self) -> NDArrayInt:
        """(H,) times of the forecast samples."""
        steps = np.arange(1, self.n_steps + 1, dtype=np.float64) * self.step_s * 1e9
        return self.prediction_time_ns + np.round(steps).astype(np.int64)

    @classmethod
    def of_tracks(
        cls, tracks: TrackBank, prediction_time_ns: int, step_s: float, mean_xy_m: NDArrayFloat, var_xy_m2: NDArrayFloat
    ) -> ForecastSet:
        """Forecasts (K, H, 2) of the K tracks, with each track's identity and current state."""
        return cls(
            prediction_time_ns=prediction_time_ns,
            step_s=step_s,
            target_id=tracks.track_id.copy(),
            target_class=tracks.object_class.copy(),
            size_m=tracks.size_m.copy(),
            state_xy_m=tracks.state[:, :2].copy(),
            velocity_mps=tracks.state[:, 2:4].copy(),
            yaw_rad=tracks.yaw_rad.copy(),
            mean_xy_m=mean_xy_m,
            var_xy_m2=var_xy_m2,
        )

    @classmethod
    def empty(cls, prediction_time_ns: int, step_s: float, n_steps: int) -> ForecastSet:
        return cls(
            prediction_time_ns=prediction_time_ns,
            step_s=step_s,
            target_id=np.zeros(0, dtype=np.int64),
            target_class=np.zeros(0, dtype=np.int64),
            size_m=np.zeros((0, 3)),
            state_xy_m=np.zeros((0, 2)),
            velocity_mps=np.zeros((0, 2)),
            yaw_rad=np.zeros(0),
            mean_xy_m=np.zeros((0, n_steps, 2)),
            var_xy_m2=np.zeros((0, n_steps, 2)),
        )


class Predictor(Protocol):
    """What the stack and the offline evaluation need of a predictor: a ForecastSet for every
    track, on the given step and horizon."""

    def predict(self, tracks: TrackBank, prediction_time_ns: int, step_s: float, n_steps: int) -> ForecastSet: ...
