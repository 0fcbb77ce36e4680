"""Rotated bird's-eye-view IoU between two sets of boxes (paper section 4.5, matching step).

A box is one row [x_m, y_m, length_m, width_m, yaw_rad]: centre, extent along the heading,
extent across it, and the heading measured counter-clockwise from the x axis.
"""

from __future__ import annotations

import numpy as np

from vehicle_agent.typing import NDArrayFloat, NDArrayInt

BOX_DIM = 5

# Corner order (front-left, rear-left, rear-right, front-right) runs counter-clockwise, the
# orientation in which the boundary integral below gives a positive area.
_CORNER_SIGN_LENGTH = np.array([1.0, -1.0, -1.0, 1.0])
_CORNER_SIGN_WIDTH = np.array([1.0, 1.0, -1.0, -1.0])
_NEXT_CORNER = np.array([1, 2, 3, 0])  # edge i runs from corner i to corner _NEXT_CORNER[i]


def validate_boxes(boxes: NDArrayFloat, name: str) -> NDArrayFloat:
    """Return `boxes` as a float64 (N, 5) array, raising ValueError if it is not one."""
    array = np.asarray(boxes, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != BOX_DIM:
        raise ValueError(f"{name} must have shape (N, {BOX_DIM}) as [x, y, length, width, yaw]; got shape {array.shape}.")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} of shape {array.shape} contains non-finite values.")
    if np.any(array[:, 2:4] <= 0.0):
        raise ValueError(f"{name} of shape {array.shape} has a non-positive length or width; boxes must have positive area.")
    return array


def _corner_offsets_m(boxes: NDArrayFloat) -> NDArrayFloat:
    """Corners relative to each box centre, shape (N, 4, 2)."""
    half_length_m = 0.5 * boxes[:, 2:3]  # (N, 1)
    half_width_m = 0.5 * boxes[:, 3:4]
    along_m = half_length_m * _CORNER_SIGN_LENGTH  # (N, 4)
    across_m = half_width_m * _CORNER_SIGN_WIDTH
    cos_yaw = np.cos(boxes[:, 4:5])
    sin_yaw = np.sin(boxes[:, 4:5])
    dx_m = cos_yaw * along_m - sin_yaw * across_m
    dy_m = sin_yaw * along_m + cos_yaw * across_m
    return np.stack([dx_m, dy_m], axis=-1)


def rotated_bev_iou(boxes_a: NDArrayFloat, boxes_b: NDArrayFloat) -> NDArrayFloat:
    """IoU of every box in `boxes_a` with every box in `boxes_b`, in the ground plane.

    Args:
        boxes_a: (N, 5) rows [x_m, y_m, length_m, width_m, yaw_rad].
        boxes_b: (M, 5) rows in the same frame and layout.

    Returns:
        (N, M) float64 IoU in [0, 1]; row i, column j is IoU(boxes_a[i], boxes_b[j]).
        Empty inputs give an (N, M) array of zeros (possibly with a zero dimension).

    Raises:
        ValueError: an input is not (K, 5), is non-finite, or has a non-positive length/width.
    """
    boxes_a = validate_boxes(boxes_a, "boxes_a")
    boxes_b = validate_boxes(boxes_b, "boxes_b")
    iou = np.zeros((boxes_a.shape[0], boxes_b.shape[0]), dtype=np.float64)
    if iou.size == 0:
        return iou

    # Two boxes can only overlap if their circumscribed circles do; everything else stays 0
    # without any clipping, which keeps large, spread-out sets cheap.
    half_diag_a_m = 0.5 * np.hypot(boxes_a[:, 2], boxes_a[:, 3])
    half_diag_b_m = 0.5 * np.hypot(boxes_b[:, 2], boxes_b[:, 3])
    centre_delta_m = boxes_b[None, :, :2] - boxes_a[:, None, :2]  # (N, M, 2)
    centre_dist_sq_m2 = np.einsum("nmk,nmk->nm", centre_delta_m, centre_delta_m)
    reach_m = half_diag_a_m[:, None] + half_diag_b_m[None, :]
    idx_a, idx_b = np.nonzero(centre_dist_sq_m2 <= reach_m * reach_m)
    if idx_a.size == 0:
        return iou
    iou[idx_a, idx_b] = _pair_iou(boxes_a[idx_a], boxes_b[idx_b], centre_delta_m[idx_a, idx_b])
    return iou


def paired_bev_iou(boxes_a: NDArrayFloat, boxes_b: NDArrayFloat, index_a: NDArrayInt, index_b: NDArrayInt) -> NDArrayFloat:
    """IoU of the pairs (boxes_a[index_a[k]], boxes_b[index_b[k]]), in the ground plane: bit for
    bit the entries rotated_bev_iou gives them, without the matrix of every pair (the evaluation
    scores many records' candidate pairs in one call, each record's boxes paired among themselves).

    Args:
        boxes_a: (N, 5) rows [x_m, y_m, length_m, width_m, yaw_rad]; boxes_b: (M, 5) likewise.
        index_a, index_b: (K,) int row indices into them.

    Returns:
        (K,) float64 IoU in [0, 1].

    Raises:
        ValueError: a box input is not (N, 5), is non-finite, or has a non-positive length/width;
            the indices are not two (K,) integer arrays of rows of their boxes.
    """
    boxes_a = validate_boxes(boxes_a, "boxes_a")
    boxes_b = validate_boxes(boxes_b, "boxes_b")
    for name, index, n_rows in (("index_a", index_a, boxes_a.shape[0]), ("index_b", index_b, boxes_b.shape[0])):
        index = np.asarray(index)
        if index.ndim != 1 or index.shape != np.shape(index_a) or not np.issubdtype(index.dtype, np.integer):
            raise ValueError(f"{name} must be a (K,) integer array as long as index_a; got shape {index.shape}, dtype {index.dtype}.")
        if index.size and (index.min() < 0 or index.max() >= n_rows):
            raise ValueError(f"{name} must index the {n_rows} rows of its boxes; got values in [{index.min()}, {index.max()}].")
    # The same circle test as rotated_bev_iou, written the same way so that it keeps the same pairs.
    half_diag_a_m = 0.5 * np.hypot(boxes_a[:, 2], boxes_a[:, 3])
    half_diag_b_m = 0.5 * np.hypot(boxes_b[:, 2], boxes_b[:, 3])
    centre_delta_m = boxes_b[index_b, :2] - boxes_a[index_a, :2]  # (K, 2)
    centre_dist_sq_m2 = np.einsum("nk,nk->n", centre_delta_m, centre_delta_m)
    reach_m = half_diag_a_m[index_a] + half_diag_b_m[index_b]
    near = np.flatnonzero(centre_dist_sq_m2 <= reach_m * reach_m)
    iou = np.zeros(centre_dist_sq_m2.shape[0], dtype=np.float64)
    if near.size:
        iou[near] = _pair_iou(boxes_a[index_a[near]], boxes_b[index_b[near]], centre_delta_m[near])
    return iou


def _pair_iou(pair_a: NDArrayFloat, pair_b: NDArrayFloat, delta_m: NDArrayFloat) -> NDArrayFloat:
    """(K,) IoU of the boxes of each row of pair_a and pair_b (K, 5), whose centres are delta_m
    (K, 2) apart (b's centre minus a's)."""
    # Each pair is measured in both boxes' frames, stacked: the frame box becomes the axis-aligned
    # rectangle [-l/2, l/2] x [-w/2, w/2] and the other box is placed by the relative yaw and the
    # centre offset. The offset is a difference of map coordinates (exact for nearby centres), so
    # pairs stay precise even with centres ~1e5-1e6 m. A separating edge of either box then gives
    # exactly 0, and the minimum of the two frames makes the matrix exactly symmetric in a and b.
    n_pairs = pair_a.shape[0]
    frame = np.concatenate([pair_a, pair_b])  # (2K, 5)
    placed = np.concatenate([pair_b, pair_a])
    delta_m = np.concatenate([delta_m, -delta_m])  # (2K, 2): the placed centre from the frame centre
    cos_yaw, sin_yaw = np.cos(frame[:, 4]), np.sin(frame[:, 4])
    local_x_m = cos_yaw * delta_m[:, 0] + sin_yaw * delta_m[:, 1]
    local_y_m = cos_yaw * delta_m[:, 1] - sin_yaw * delta_m[:, 0]
    placed[:, 4] -= frame[:, 4]
    corners_m = _corner_offsets_m(placed) + np.stack([local_x_m, local_y_m], axis=-1)[:, None, :]  # (2K, 4, 2)
    overlap_both_m2 = _overlap_area_m2(corners_m, 0.5 * frame[:, 2:4])
    overlap_m2 = np.minimum(overlap_both_m2[:n_pairs], overlap_both_m2[n_pairs:])

    # Box areas are exact from the extents; only the overlap needs geometry.
    area_a_m2 = pair_a[:, 2] * pair_a[:, 3]
    area_b_m2 = pair_b[:, 2] * pair_b[:, 3]
    union_m2 = area_a_m2 + area_b_m2 - overlap_m2
    # Round-off can push identical boxes a hair past 1.
    return np.clip(overlap_m2 / union_m2, 0.0, 1.0)


def _overlap_area_m2(corners_m: NDArrayFloat, half_extent_m: NDArrayFloat) -> NDArrayFloat:
    """Area of each counter-clockwise quadrilateral (K, 4, 2) inside the rectangle |x| <= l/2,
    |y| <= w/2, with half_extent_m = (l/2, w/2) per row; shape (K,).

    A boundary integral instead of a clipped polygon: by Green's theorem the area is minus the
    loop integral of c dx, with c = clip(y, -w/2, w/2) where |x| <= l/2 and 0 elsewhere (dc/dy is
    the rectangle's indicator). Each edge contributes on its own: restricted to |x| <= l/2 and
    split where y crosses -w/2 and w/2, c is linear between the nodes, so the trapezoid rule is
    exact. There is no vertex list to keep, no special case for identical, nested or collinear
    boxes, and only a guarded division for edges parallel to an axis.
    """
    step_m = corners_m[:, _NEXT_CORNER] - corners_m
    x_m, y_m = corners_m[..., 0], corners_m[..., 1]  # (K, 4) edge starts
    dx_m, dy_m = step_m[..., 0], step_m[..., 1]
    half_length_m = half_extent_m[:, 0:1]  # (K, 1)
    half_width_m = half_extent_m[:, 1:2]

    # Edge parameter t in [0, 1]: the window where |x| <= l/2 (any finite window will do for a
    # vertical edge, whose dx of 0 cancels its contribution).
    safe_dx_m = np.where(dx_m == 0.0, 1.0, dx_m)
    t_left = (-half_length_m - x_m) / safe_dx_m
    t_right = (half_length_m - x_m) / safe_dx_m
    t_in = np.minimum(np.maximum(np.minimum(t_left, t_right), 0.0), 1.0)
    t_out = np.minimum(np.maximum(np.maximum(t_left, t_right), t_in), 1.0)
    # Where y crosses -w/2 and w/2, kept inside the window (a horizontal edge has no crossing; c is
    # constant along it and any nodes integrate it exactly).
    safe_dy_m = np.where(dy_m == 0.0, 1.0, dy_m)
    t_low = (-half_width_m - y_m) / safe_dy_m
    t_high = (half_width_m - y_m) / safe_dy_m
    t_first = np.minimum(np.maximum(np.minimum(t_low, t_high), t_in), t_out)
    t_second = np.minimum(np.maximum(np.maximum(t_low, t_high), t_first), t_out)

    nodes = np.stack([t_in, t_first, t_second, t_out], axis=-1)  # (K, 4, 4), non-decreasing
    clamped_y_m = np.minimum(np.maximum(y_m[..., None] + nodes * dy_m[..., None], -half_width_m[..., None]), half_width_m[..., None])
    twice_integral_m = ((nodes[..., 1:] - nodes[..., :-1]) * (clamped_y_m[..., 1:] + clamped_y_m[..., :-1])).sum(axis=-1)
    area_m2 = -0.5 * (dx_m * twice_integral_m).sum(axis=-1)
    # A polygon on or beyond one of the rectangle's edge lines (disjoint, or touching) is exactly
    # 0 rather than a round-off residual of the cancelling edges.
    separated = (
        (x_m.min(axis=1) >= half_length_m[:, 0])
        | (x_m.max(axis=1) <= -half_length_m[:, 0])
        | (y_m.min(axis=1) >= half_width_m[:, 0])
        | (y_m.max(axis=1) <= -half_width_m[:, 0])
    )
    return np.where(separated, 0.0, area_m2)
