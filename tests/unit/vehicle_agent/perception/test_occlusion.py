"""Ray-casting occlusion (paper Algorithm 3) on hand-built geometries."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from vehicle_agent.perception.occlusion import angular_spans, box_corners_xy, occlusion_scores

EGO = np.zeros(2)


def scores(boxes: list[tuple[float, float, float, float, float, float]], n_rays: int = 16) -> np.ndarray:
    """boxes: (x, y, length, width, height, yaw)."""
    b = np.asarray(boxes, dtype=np.float64)
    return occlusion_scores(EGO, b[:, :2], b[:, 2:4], b[:, 4], b[:, 5], n_rays=n_rays)


def test_single_box_is_not_occluded() -> None:
    assert scores([(20.0, 0.0, 4.5, 1.9, 1.5, 0.0)])[0] == 0.0


def test_tall_truck_in_line_occludes_car_fully() -> None:
    result = scores([(20.0, 0.0, 4.5, 1.9, 1.5, 0.0), (10.0, 0.0, 8.0, 3.0, 3.3, 0.0)])
    assert result[0] == 1.0
    assert result[1] == 0.0  # the nearer truck is not occluded by the car behind it


def test_half_covered_span_gives_half_score() -> None:
    # Target 2x2 at x=20 spans angles +-atan(1/19); the occluder covers only rays with angle > 0
    # (it spans y in [0, 5] at x in [9, 11]). Midpoint rays are symmetric: 8 of 16 are blocked.
    result = scores([(20.0, 0.0, 2.0, 2.0, 1.5, 0.0), (10.0, 2.5, 2.0, 5.0, 3.0, 0.0)])
    assert result[0] == pytest.approx(0.5)


def test_partial_fraction_matches_angular_geometry() -> None:
    # Occluder edge at y = 0.5 between x = 8 and 12: rays with angle above atan(0.5 / 12)
    # are blocked (up to the target's upper edge).
    result = scores([(20.0, 0.0, 4.0, 2.0, 1.5, 0.0), (10.0, 1.0, 4.0, 1.0, 3.2, 0.0)], n_rays=1000)
    theta_max = np.arctan2(1.0, 18.0)
    theta_block = np.arctan2(0.5, 12.0)
    expected = (theta_max - theta_block) / (2 * theta_max)
    assert result[0] == pytest.approx(expected, abs=2e-3)


@pytest.mark.parametrize(
    ("occluder_height_m", "occluded"),
    [(0.5, False), (0.75, True), (0.8, True)],
    ids=["too-low", "exactly-h_m-times-d_o-over-d_m", "tall-enough"],
)
def test_height_rule(occluder_height_m: float, occluded: bool) -> None:
    # Target 1.5 m tall at 20 m, occluder at 10 m: needs h_o >= 1.5 * 10 / 20 = 0.75 m.
    result = scores([(20.0, 0.0, 1.0, 1.0, 1.5, 0.0), (10.0, 0.0, 1.0, 4.0, occluder_height_m, 0.0)])
    assert result[0] == (1.0 if occluded else 0.0)


@pytest.mark.parametrize(
    ("pedestrian_distance_m", "occluded"),
    [(11.0, False), (20.0, True)],
    ids=["pedestrian-just-behind-car-is-visible", "pedestrian-far-behind-car-is-hidden"],
)
def test_car_hides_pedestrian_only_when_far_enough_behind(pedestrian_distance_m: float, occluded: bool) -> None:
    # 1.5 m car at 10 m; 1.75 m pedestrian: hidden iff 1.5 >= 1.75 * 10 / d_m, i.e. d_m >= 11.67 m.
    result = scores([(pedestrian_distance_m, 0.0, 0.6, 0.6, 1.75, 0.0), (10.0, 0.0, 4.5, 1.9, 1.5, np.pi / 2)])
    assert result[0] == (1.0 if occluded else 0.0)


def test_span_across_minus_pi_wraps() -> None:
    # Directly behind the ego the corner angles straddle +-pi; the span must stay narrow.
    left, right = angular_spans(EGO, np.array([[-20.0, 0.0]]), np.array([[4.0, 2.0]]), np.array([0.0]))
    assert right[0] - left[0] == pytest.approx(2 * np.arctan2(1.0, 18.0))
    result = scores([(-20.0, 0.0, 4.0, 2.0, 1.5, 0.0), (-10.0, 0.0, 8.0, 3.0, 3.3, 0.0)])
    assert result[0] == 1.0


def test_rotated_occluder_blocks_through_its_diagonal() -> None:
    # A 45-degree-rotated 4x4 box at 10 m presents its 5.66 m diagonal across the line of sight.
    result = scores([(20.0, 0.0, 4.5, 1.9, 1.5, 0.0), (10.0, 0.0, 4.0, 4.0, 3.0, np.pi / 4)])
    assert result[0] == 1.0


def test_side_box_does_not_occlude() -> None:
    result = scores([(20.0, 0.0, 4.5, 1.9, 1.5, 0.0), (10.0, 8.0, 8.0, 3.0, 3.3, 0.0)])
    assert result[0] == 0.0


def test_empty_and_invalid_inputs() -> None:
    assert occlusion_scores(EGO, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0)).shape == (0,)
    with pytest.raises(ValueError, match="n_rays"):
        scores([(20.0, 0.0, 4.5, 1.9, 1.5, 0.0)], n_rays=0)


def _reference_scores(boxes: np.ndarray, n_rays: int) -> np.ndarray:
    """Algorithm 3 written literally, one ray and one occluder at a time, with shapely geometry."""
    corners = box_corners_xy(boxes[:, :2], boxes[:, 2:4], boxes[:, 5])
    polygons = [shapely.Polygon(c) for c in corners]
    distance = np.linalg.norm(boxes[:, :2], axis=1)
    left, right = angular_spans(EGO, boxes[:, :2], boxes[:, 2:4], boxes[:, 5])
    result = np.zeros(len(boxes))
    for m in range(len(boxes)):
        count = 0
        for n in range(n_rays):
            theta = left[m] + (n + 0.5) / n_rays * (right[m] - left[m])
            ray = shapely.LineString([(0.0, 0.0), (1e4 * np.cos(theta), 1e4 * np.sin(theta))])
            for o in range(len(boxes)):
                if o == m or not ray.intersects(polygons[o]):
                    continue
                if distance[o] < distance[m] and boxes[o, 4] >= boxes[m, 4] * distance[o] / distance[m]:
                    count += 1
                    break
        result[m] = count / n_rays
    return result


@pytest.mark.parametrize("seed", [0, 1, 2], ids=["seed0", "seed1", "seed2"])
def test_vectorized_matches_literal_algorithm(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 25
    centers = rng.uniform(-40.0, 40.0, size=(n, 2))
    centers = centers[np.linalg.norm(centers, axis=1) > 4.0]  # keep the ego outside every box
    k = len(centers)
    boxes = np.column_stack(
        [centers, rng.uniform(0.6, 8.0, k), rng.uniform(0.6, 2.6, k), rng.uniform(1.0, 3.5, k), rng.uniform(-np.pi, np.pi, k)]
    )
    np.testing.assert_allclose(scores(boxes.tolist(), n_rays=12), _reference_scores(boxes, 12))
