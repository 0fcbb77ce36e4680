"""Per-IV occlusion summary: how much of each IV's in-range ground truth its sensor cannot see."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle_agent.perception.occlusion_summary import iv_occlusion
from vehicle_agent.scenario.model import Scenario


def test_iv_occlusion_counts_targets_hidden_behind_a_truck() -> None:
    # IV at the origin; a truck 10 m ahead hides a car 20 m ahead; a pedestrian off to the side is visible.
    ids = np.array([0, 1, 2, 3], dtype=np.int64)
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [0.0, 15.0]])
    position = np.broadcast_to(np.column_stack([xy, np.ones(4)]), (2, 4, 3)).copy()
    scene = Scenario(
        name="test:occ",
        timestamps_ns=np.array([0, 100_000_000], dtype=np.int64),
        object_ids=ids,
        object_class=np.array([0, 2, 0, 5], dtype=np.int64),
        size_m=np.array([[4.5, 1.9, 1.5], [8.0, 2.5, 3.3], [4.5, 1.9, 1.5], [0.6, 0.6, 1.7]]),
        position_m=position,
        yaw_rad=np.zeros((2, 4)),
        velocity_mps=np.zeros((2, 4, 2)),
        valid=np.ones((2, 4), dtype=bool),
        iv_ids=(0,),
    )
    (summary,) = iv_occlusion(scene, perception_range_m=50.0, n_rays=16, occlusion_threshold=0.75)
    assert (summary.object_id, summary.n_frames, summary.n_in_range, summary.n_occluded) == (0, 2, 6, 2)
    assert summary.occluded_fraction == pytest.approx(1 / 3)
