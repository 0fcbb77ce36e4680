"""How much of each IV's in-range ground truth its sensor cannot see, over a whole scenario.

Reported when a scenario is converted (`launch-scenario convert`), computed by the same replay
as the vehicles' own (perception/detections.py SceneReplay, ray-casting occlusion). It lives in
perception, not beside the IV choice in scenario/virtual_ivs.py, because it runs perception on a
scenario, and the scenario layer stays below perception.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vehicle_agent.perception.detections import SceneReplay
from vehicle_agent.scenario.model import Scenario


@dataclasses.dataclass(frozen=True)
class IvOcclusion:
    """How much of an IV's in-range ground truth its sensor cannot see, pooled over its frames."""

    object_id: int
    n_frames: int  # frames in which the IV exists
    n_in_range: int  # target boxes within perception range, summed over those frames
    n_occluded: int  # of which the occlusion score exceeds the threshold

    @property
    def occluded_fraction(self) -> float:
        return self.n_occluded / self.n_in_range if self.n_in_range else 0.0


def iv_occlusion(scenario: Scenario, perception_range_m: float, n_rays: int, occlusion_threshold: float) -> list[IvOcclusion]:
    """Per IV, the in-range targets and those occluded beyond `occlusion_threshold`, exactly as the
    vehicle's replay computes them (perception/detections.py SceneReplay, ray-casting occlusion)."""
    summaries = []
    for iv in scenario.iv_ids:
        replay = SceneReplay(scenario, iv, perception_range_m, n_rays)
        frames = np.flatnonzero(scenario.valid[:, replay.ego_index])
        scores = [replay.view(int(frame)).in_range.occlusion for frame in frames]
        pooled = np.concatenate(scores) if scores else np.zeros(0)
        summaries.append(IvOcclusion(int(iv), int(frames.size), int(pooled.size), int(np.count_nonzero(pooled > occlusion_threshold))))
    return summaries
