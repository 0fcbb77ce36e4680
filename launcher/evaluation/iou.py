"""Rotated bird's-eye-view IoU between two sets of boxes (paper section 4.5, matching step).

A box is one row [x_m, y_m, length_m, width_m, yaw_rad]: centre, extent along the heading,
extent across it, and the heading measured counter-clockwise from the x axis.
"""

from __future__ import annotations

import numpy as np
import shapely

from vehicle_agent.typing import NDArrayFloat

BOX_DIM = 5

# Corner order (front-left, rear-left, rear-right, front-right) runs counter-clockwise, so the
# polygons are valid shells without reorientation.
_CORNER_SIGN_LENGTH = np.array([1.0, -1.0, -1.0, 1.0])
_CORNER_SIGN_WIDTH = np.array([1.0, 1.0, -1.0, -1.0])


def _validate_boxes(boxes: NDArrayFloat, name: str) -> NDArrayFloat:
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
    boxes_a = _validate_boxes(boxes_a, "boxes_a")
    boxes_b = _validate_boxes(boxes_b, "boxes_b")
    iou = np.zeros((boxes_a.shape[0], boxes_b.shape[0]), dtype=np.float64)
    if iou.size == 0:
        return iou

    # Two boxes can only overlap if their circumscribed circles do; everything else stays 0
    # without touching shapely, which keeps large, spread-out sets cheap.
    half_diag_a_m = 0.5 * np.hypot(boxes_a[:, 2], boxes_a[:, 3])
    half_diag_b_m = 0.5 * np.hypot(boxes_b[:, 2], boxes_b[:, 3])
    centre_delta_m = boxes_b[None, :, :2] - boxes_a[:, None, :2]  # (N, M, 2)
    centre_dist_sq_m2 = np.einsum("nmk,nmk->nm", centre_delta_m, centre_delta_m)
    reach_m = half_diag_a_m[:, None] + half_diag_b_m[None, :]
    idx_a, idx_b = np.nonzero(centre_dist_sq_m2 <= reach_m * reach_m)
    if idx_a.size == 0:
        return iou

    # Each pair is built around box a's centre: intersections are translation invariant, and
    # small coordinates keep GEOS precise even for map frames with centres ~1e5-1e6 m.
    corners_a_m = _corner_offsets_m(boxes_a)[idx_a]  # (K, 4, 2)
    corners_b_m = _corner_offsets_m(boxes_b)[idx_b] + centre_delta_m[idx_a, idx_b][:, None, :]
    overlap_m2 = shapely.area(shapely.intersection(shapely.polygons(corners_a_m), shapely.polygons(corners_b_m)))

    # Box areas are exact from the extents; only the overlap needs geometry.
    area_a_m2 = boxes_a[idx_a, 2] * boxes_a[idx_a, 3]
    area_b_m2 = boxes_b[idx_b, 2] * boxes_b[idx_b, 3]
    union_m2 = area_a_m2 + area_b_m2 - overlap_m2
    # Overlay round-off can push identical boxes a hair past 1.
    iou[idx_a, idx_b] = np.clip(overlap_m2 / union_m2, 0.0, 1.0)
    return iou
