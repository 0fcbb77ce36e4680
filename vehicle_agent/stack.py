"""One vehicle's individual stack, free of I/O: replay -> detect -> track -> predict.

The runtime (vehicle_agent/runtime.py) feeds it GPS ticks and moves its outputs over Zenoh;
keeping it pure makes every stage testable without a network.
"""

from __future__ import annotations

import dataclasses
import time

from vehicle_agent.clock import LocalClock, RateGate
from vehicle_agent.config import AgentConfig, DetectorKind
from vehicle_agent.perception.detections import Detections, SceneReplay, detect_gt, detect_gt_occluded
from vehicle_agent.perception.tracker import GroundTruthIdTracker, TrackBank
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.prediction.kalman_predictor import KalmanPredictor
from vehicle_agent.scenario.model import Scenario


@dataclasses.dataclass(frozen=True, eq=False)
class StackOutput:
    """What the stack produced at one tick (None where the task was not due)."""

    gps_time_ns: int
    local_time_ns: int
    frame_index: int | None  # scenario frame perceived at this tick
    forecasts: ForecastSet | None
    forecast_frame_index: int | None  # frame the forecasts' current state comes from
    runtime_s: float  # wall time of perception + tracking + prediction at this tick


class VehicleStack:
    def __init__(self, config: AgentConfig, scenario: Scenario) -> None:
        self.config = config
        self.scenario = scenario
        self.ego_index = scenario.index_of(config.object_id)
        self.replay = SceneReplay(scenario, config.object_id, config.perception_range_m, config.n_rays)
        self.tracker = GroundTruthIdTracker(config.tracker)
        self.predictor = KalmanPredictor(config.tracker.accel_noise_std_mps2)
        self.clock = LocalClock(config.clock, int(scenario.timestamps_ns[0]))
        self.frame_gate = RateGate(config.frame_rate_hz)
        self.prediction_gate = RateGate(config.prediction_rate_hz)
        self.last_frame_index: int | None = None
        self.last_frame_local_ns: int | None = None
        self.detections_seen = 0
        self.ego_missing_frames = 0

    @property
    def tracks(self) -> TrackBank:
        return self.tracker.tracks

    def ego_pose(self, frame_index: int) -> tuple[float, float, float]:
        xy = self.scenario.xy[frame_index, self.ego_index]
        return float(xy[0]), float(xy[1]), float(self.scenario.yaw_rad[frame_index, self.ego_index])

    def detect(self, frame_index: int) -> Detections:
        view = self.replay.view(frame_index)
        if self.config.detector is DetectorKind.GT:
            return detect_gt(view)
        return detect_gt_occluded(view, self.config.occlusion_threshold)

    def step(self, gps_time_ns: int) -> StackOutput:
        """Run whatever is due at GPS time `gps_time_ns` on this vehicle's local clock."""
        started = time.perf_counter()
        local_ns = self.clock.local_ns(gps_time_ns)
        frame_index: int | None = None
        if self.frame_gate.due(local_ns):
            frame_index = self.scenario.frame_at(gps_time_ns)
            if frame_index != self.last_frame_index:
                if self.scenario.valid[frame_index, self.ego_index]:
                    detections = self.detect(frame_index)
                    self.detections_seen += len(detections)
                    # The frame is stamped with the local clock, as a real sensor driver would.
                    frame_local_ns = self.clock.local_ns(int(self.scenario.timestamps_ns[frame_index]))
                    self.tracker.step(detections, frame_local_ns)
                    self.last_frame_index = frame_index
                    self.last_frame_local_ns = frame_local_ns
                else:
                    self.ego_missing_frames += 1
                    frame_index = None

        forecasts: ForecastSet | None = None
        if self.last_frame_local_ns is not None and self.prediction_gate.due(local_ns):
            forecasts = self.predictor.predict(
                self.tracker.tracks,
                self.last_frame_local_ns,
                self.config.prediction_step_s,
                self.config.horizon_steps,
            )
        return StackOutput(
            gps_time_ns=gps_time_ns,
            local_time_ns=local_ns,
            frame_index=frame_index,
            forecasts=forecasts,
            forecast_frame_index=self.last_frame_index if forecasts is not None else None,
            runtime_s=time.perf_counter() - started,
        )

