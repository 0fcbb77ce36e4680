"""One vehicle's individual stack, free of I/O: replay -> detect -> track -> predict.

The runtime (vehicle_agent/runtime.py) feeds it GPS ticks and moves its outputs over Zenoh;
keeping it pure makes every stage testable without a network.

Sensor frames are captured at the vehicle's own GPS times, out of phase with the scenario's
frames: when a frame is due (on the local clock), every detector but `replay` and `dataset`
captures it at the tick's GPS time itself and sees the world then (Scenario.state_at: objects
interpolated between the scenario's frames). Those two have detections at the recorded frame
times only (the scenario's timestamps): they perceive the last scenario frame at or before the
tick, captured at that frame's timestamp, and each scenario frame once, when it is new.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vehicle_agent.clock import LocalClock, RateGate
from vehicle_agent.config import AgentConfig, DetectorKind, PerceptionConfig, PredictionConfig, PredictorKind, TrackerConfig, TrackerKind
from vehicle_agent.perception.dataset_views import DatasetViewDetector
from vehicle_agent.perception.detections import Detections, SceneReplay, SensorFrame, detect_gt, detect_gt_occluded
from vehicle_agent.perception.mot import MultiObjectTracker
from vehicle_agent.perception.noisy import NoisyDetector
from vehicle_agent.perception.replay_detections import ReplayDetector, load_detection_table
from vehicle_agent.perception.tracker import GroundTruthIdTracker, TrackBank, Tracker
from vehicle_agent.perception.tracking_metrics import TrackingEvaluator
from vehicle_agent.prediction.forecast import ForecastSet, Predictor
from vehicle_agent.prediction.kalman_calibration import load_calibration
from vehicle_agent.prediction.kalman_predictor import KalmanPredictor
from vehicle_agent.scenario.model import Scenario, SceneState


@dataclasses.dataclass(frozen=True, eq=False)
class StackOutput:
    """What the stack produced at one tick (None where the task was not due)."""

    gps_time_ns: int
    local_time_ns: int
    frame_index: int | None  # last scenario frame at or before the capture time of the frame perceived at this tick
    forecasts: ForecastSet | None
    forecast_frame_index: int | None  # the same for the frame the forecasts' current state comes from (pictures)
    runtime_s: float  # wall time of perception + tracking + prediction at this tick
    frame_gps_ns: int | None  # true GPS capture time of the frame perceived at this tick (None: none perceived)
    forecast_frame_gps_ns: int | None  # true GPS capture time of the frame the forecasts are anchored to


class VehicleStack:
    """One vehicle's replay -> detect -> track -> predict, stepped at GPS ticks (see the module
    docstring for when and where sensor frames are captured)."""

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
        self.clock = LocalClock(config.clock, int(scenario.timestamps_ns[0]), config.seed, config.vehicle_id)
        self.frame_gate = RateGate(config.perception.frame_rate_hz)
        self.prediction_gate = RateGate(config.prediction.rate_hz)
        # The replay and dataset detectors perceive at the recorded frame times only (module docstring).
        self.captures_at_frame_times = config.perception.detector.captures_at_frame_times
        self.frames_perceived = 0  # the frame counter: SensorFrame.count of the next frame
        self.last_frame_index: int | None = None
        self.last_frame_gps_ns: int | None = None
        self.last_frame_local_ns: int | None = None
        self.detections_seen = 0
        self.ego_missing_frames = 0  # due frames not perceived: ego not in the scene at the capture time
        self._state: SceneState | None = None  # the last state_at, reused for the same time

    @property
    def tracks(self) -> TrackBank:
        return self.tracker.tracks

    def state_at(self, gps_ns: int) -> SceneState:
        """The world at GPS time `gps_ns` (Scenario.state_at; the last one is reused). Safe from
        another thread: the cache is read and written once, never re-read after a check."""
        state = self._state
        if state is None or state.gps_ns != gps_ns:
            state = self.scenario.state_at(gps_ns)
            self._state = state
        return state

    def ego_pose(self, frame_index: int) -> tuple[float, float, float]:
        """The ego's true (x, y, yaw) at scenario frame `frame_index`."""
        xy = self.scenario.xy[frame_index, self.ego_index]
        return float(xy[0]), float(xy[1]), float(self.scenario.yaw_rad[frame_index, self.ego_index])

    def ego_pose_at(self, gps_ns: int) -> tuple[float, float, float]:
        """The ego's true (x, y, yaw) at GPS time `gps_ns`, interpolated between frames
        (ValueError outside the scenario's span; meaningless where the ego is not valid)."""
        state = self.state_at(gps_ns)
        xy = state.xy_m[self.ego_index]
        return float(xy[0]), float(xy[1]), float(state.yaw_rad[self.ego_index])

    def capture_time_ns(self, gps_time_ns: int) -> int:
        """The GPS time at which a frame due at `gps_time_ns` is captured: that time itself, or for
        the replay and dataset detectors the timestamp of the last scenario frame at or before it."""
        if self.captures_at_frame_times:
            return int(self.scenario.timestamps_ns[self.scenario.frame_at(gps_time_ns)])
        return int(gps_time_ns)

    def sensor_frame(self, gps_time_ns: int, count: int | None = None) -> SensorFrame:
        """The sensor frame due at `gps_time_ns` (captured at capture_time_ns), numbered `count`
        (default: the next number of this vehicle's frame counter)."""
        capture_ns = self.capture_time_ns(gps_time_ns)
        return SensorFrame(count=self.frames_perceived if count is None else count, gps_ns=capture_ns, state=self.state_at(capture_ns))

    def detect(self, frame: SensorFrame) -> Detections:
        return self._detect(frame)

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
        perceived: SensorFrame | None = None
        if self.frame_gate.due(local_ns):
            capture_ns = self.capture_time_ns(gps_time_ns)
            if capture_ns != self.last_frame_gps_ns:  # for replay and dataset: a scenario frame not perceived yet
                # Outside the scenario's span there is no world, and no ego, to perceive.
                if self.scenario.covers(capture_ns) and self.state_at(capture_ns).valid[self.ego_index]:
                    frame = self.sensor_frame(gps_time_ns)
                    detections = self.detect(frame)
                    self.detections_seen += len(detections)
                    # The frame is stamped with the local clock, as a real sensor driver would.
                    frame_local_ns = self.clock.local_ns(frame.gps_ns)
                    self.tracker.step(detections, frame_local_ns)
                    perceived = frame
                    self.frames_perceived += 1
                    self.last_frame_index = frame.frame_index
                    self.last_frame_gps_ns = frame.gps_ns
                    self.last_frame_local_ns = frame_local_ns
                else:
                    self.ego_missing_frames += 1

        forecasts: ForecastSet | None = None
        if self.last_frame_local_ns is not None and self.prediction_gate.due(local_ns):
            forecasts = self.predictor.predict(
                self.tracker.tracks,
                self.last_frame_local_ns,
                self.config.prediction.step_s,
                self.config.prediction.horizon_steps,
            )
        runtime_s = time.perf_counter() - started
        if perceived is not None:
            tracks = self.tracker.tracks
            self.tracking_evaluator.update(perceived.state, tracks.track_id, tracks.state[:, :2])
        return StackOutput(
            gps_time_ns=gps_time_ns,
            local_time_ns=local_ns,
            frame_index=perceived.frame_index if perceived is not None else None,
            forecasts=forecasts,
            forecast_frame_index=self.last_frame_index if forecasts is not None else None,
            runtime_s=runtime_s,
            frame_gps_ns=perceived.gps_ns if perceived is not None else None,
            forecast_frame_gps_ns=self.last_frame_gps_ns if forecasts is not None else None,
        )


def make_detector(
    perception: PerceptionConfig, replay_path: Path | None, run_seed: int, vehicle_id: str, scenario: Scenario, replay: SceneReplay
) -> Callable[[SensorFrame], Detections]:
    """The configured detector as a function of the sensor frame. replay_path: the replay
    detector's file for this vehicle (AgentConfig.replay_path); run_seed and vehicle_id seed the
    noisy detector's draws (keyed by the frame's count)."""
    kind = perception.detector
    if kind is DetectorKind.GT:
        return lambda frame: detect_gt(replay.view_at(frame.state))
    if kind is DetectorKind.GT_OCC:
        threshold = perception.occlusion_threshold
        return lambda frame: detect_gt_occluded(replay.view_at(frame.state), threshold)
    if kind is DetectorKind.NOISY:
        noisy = NoisyDetector(perception.noisy, perception.occlusion_threshold, perception.range_m, run_seed, vehicle_id)
        return lambda frame: noisy.detect(replay.view_at(frame.state), frame.count)
    if kind is DetectorKind.REPLAY:
        if replay_path is None:  # PerceptionConfig requires perception.replay.path for this detector
            raise ValueError(f"vehicle {vehicle_id!r}: the replay detector needs perception.replay.path")
        detector = ReplayDetector(
            load_detection_table(replay_path, scenario.timestamps_ns), perception.replay.min_score, perception.range_m
        )
        ego = replay.ego_index
        # No ray casting here: the file already is what the detector saw, at the recorded frame
        # times only (the stack captures its frames at those: module docstring).
        return lambda frame: detector.detect(frame.frame_index, scenario.xy[frame.frame_index, ego])
    if kind is DetectorKind.DATASET:
        views = DatasetViewDetector(scenario, int(scenario.object_ids[replay.ego_index]), perception.range_m)
        return lambda frame: views.detect(frame.frame_index)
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
