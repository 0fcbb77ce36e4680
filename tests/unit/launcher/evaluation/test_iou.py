"""Hand-computed cases for launcher.evaluation.iou.rotated_bev_iou."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from launcher.evaluation.iou import rotated_bev_iou

HALF_PI = 0.5 * math.pi
QUARTER_PI = 0.25 * math.pi

# Unit square vs the same square turned 45 degrees: both have apothem 0.5, so the overlap is a
# regular octagon with apothem 0.5, area 8 * 0.5^2 * tan(pi/8) = 2 (sqrt2 - 1) ~ 0.828427
# (equivalently 1 minus four corner triangles of height sqrt2/2 - 1/2). Union = 2 - overlap,
# so IoU = 2 (sqrt2 - 1) / (4 - 2 sqrt2) = 1 / sqrt2.
OCTAGON_IOU = 1.0 / math.sqrt(2.0)


@pytest.mark.parametrize(
    ("box_a", "box_b", "expected_iou"),
    [
        ([0.0, 0.0, 4.0, 2.0, 0.3], [0.0, 0.0, 4.0, 2.0, 0.3], 1.0),
        ([0.0, 0.0, 1.0, 1.0, 0.0], [5.0, 0.0, 1.0, 1.0, 0.0], 0.0),
        # Centres 1.2 m apart are within the half-diagonal sum (1.414 m), so shapely runs and
        # must find an empty intersection.
        ([0.0, 0.0, 1.0, 1.0, 0.0], [1.2, 0.0, 1.0, 1.0, 0.0], 0.0),
        # Overlap 0.5 x 1 = 0.5, union 1 + 1 - 0.5 = 1.5.
        ([0.0, 0.0, 1.0, 1.0, 0.0], [0.5, 0.0, 1.0, 1.0, 0.0], 1.0 / 3.0),
        # Same, far from the origin as in a map frame.
        ([5.0e5, 4.0e6, 1.0, 1.0, 0.0], [5.0e5 + 0.5, 4.0e6, 1.0, 1.0, 0.0], 1.0 / 3.0),
        ([0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 2.0, 2.0, HALF_PI], 1.0),
        # 4 x 2 against itself turned 90 degrees: overlap 2 x 2 = 4, union 8 + 8 - 4 = 12.
        ([0.0, 0.0, 4.0, 2.0, 0.0], [0.0, 0.0, 4.0, 2.0, HALF_PI], 1.0 / 3.0),
        ([0.0, 0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0, QUARTER_PI], OCTAGON_IOU),
        # Yaw is only defined up to a half turn for a box.
        ([1.0, 2.0, 4.0, 2.0, 0.2], [1.0, 2.0, 4.0, 2.0, 0.2 + math.pi], 1.0),
        ([1.0, 2.0, 4.0, 2.0, 0.2], [1.0, 2.0, 4.0, 2.0, 0.2 - 2.0 * math.pi], 1.0),
        # A 1x1 box (half-diagonal 0.71 m) 0.2 m off centre lies inside a 2x2 one: IoU = 1 / 4.
        ([0.0, 0.0, 2.0, 2.0, 0.0], [0.1, -0.2, 1.0, 1.0, 0.7], 0.25),
    ],
    ids=[
        "identical",
        "disjoint-far",
        "disjoint-near-candidate",
        "unit-squares-half-offset",
        "half-offset-map-frame",
        "square-rotated-90",
        "4x2-rotated-90",
        "square-rotated-45",
        "yaw-plus-pi",
        "yaw-minus-2pi",
        "contained",
    ],
)
def test_pair_iou(box_a: list[float], box_b: list[float], expected_iou: float) -> None:
    iou = rotated_bev_iou(np.array([box_a]), np.array([box_b]))
    assert iou.shape == (1, 1)
    assert iou[0, 0] == pytest.approx(expected_iou, abs=1e-9)


def test_matrix_layout() -> None:
    boxes_a = np.array([[0.0, 0.0, 1.0, 1.0, 0.0], [10.0, 0.0, 4.0, 2.0, 0.0]])
    boxes_b = np.array([[10.0, 0.0, 4.0, 2.0, HALF_PI], [0.5, 0.0, 1.0, 1.0, 0.0], [50.0, 50.0, 1.0, 1.0, 0.0]])
    expected = np.array([[0.0, 1.0 / 3.0, 0.0], [1.0 / 3.0, 0.0, 0.0]])
    np.testing.assert_allclose(rotated_bev_iou(boxes_a, boxes_b), expected, atol=1e-9)


def _random_boxes(rng: np.random.Generator, n: int, span_m: float) -> np.ndarray:
    return np.column_stack(
        [
            rng.uniform(0.0, span_m, n),
            rng.uniform(0.0, span_m, n),
            rng.uniform(0.5, 6.0, n),
            rng.uniform(0.5, 3.0, n),
            rng.uniform(-math.pi, math.pi, n),
        ]
    )


def test_symmetry() -> None:
    rng = np.random.default_rng(0)
    boxes_a = _random_boxes(rng, 30, 10.0)
    boxes_b = _random_boxes(rng, 20, 10.0)
    iou_ab = rotated_bev_iou(boxes_a, boxes_b)
    np.testing.assert_allclose(iou_ab, rotated_bev_iou(boxes_b, boxes_a).T, atol=1e-12)
    assert np.count_nonzero(iou_ab) > 0  # the case is not vacuous


def _brute_force_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """Every pair through shapely with no candidate filter, as a reference."""

    def polygon(box: np.ndarray) -> shapely.Polygon:
        x, y, length, width, yaw = box
        rect = shapely.box(-length / 2, -width / 2, length / 2, width / 2)
        c, s = math.cos(yaw), math.sin(yaw)
        return shapely.affinity.affine_transform(rect, [c, -s, s, c, x, y])

    polys_a = [polygon(b) for b in boxes_a]
    polys_b = [polygon(b) for b in boxes_b]
    out = np.zeros((len(polys_a), len(polys_b)))
    for i, pa in enumerate(polys_a):
        for j, pb in enumerate(polys_b):
            inter = pa.intersection(pb).area
            out[i, j] = inter / (pa.area + pb.area - inter)
    return out


def test_candidate_filter_matches_brute_force() -> None:
    rng = np.random.default_rng(1)
    boxes_a = _random_boxes(rng, 40, 25.0)
    boxes_b = _random_boxes(rng, 40, 25.0)
    np.testing.assert_allclose(rotated_bev_iou(boxes_a, boxes_b), _brute_force_iou(boxes_a, boxes_b), atol=1e-9)


@pytest.mark.parametrize(
    ("n_a", "n_b"),
    [(0, 3), (2, 0), (0, 0)],
    ids=["empty-a", "empty-b", "both-empty"],
)
def test_empty_inputs(n_a: int, n_b: int) -> None:
    box = [0.0, 0.0, 1.0, 1.0, 0.0]
    boxes_a = np.array([box] * n_a).reshape(n_a, 5)
    boxes_b = np.array([box] * n_b).reshape(n_b, 5)
    iou = rotated_bev_iou(boxes_a, boxes_b)
    assert iou.shape == (n_a, n_b)
    assert iou.dtype == np.float64


@pytest.mark.parametrize(
    ("boxes_a", "message"),
    [
        (np.zeros((2, 4)), "boxes_a must have shape"),
        (np.zeros(5), "boxes_a must have shape"),
        (np.array([[0.0, 0.0, 0.0, 1.0, 0.0]]), "non-positive"),
        (np.array([[0.0, math.nan, 1.0, 1.0, 0.0]]), "non-finite"),
    ],
    ids=["four-columns", "one-dimensional", "zero-length", "nan"],
)
def test_invalid_boxes(boxes_a: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        rotated_bev_iou(boxes_a, np.array([[0.0, 0.0, 1.0, 1.0, 0.0]]))
