"""The `dataset` detector: a vehicle sees what the cooperative dataset says it saw.

Cooperative datasets record each perceiving party's own view (`Scenario.views`: OPV2V's
per-CAV object lists, V2V4Real's per-CAV labels, DeepAccident's boxes with LiDAR points or
camera visibility, V2X-Seq's per-side tracks). Replaying that view is closer to the real
vehicle than ray casting on the reference boxes, which is what `gt_occ` does. The view exists
at the recorded frame times only, so a vehicle with this detector perceives the last recorded
frame at or before its due time, captured at that frame's timestamp, each frame once (as the
`replay` detector; vehicle_agent/stack.py).

Per frame, the detections are the non-IV objects the party saw within the vehicle's perception
range (the range bounds what the vehicle perceives and is evaluated on, whatever the dataset's
sensor reached). Their boxes are the party's own where the dataset has them (its own labels or
tracks), else the reference boxes; sizes are the scenario's per object. They carry the
reference object ids, so the ground-truth-id tracker works on them; the occlusion score is not
known (NaN).
"""

from __future__ import annotations

import numpy as np

from vehicle_agent.perception.detections import Detections
from vehicle_agent.scenario.model import Scenario

# The schemes whose scenarios record what each party saw (launcher/scenarios.py): the error of a
# detector without views names them.
COOPERATIVE_SCHEMES = "opv2v:, v2v4real:, deepaccident:, v2x-seq:"


class DatasetViewDetector:
    """One party's recorded view of a scenario, frame by frame."""

    def __init__(self, scenario: Scenario, ego_object_id: int, perception_range_m: float) -> None:
        views = scenario.views
        if views is None:
            raise ValueError(
                f"perception.detector 'dataset' replays what each vehicle saw in a cooperative dataset, but scenario "
                f"{scenario.name!r} records no such views (they come from {COOPERATIVE_SCHEMES}); use detector 'gt_occ'"
            )
        if ego_object_id not in views.party_ids:
            raise ValueError(
                f"perception.detector 'dataset': object {ego_object_id} of scenario {scenario.name!r} has no recorded view "
                f"(the parties with one: {views.party_ids.tolist()}); use detector 'gt_occ' for it"
            )
        if not perception_range_m > 0.0:
            raise ValueError(f"perception range must be positive, got {perception_range_m}")
        self.scenario = scenario
        self.party = views.party_index(ego_object_id)
        self.ego_index = scenario.index_of(ego_object_id)
        self.perception_range_m = perception_range_m
        self.source = views.source
        self._is_target = ~scenario.is_iv

    def detect(self, frame_index: int) -> Detections:
        """What the party saw at recorded frame `frame_index`, within range of its true position then."""
        sc = self.scenario
        views = sc.views
        assert views is not None  # checked in __init__
        seen = views.seen[frame_index, self.party] & self._is_target
        if views.position_m is not None and views.yaw_rad is not None:
            xy = views.position_m[frame_index, self.party, :, :2]
            yaw = views.yaw_rad[frame_index, self.party]
        else:
            xy = sc.position_m[frame_index, :, :2]
            yaw = sc.yaw_rad[frame_index]
        ego_xy = sc.position_m[frame_index, self.ego_index, :2]
        rows = np.flatnonzero(seen)
        rows = rows[np.linalg.norm(xy[rows] - ego_xy, axis=1) <= self.perception_range_m]
        return Detections(
            object_id=sc.object_ids[rows],
            object_class=sc.object_class[rows],
            xy_m=xy[rows],
            size_m=sc.size_m[rows],
            yaw_rad=yaw[rows],
            occlusion=np.full(rows.size, np.nan),
        )
