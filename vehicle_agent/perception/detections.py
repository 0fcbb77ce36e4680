"""Detections of one sensor frame and the detectors that produce them from the replayed scene.

A vehicle captures its sensor frames at its own GPS times, out of phase with the scenario's
frames: a `SensorFrame` is one capture (the vehicle's frame counter, the capture time and the
world at that time, `Scenario.state_at`), and `SceneReplay.view_at` what the sensor sees in it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vehicle_agent.perception.occlusion import occlusion_scores
from vehicle_agent.scenario.model import Scenario, SceneState
from vehicle_agent.typing import NDArrayFloat, NDArrayInt

# object_id of detections that do not come with a ground-truth identity (replay, noisy): the
# detection-based tracker must work from positions and classes alone.
UNKNOWN_ID = -1


@dataclasses.dataclass(frozen=True, eq=False)
class Detections:
    """D boxes of one frame in the scenario's global frame.

    object_id holds ground-truth ids for the gt, gt_occ and dataset detectors and UNKNOWN_ID otherwise;
    occlusion is NaN where the detector does not know it.
    """

    object_id: NDArrayInt  # (D,)
    object_class: NDArrayInt  # (D,)
    xy_m: NDArrayFloat  # (D, 2)
    size_m: NDArrayFloat  # (D, 3)
    yaw_rad: NDArrayFloat  # (D,)
    occlusion: NDArrayFloat  # (D,) occlusion score of the kept boxes

    def __len__(self) -> int:
        return int(self.object_id.shape[0])

    def select(self, keep: np.ndarray) -> Detections:
        """The detections at a boolean mask or index array."""
        return Detections(**{f.name: getattr(self, f.name)[keep] for f in dataclasses.fields(self)})

    @staticmethod
    def concat(a: Detections, b: Detections) -> Detections:
        """The detections of `a` followed by those of `b`."""
        return Detections(**{f.name: np.concatenate([getattr(a, f.name), getattr(b, f.name)]) for f in dataclasses.fields(a)})

    @classmethod
    def empty(cls) -> Detections:
        return cls(
            object_id=np.zeros(0, dtype=np.int64),
            object_class=np.zeros(0, dtype=np.int64),
            xy_m=np.zeros((0, 2)),
            size_m=np.zeros((0, 3)),
            yaw_rad=np.zeros(0),
            occlusion=np.zeros(0),
        )


@dataclasses.dataclass(frozen=True, eq=False)
class SensorFrame:
    """One sensor frame of one vehicle: what a detector is a function of.

    count: the vehicle's own counter of perceived frames (0, 1, 2, ...), a key that does not
    depend on the scenario's frame grid (the noisy detector seeds its draws with it);
    gps_ns: the true GPS capture time; state: the world at that time.
    """

    count: int
    gps_ns: int
    state: SceneState

    @property
    def frame_index(self) -> int:
        """The last scenario frame at or before the capture time."""
        return self.state.frame_index


@dataclasses.dataclass(frozen=True, eq=False)
class FrameView:
    """What one IV's sensor sees in one frame, before the detector's decision."""

    ego_xy_m: NDArrayFloat  # (2,)
    ego_yaw_rad: float
    in_range: Detections  # every non-IV object within perception range, with its occlusion score


class SceneReplay:
    """Replays one IV's view of a scenario: boxes in range with ray-cast occlusion scores.

    Every other valid object, IVs included, may occlude; only non-IV objects are targets.
    """

    def __init__(self, scenario: Scenario, ego_object_id: int, perception_range_m: float, n_rays: int) -> None:
        self.scenario = scenario
        self.ego_index = scenario.index_of(ego_object_id)
        self.perception_range_m = perception_range_m
        self.n_rays = n_rays
        self._is_target = ~scenario.is_iv

    def view(self, frame: int) -> FrameView:
        """The view at scenario frame `frame`'s timestamp."""
        return self.view_at(self.scenario.state_at(int(self.scenario.timestamps_ns[frame])))

    def view_at(self, state: SceneState) -> FrameView:
        """The view in the world `state` (Scenario.state_at of the capture time)."""
        sc = self.scenario
        valid = state.valid.copy()
        if not valid[self.ego_index]:
            raise ValueError(
                f"ego object {sc.object_ids[self.ego_index]} is not valid at GPS time {state.gps_ns} ns "
                f"(after frame {state.frame_index}) of {sc.name!r}"
            )
        xy = state.xy_m
        yaw = state.yaw_rad
        ego_xy = xy[self.ego_index]
        valid[self.ego_index] = False
        distance = np.linalg.norm(xy - ego_xy, axis=1)
        # Boxes beyond range cannot be nearer than an in-range target, so they never occlude one.
        candidates = np.flatnonzero(valid & (distance <= self.perception_range_m))
        scores = occlusion_scores(
            ego_xy,
            xy[candidates],
            sc.size_m[candidates, :2],
            sc.size_m[candidates, 2],
            yaw[candidates],
            n_rays=self.n_rays,
        )
        targets = self._is_target[candidates]
        rows = candidates[targets]
        boxes = Detections(
            object_id=sc.object_ids[rows],
            object_class=sc.object_class[rows],
            xy_m=xy[rows],
            size_m=sc.size_m[rows],
            yaw_rad=yaw[rows],
            occlusion=scores[targets],
        )
        return FrameView(ego_xy_m=ego_xy, ego_yaw_rad=float(yaw[self.ego_index]), in_range=boxes)


def detect_gt(view: FrameView) -> Detections:
    """Every box in range, occluded or not (the paper's no-occlusion setting)."""
    return view.in_range


def detect_gt_occluded(view: FrameView, occlusion_threshold: float) -> Detections:
    """Boxes in range whose occlusion score is at most the threshold (paper: drop > 0.75)."""
    return view.in_range.select(view.in_range.occlusion <= occlusion_threshold)
