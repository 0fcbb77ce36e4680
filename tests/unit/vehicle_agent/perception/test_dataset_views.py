"""The dataset detector replays what a cooperative dataset says each party saw."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle_agent.config import AgentConfig, DetectorKind, PerceptionConfig, TrackerConfig, TrackerKind
from vehicle_agent.perception.dataset_views import DatasetViewDetector
from vehicle_agent.scenario.model import PartyViews, Scenario
from vehicle_agent.stack import VehicleStack

DT_NS = 100_000_000
PHASE_NS = 37_000_000  # ticks out of phase with the recorded frames


def _scene(own_boxes: bool, t: int = 12) -> Scenario:
    """IVs 0 (at the origin) and 3 (at (40, 0)); target 1 drives +x at 5 m/s from (10, 2), seen by IV 0
    at even frames only; target 2 at (45, 5), seen by IV 3 only; target 4 at (80, 0), seen by IV 0 but
    beyond a 50 m range. With own boxes, IV 0 places target 1 0.3 m off in y and turned by 0.1 rad."""
    n = 5
    position = np.zeros((t, n, 3))
    position[:, 1, 0] = 10.0 + 0.5 * np.arange(t)
    position[:, 1, 1] = 2.0
    position[:, 2, :2] = (45.0, 5.0)
    position[:, 3, 0] = 40.0
    position[:, 4, 0] = 80.0
    seen = np.zeros((t, 2, n), dtype=bool)
    seen[::2, 0, 1] = True
    seen[:, 0, 3] = True  # an IV seen by another: never a detection (IVs are not targets)
    seen[:, 0, 4] = True
    seen[:, 1, 2] = True
    views_position = views_yaw = None
    if own_boxes:
        views_position = np.where(seen[..., None], position[:, None], np.nan)
        views_position[:, 0, 1, 1] += 0.3
        views_yaw = np.where(seen, 0.1, np.nan)
    views = PartyViews(party_ids=np.array([0, 3]), seen=seen, source="test: who saw whom", position_m=views_position, yaw_rad=views_yaw)
    return Scenario(
        name="test:views",
        timestamps_ns=np.arange(t, dtype=np.int64) * DT_NS,
        object_ids=np.arange(n, dtype=np.int64),
        object_class=np.array([0, 0, 5, 0, 0], dtype=np.int64),
        size_m=np.tile([4.5, 1.9, 1.5], (n, 1)),
        position_m=position,
        yaw_rad=np.zeros((t, n)),
        velocity_mps=np.zeros((t, n, 2)),
        valid=np.ones((t, n), dtype=bool),
        iv_ids=(0, 3),
        views=views,
    )


@pytest.mark.parametrize("own_boxes", [False, True], ids=["reference-boxes", "own-boxes"])
def test_each_party_sees_its_recorded_targets_within_range(own_boxes: bool) -> None:
    scene = _scene(own_boxes)
    iv0 = DatasetViewDetector(scene, 0, perception_range_m=50.0)
    at_0, at_1 = iv0.detect(0), iv0.detect(1)
    assert at_0.object_id.tolist() == [1] and len(at_1) == 0  # IV 3 and the far target 4 are not detections
    np.testing.assert_allclose(at_0.xy_m[0], (10.0, 2.3) if own_boxes else (10.0, 2.0))
    assert at_0.yaw_rad[0] == pytest.approx(0.1 if own_boxes else 0.0)
    np.testing.assert_array_equal(at_0.size_m, [[4.5, 1.9, 1.5]])
    assert np.isnan(at_0.occlusion).all()
    iv3 = DatasetViewDetector(scene, 3, perception_range_m=50.0)
    assert iv3.detect(5).object_id.tolist() == [2] and iv3.detect(5).object_class.tolist() == [5]
    assert DatasetViewDetector(scene, 0, perception_range_m=100.0).detect(1).object_id.tolist() == [4]


def test_a_scenario_without_views_or_a_vehicle_without_one_is_refused_naming_it() -> None:
    scene = _scene(False)
    plain = Scenario(**{f: getattr(scene, f) for f in ("name", "timestamps_ns", "object_ids", "object_class", "size_m")},
                     position_m=scene.position_m, yaw_rad=scene.yaw_rad, velocity_mps=scene.velocity_mps, valid=scene.valid,
                     iv_ids=scene.iv_ids)  # fmt: skip
    with pytest.raises(ValueError, match=r"'test:views' records no such views .*opv2v:"):
        DatasetViewDetector(plain, 0, 50.0)
    with pytest.raises(ValueError, match=r"object 1 .* no recorded view .*\[0, 3\]"):
        DatasetViewDetector(scene, 1, 50.0)


def test_the_stack_perceives_each_recorded_frame_once_at_its_timestamp() -> None:
    scene = _scene(True)
    config = AgentConfig(
        run_id="t", vehicle_id="iv_0", object_id=0, scenario_path="-", router_endpoint="-", peers=(),
        perception=PerceptionConfig(detector=DetectorKind.DATASET, frame_rate_hz=20.0),
        tracker=TrackerConfig(kind=TrackerKind.GT_ID),
    )  # fmt: skip
    stack = VehicleStack(config, scene)
    outputs = [stack.step(PHASE_NS + k * DT_NS // 2) for k in range(8)]
    assert [o.frame_gps_ns for o in outputs] == [int(scene.timestamps_ns[k // 2]) if k % 2 == 0 else None for k in range(8)]
    assert stack.detections_seen == 2  # target 1 at frames 0 and 2
    assert stack.tracks.track_id.tolist() == [1]
    assert stack.tracking_summary()["detector"] == "dataset"
