"""CLEAR MOT on hand-built sequences with known MOTA, ID switches, FN and FP."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from vehicle_agent.perception import tracking_metrics
from vehicle_agent.perception.tracking_metrics import ClearMotAccumulator, TrackingEvaluator
from vehicle_agent.scenario.model import Scenario

# A frame: ({gt id: (x, y)}, {track id: (x, y)})
Frame = tuple[dict[int, tuple[float, float]], dict[int, tuple[float, float]]]


def _score(frames: list[Frame], threshold_m: float = 2.0) -> ClearMotAccumulator:
    accumulator = ClearMotAccumulator(threshold_m)
    for gt, tracks in frames:
        accumulator.update(
            np.array(list(gt), dtype=np.int64),
            np.array(list(gt.values()), dtype=np.float64).reshape(-1, 2),
            np.array(list(tracks), dtype=np.int64),
            np.array(list(tracks.values()), dtype=np.float64).reshape(-1, 2),
        )
    return accumulator


A, B = (0.0, 0.0), (10.0, 0.0)

CASES: list[tuple[list[Frame], dict[str, Any]]] = [
    # Every object tracked by one track throughout.
    ([({1: A, 2: B}, {10: A, 20: B})] * 3, {"gt_count": 6, "false_negatives": 0, "false_positives": 0, "id_switches": 0, "mota": 1.0}),
    # The two tracks swap objects in the last frame: two switches.
    (
        [({1: A, 2: B}, {10: A, 20: B})] * 2 + [({1: A, 2: B}, {10: B, 20: A})],
        {"gt_count": 6, "false_negatives": 0, "false_positives": 0, "id_switches": 2, "mota": 1 - 2 / 6},
    ),
    # A track 3 m off is no match (FN + FP), then it converges.
    (
        [({1: A}, {10: (3.0, 0.0)}), ({1: A}, {10: (0.5, 0.0)})],
        {"gt_count": 2, "false_negatives": 1, "false_positives": 1, "id_switches": 0, "mota": 0.0},
    ),
    # Lost for a frame and re-acquired by a new track: one switch.
    (
        [({1: A}, {10: A}), ({1: A}, {}), ({1: A}, {11: A})],
        {"gt_count": 3, "false_negatives": 1, "false_positives": 0, "id_switches": 1, "mota": 1 / 3},
    ),
    # Lost for a frame and re-acquired by the same track: no switch.
    (
        [({1: A}, {10: A}), ({1: A}, {}), ({1: A}, {10: A})],
        {"gt_count": 3, "false_negatives": 1, "false_positives": 0, "id_switches": 0, "mota": 2 / 3},
    ),
    # The previous correspondence is kept while within the threshold, though another track is nearer.
    (
        [({1: A}, {10: (0.5, 0.0)}), ({1: A}, {10: (1.5, 0.0), 11: (0.1, 0.0)})],
        {"gt_count": 2, "false_negatives": 0, "false_positives": 1, "id_switches": 0, "mota": 0.5},
    ),
    # Global matching: nearest-first would pair (1, 10) and leave object 2 and track 11 unmatched.
    (
        [({1: A, 2: (2.5, 0.0)}, {10: (1.0, 0.0), 11: (-1.5, 0.0)})],
        {"gt_count": 2, "false_negatives": 0, "false_positives": 0, "id_switches": 0, "mota": 1.0},
    ),
    # Clutter can make MOTA negative.
    (
        [({1: A}, {10: A, 11: (20.0, 0.0), 12: (-20.0, 0.0)})],
        {"gt_count": 1, "false_negatives": 0, "false_positives": 2, "id_switches": 0, "mota": -1.0},
    ),
    # A switch back to the first track after an excursion counts again.
    (
        [({1: A}, {10: A}), ({1: A}, {11: A}), ({1: A}, {10: A})],
        {"gt_count": 3, "false_negatives": 0, "false_positives": 0, "id_switches": 2, "mota": 1 / 3},
    ),
]


@pytest.mark.parametrize(
    ("frames", "expected"),
    CASES,
    ids=[
        "perfect",
        "swap",
        "beyond-threshold",
        "reacquired-new-id",
        "reacquired-same-id",
        "keeps-correspondence",
        "global-matching",
        "negative",
        "switch-back",
    ],
)
def test_clear_mot_counts(frames: list[Frame], expected: dict[str, Any]) -> None:
    summary = _score(frames).summary()
    for key, value in expected.items():
        assert summary[key] == pytest.approx(value), key
    assert summary["frames"] == len(frames)


def test_motp_is_the_mean_match_distance() -> None:
    summary = _score([({1: A, 2: B}, {10: (0.5, 0.0), 20: (10.0, 1.5)})]).summary()
    assert summary["matches"] == 2 and summary["motp_m"] == pytest.approx(1.0)


def test_no_ground_truth_gives_no_mota() -> None:
    summary = _score([({}, {}), ({}, {10: A})]).summary()
    assert summary["mota"] is None and summary["motp_m"] is None and summary["false_positives"] == 1


def test_threshold_is_configurable_and_validated() -> None:
    assert _score([({1: A}, {10: (3.0, 0.0)})], threshold_m=3.5).summary()["matches"] == 1
    with pytest.raises(ValueError, match="match_threshold_m"):
        ClearMotAccumulator(0.0)


def _scene() -> Scenario:
    """Ego IV 0 at the origin, IV 1 at 5 m, target 2 at 20 m, target 3 at 80 m, target 4 invalid."""
    xy = np.array([[0.0, 0.0], [5.0, 0.0], [20.0, 0.0], [80.0, 0.0], [10.0, 0.0]])
    t, n = 2, xy.shape[0]
    position = np.zeros((t, n, 3))
    position[:, :, :2] = xy
    valid = np.ones((t, n), dtype=bool)
    valid[:, 4] = False
    return Scenario(
        name="test:mot",
        timestamps_ns=np.array([0, 100_000_000], dtype=np.int64),
        object_ids=np.arange(n, dtype=np.int64),
        object_class=np.zeros(n, dtype=np.int64),
        size_m=np.tile([4.5, 1.9, 1.5], (n, 1)),
        position_m=position,
        yaw_rad=np.zeros((t, n)),
        velocity_mps=np.zeros((t, n, 2)),
        valid=valid,
        iv_ids=(0, 1),
    )


def test_evaluator_scores_the_targets_and_tracks_in_range() -> None:
    scene = _scene()
    evaluator = TrackingEvaluator(scene, ego_object_id=0, range_m=50.0)
    # Tracks on target 2, on the far target 3 (outside the range: neither FP nor match) and on IV 1.
    counts = evaluator.update(scene.state_at(0), np.array([7, 8, 9]), np.array([[20.2, 0.0], [80.0, 0.0], [5.0, 0.0]]))
    assert (counts.gt, counts.matches, counts.false_negatives, counts.false_positives) == (1, 1, 0, 1)
    counts = evaluator.update(scene.state_at(100_000_000), np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
    assert (counts.gt, counts.false_negatives) == (1, 1)
    assert evaluator.summary()["mota"] == pytest.approx(1 - 2 / 2)


def test_row_helpers_equal_the_numpy_set_operations() -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        haystack = np.unique(rng.integers(0, 40, int(rng.integers(0, 15))))
        needles = rng.integers(0, 40, int(rng.integers(0, 15)))
        np.testing.assert_array_equal(tracking_metrics._index_in_sorted(haystack, needles), tracking_metrics._index_in(haystack, needles))
        n = int(rng.integers(0, 20))
        rows = rng.permutation(n)[: int(rng.integers(0, n + 1))]
        np.testing.assert_array_equal(tracking_metrics._rows_not_in(n, rows), np.setdiff1d(np.arange(n), rows))
