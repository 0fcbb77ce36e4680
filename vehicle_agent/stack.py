"""One vehicle's individual stack, free of I/O: replay -> detect -> track -> predict.

The runtime (vehicle_agent/runtime.py) feeds it GPS ticks and moves its outputs over Zenoh;
keeping it pure makes every stage testable without a network.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vehicle_agent.clock import LocalClock, RateGate
from vehicle_agent.config import AgentConfig, DetectorKind, PerceptionConfig, PredictionConfig, PredictorKind, TrackerConfig, TrackerKind
from vehicle_agent.perception.detections import Detections, SceneReplay, detect_gt, detect_gt_occluded
from vehicle_agent.perception.mot import MultiObjectTracker
from vehicle_agent.perception.noisy import NoisyDetector
from vehicle_agent.perception.replay_detections import ReplayDetector, load_detection_table
from vehicle_agent.perception.tracker import GroundTruthIdTracker, TrackBank, Tracker
from vehicle_agent.perception.tracking_metrics import TrackingEvaluator
from vehicle_agent.prediction.forecast import ForecastSet, Predictor
from vehicle_agent.prediction.kalman_calibration import load_calibration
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
        self.replay = SceneReplay(scenario, config.object_id, config.perception.range_m, config.perception.n_rays)
        self._detect = make_detector(config.perception, config.replay_path, config.seed, config.vehicle_id, scenario, self.replay)
        self.tracker = make_tracker(config.tracker)
        # Scored outside the timed part of a step: evaluation is not part of the vehicle's cycle.
        self.tracking_evaluator = TrackingEvaluator(scenario, config.object_id, config.perception.range_m)
        self.predictor = make_predictor(config.prediction, config.tracker.accel_noise_std_mps2, config.perception.frame_rate_hz)
        self.clock = LocalClock(config.clock, int(scenario.timestamps_ns[0]))
        self.frame_gate = RateGate(config.perception.frame_rate_hz)
        self.prediction_gate = RateGate(config.prediction.rate_hz)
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
        return self._detect(frame_index)

    def tracking_summary(self) -> dict[str, Any]:
        """CLEAR MOT scores of this vehicle's tracks so far, with the tracker and detector used."""
        return {
            "tracker": self.config.tracker.kind.value,
            "detector": self.config.perception.detector.value,
            **self.tracking_evaluator.summary(),
        }

    def step(self, gps_time_ns: int) -> StackOutput:
        """Run whatever is due at GPS time `gps_time_ns` on this vehicle's local clock."""
        started = time.perf_counter()
        local_ns = self.clock.local_ns(gps_time_ns)
        frame_index: int | None = None
        tracked_frame: int | None = None
        if self.frame_gate.due(local_ns):
            frame_index = self.scenario.frame_at(gps_time_ns)
            if frame_index != self.last_frame_index:
                if self.scenario.valid[frame_index, self.ego_index]:
                    detections = self.detect(frame_index)
                    self.detections_seen += len(detections)
                    # The frame is stamped with the local clock, as a real sensor driver would.
                    frame_local_ns = self.clock.local_ns(int(self.scenario.timestamps_ns[frame_index]))
                    self.tracker.step(detections, frame_local_ns)
                    tracked_frame = frame_index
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
                self.config.prediction.step_s,
                self.config.prediction.horizon_steps,
            )
        runtime_s = time.perf_counter() - started
        if tracked_frame is not None:
            tracks = self.tracker.tracks
            self.tracking_evaluator.update(tracked_frame, tracks.track_id, tracks.state[:, :2])
        return StackOutput(
            gps_time_ns=gps_time_ns,
            local_time_ns=local_ns,
            frame_index=frame_index,
            forecasts=forecasts,
            forecast_frame_index=self.last_frame_index if forecasts is not None else None,
            runtime_s=runtime_s,
        )


def make_detector(
    perception: PerceptionConfig, replay_path: Path | None, run_seed: int, vehicle_id: str, scenario: Scenario, replay: SceneReplay
) -> Callable[[int], Detections]:
    """The configured detector as a function of the frame index. replay_path: the replay
    detector's file for this vehicle (AgentConfig.replay_path); run_seed and vehicle_id seed the
    noisy detector's draws."""
    kind = perception.detector
    if kind is DetectorKind.GT:
        return lambda frame: detect_gt(replay.view(frame))
    if kind is DetectorKind.GT_OCC:
        threshold = perception.occlusion_threshold
        return lambda frame: detect_gt_occluded(replay.view(frame), threshold)
    if kind is DetectorKind.NOISY:
        noisy = NoisyDetector(perception.noisy, perception.occlusion_threshold, perception.range_m, run_seed, vehicle_id)
        return lambda frame: noisy.detect(replay.view(frame), frame)
    if kind is DetectorKind.REPLAY:
        if replay_path is None:  # PerceptionConfig requires perception.replay.path for this detector
            raise ValueError(f"vehicle {vehicle_id!r}: the replay detector needs perception.replay.path")
        detector = ReplayDetector(
            load_detection_table(replay_path, scenario.timestamps_ns), perception.replay.min_score, perception.range_m
        )
        ego = replay.ego_index
        # No ray casting here: the file already is what the detector saw.
        return lambda frame: detector.detect(frame, scenario.xy[frame, ego])
    raise ValueError(f"unknown detector {kind!r}")


def predictor_checkpoint_path(prediction: PredictionConfig) -> Path:
    """The checkpoint a learned predictor reads: the configured one, else the one shipped for its kind."""
    if prediction.checkpoint is not None:
        return Path(prediction.checkpoint)
    from vehicle_agent.prediction.checkpoint import shipped_checkpoint

    return shipped_checkpoint(prediction.kind.value)


def make_predictor(prediction: PredictionConfig, accel_noise_std_mps2: float, frame_rate_hz: float) -> Predictor:
    """The configured predictor; a learned one is loaded and checked against the agent's step,
    horizon and frame rate here, so a bad checkpoint fails the agent at start-up.
    accel_noise_std_mps2: the tracker's process noise, which the Kalman rollout continues."""
    if prediction.kind is PredictorKind.KALMAN:
        return KalmanPredictor(accel_noise_std_mps2, load_calibration(prediction.kalman_calibration))
    # torch is imported only for the learned predictors: a KF agent stays small and starts fast.
    import torch

    from vehicle_agent.prediction.checkpoint import load_checkpoint
    from vehicle_agent.prediction.learned import LearnedPredictor

    # One process per vehicle on a shared machine: intra-op threads would only contend.
    torch.set_num_threads(1)
    path = predictor_checkpoint_path(prediction)
    checkpoint = load_checkpoint(path, expected_kind=prediction.kind.value)
    try:
        predictor = LearnedPredictor(checkpoint.network(path), checkpoint.config, frame_period_s=1.0 / frame_rate_hz)
        predictor.check_output(prediction.step_s, prediction.horizon_steps)
    except ValueError as error:
        raise ValueError(f"predictor checkpoint {path}: {error}") from None
    return predictor


def make_tracker(tracker: TrackerConfig) -> Tracker:
    """The configured tracker: by ground-truth id, or detection-based (MOT)."""
    if tracker.kind is TrackerKind.MOT:
        return MultiObjectTracker(tracker)
    return GroundTruthIdTracker(tracker)
