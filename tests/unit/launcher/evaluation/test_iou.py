"""Hand-computed cases for launcher.evaluation.iou.rotated_bev_iou, and shapely as the independent
reference on random box sets."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from launcher.evaluation.iou import rotated_bev_iou

HALF_PI = 0.5 * math.pi
QUARTER_PI = 0.25 * math.pi

# Unit square vs the same square turned 45 degrees: both have apothem 0.5, so the overlap is a
# regular octagon with apothem 0.5, area 8 * 0.5^2 * tan(pi/8) = 2 (sqrt2 - 1) ~ 0.828427
# (equivalently 1 minus four corner triangles of height sqrt2/2 - 1/2). Union = 2 - overlap,
# so IoU = 2 (sqrt2 - 1) / (4 - 2 sqrt2) = 1 / sqrt2.
OCTAGON_IOU = 1.0 / math.sqrt(2.0)


def _beside(box: list[float], along_m: float, across_m: float, **changes: float) -> list[float]:
    """`box` moved by (along_m, across_m) in its own frame, with fields replaced by `changes`."""
    x, y, length, width, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    moved = {"x": x + c * along_m - s * across_m, "y": y + s * along_m + c * across_m, "length": length, "width": width, "yaw": yaw}
    moved.update(changes)
    return [moved["x"], moved["y"], moved["length"], moved["width"], moved["yaw"]]


ROTATED_4X2 = [1.0, -2.0, 4.0, 2.0, 0.9]


@pytest.mark.parametrize(
    ("box_a", "box_b", "expected_iou"),
    [
        ([0.0, 0.0, 4.0, 2.0, 0.3], [0.0, 0.0, 4.0, 2.0, 0.3], 1.0),
        ([0.0, 0.0, 1.0, 1.0, 0.0], [5.0, 0.0, 1.0, 1.0, 0.0], 0.0),
        # Centres 1.2 m apart are within the half-diagonal sum (1.414 m), so the overlap is
        # computed and must come out empty.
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
        ([5.0e5, 4.0e6, 0.1, 0.1, -2.0], [5.0e5, 4.0e6, 0.1, 0.1, -2.0], 1.0),
        ([3.0, -2.0, 20.0, 19.0, -1.5 * math.pi], [3.0, -2.0, 20.0, 19.0, -1.5 * math.pi], 1.0),
        # A 0.1 x 0.3 box well inside a 20 x 20 one: IoU = 0.03 / 400.
        ([0.0, 0.0, 20.0, 20.0, 0.4], [2.0, -3.0, 0.1, 0.3, -1.1], 0.03 / 400.0),
        # A 2 x 2 box flush with the right end of a 4 x 2 one (three collinear edges): 4 / 8.
        ([0.0, 0.0, 4.0, 2.0, 0.0], [1.0, 0.0, 2.0, 2.0, 0.0], 0.5),
        (ROTATED_4X2, _beside(ROTATED_4X2, 1.0, 0.0, length=2.0), 0.5),
        # Shifted 1 m across (parallel edges): overlap 4 x 1 = 4, union 12.
        (ROTATED_4X2, _beside(ROTATED_4X2, 0.0, 1.0), 1.0 / 3.0),
        # Touching along an edge or at a corner: zero overlap.
        ([0.0, 0.0, 4.0, 2.0, 0.0], [0.0, 2.0, 4.0, 2.0, 0.0], 0.0),
        ([5.0e5, 4.0e6, 4.0, 2.0, 0.0], [5.0e5 + 4.0, 4.0e6, 4.0, 2.0, 0.0], 0.0),
        ([0.0, 0.0, 1.0, 1.0, 0.0], [1.0, 1.0, 1.0, 1.0, 0.0], 0.0),
        (ROTATED_4X2, _beside(ROTATED_4X2, 0.0, 2.0), 0.0),
        (ROTATED_4X2, _beside(ROTATED_4X2, 2.05, -1.05, length=0.1, width=0.1), 0.0),
        # A diamond whose left corner touches the unit square's right edge.
        ([0.0, 0.0, 1.0, 1.0, 0.0], [0.5 + 0.5 * math.sqrt(2.0), 0.0, 1.0, 1.0, QUARTER_PI], 0.0),
        # Turned a quarter either way with length and width swapped: the same box.
        ([1.0, 2.0, 4.0, 2.0, 0.3], [1.0, 2.0, 2.0, 4.0, 0.3 + HALF_PI], 1.0),
        ([0.0, 0.0, 4.5, 1.8, 0.0], [0.0, 0.0, 1.8, 4.5, -HALF_PI], 1.0),
        ([5.0e5, 4.0e6, 4.5, 1.8, -2.0], [5.0e5, 4.0e6, 1.8, 4.5, -2.0 - 3.0 * HALF_PI], 1.0),
        # The octagon case is scale invariant and the same for any odd multiple of pi/4.
        ([5.0e5, 4.0e6, 2.0, 2.0, 0.0], [5.0e5, 4.0e6, 2.0, 2.0, -QUARTER_PI], OCTAGON_IOU),
        ([0.0, 0.0, 20.0, 20.0, 0.0], [0.0, 0.0, 20.0, 20.0, 3.0 * QUARTER_PI], OCTAGON_IOU),
        ([0.0, 0.0, 0.1, 0.1, HALF_PI], [0.0, 0.0, 0.1, 0.1, -5.0 * QUARTER_PI], OCTAGON_IOU),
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
        "identical-tiny-map-frame",
        "identical-large-negative-yaw",
        "tiny-inside-large",
        "contained-flush-with-an-end",
        "contained-flush-rotated",
        "parallel-offset-across",
        "touching-length-edges",
        "touching-width-edges-map-frame",
        "touching-corners",
        "touching-rotated-edges",
        "touching-rotated-corners-tiny",
        "touching-diamond-corner",
        "swapped-extents-rotated-90",
        "swapped-extents-rotated-minus-90",
        "swapped-extents-rotated-270-map-frame",
        "square-rotated-minus-45-map-frame",
        "square-rotated-135-large",
        "square-rotated-45-tiny",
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


@pytest.mark.parametrize(
    ("box_a", "box_b"),
    [
        ([0.0, 0.0, 4.0, 2.0, 0.0], [0.0, 2.0, 4.0, 2.0, 0.0]),
        ([5.0e5, 4.0e6, 4.0, 2.0, 0.0], [5.0e5 - 4.0, 4.0e6, 4.0, 2.0, 0.0]),
        ([0.0, 0.0, 1.0, 1.0, 0.0], [1.0, -1.0, 1.0, 1.0, 0.0]),
    ],
    ids=["edge", "edge-map-frame", "corner"],
)
def test_touching_boxes_overlap_exactly_zero(box_a: list[float], box_b: list[float]) -> None:
    """Not a round-off residual of cancelling edges: matching can rely on 0 meaning disjoint."""
    assert rotated_bev_iou(np.array([box_a]), np.array([box_b]))[0, 0] == 0.0


def test_candidate_filter_matches_brute_force() -> None:
    rng = np.random.default_rng(1)
    boxes_a = _random_boxes(rng, 40, 25.0)
    boxes_b = _random_boxes(rng, 40, 25.0)
    np.testing.assert_allclose(rotated_bev_iou(boxes_a, boxes_b), _brute_force_iou(boxes_a, boxes_b), atol=1e-9)


# Centres within a few metres and extents of 0.1-20 m, so most pairs overlap, often with one box
# inside the other; yaws anywhere, and exact multiples of pi/2 for parallel and collinear edges.
_BOX = st.tuples(
    st.floats(-4.0, 4.0),
    st.floats(-4.0, 4.0),
    st.floats(0.1, 20.0),
    st.floats(0.1, 20.0),
    st.one_of(st.floats(-2.0 * math.pi, 2.0 * math.pi), st.sampled_from([k * HALF_PI for k in range(-4, 5)])),
)


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(
    boxes_a=st.lists(_BOX, min_size=1, max_size=8),
    boxes_b=st.lists(_BOX, min_size=1, max_size=8),
    shared=st.integers(0, 8),
    offset_xy_m=st.sampled_from([(0.0, 0.0), (1.0e6, 1.0e6), (5.2e5, 4.18e6), (-7.3e5, 1.1e6)]),
)
def test_matches_shapely_on_random_box_sets(
    boxes_a: list[tuple[float, ...]], boxes_b: list[tuple[float, ...]], shared: int, offset_xy_m: tuple[float, float]
) -> None:
    # The first `shared` boxes of a also appear in b: identical pairs and all-collinear edges.
    boxes_b = boxes_a[:shared] + boxes_b
    offset = np.array([*offset_xy_m, 0.0, 0.0, 0.0])
    map_a = np.array(boxes_a) + offset
    map_b = np.array(boxes_b) + offset
    # Shapely gets the same boxes back near the origin (taking the offset off a map coordinate is
    # exact), where its coordinates are small enough for 1e-9 on 0.1 m boxes.
    expected = _brute_force_iou(map_a - offset, map_b - offset)
    iou = rotated_bev_iou(map_a, map_b)
    np.testing.assert_allclose(iou, expected, rtol=0.0, atol=1e-9)
    np.testing.assert_array_equal(rotated_bev_iou(map_b, map_a), iou.T)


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
