"""Ray-casting occlusion score of paper Algorithm 3, vectorized over targets, rays and occluders.

For every box B_m seen from the ego origin we take its angular span [theta_L, theta_R] (the
extreme viewing angles of its four ground-plane corners), cast `n_rays` rays uniformly inside
it, and call a ray occluded when some other box B_o intersects the ray, is nearer
(d_o < d_m, centre distances) and is tall enough to cover the target: h_o >= h_m * d_o / d_m.
The score is the fraction of occluded rays.
"""

from __future__ import annotations

import numpy as np

from vehicle_agent.typing import NDArrayBool, NDArrayFloat

DEFAULT_N_RAYS = 16
# A direction component below this is treated as parallel to a box side in the slab test.
_PARALLEL_EPS = 1e-12


def box_corners_xy(center_xy: NDArrayFloat, length_width_m: NDArrayFloat, yaw_rad: NDArrayFloat) -> NDArrayFloat:
    """(B, 4, 2) ground-plane corners of boxes with (B, 2) centres, (B, 2) sizes and (B,) yaws."""
    half = 0.5 * length_width_m
    signs = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    local = signs[None, :, :] * half[:, None, :]  # (B, 4, 2)
    cos, sin = np.cos(yaw_rad)[:, None], np.sin(yaw_rad)[:, None]
    x = local[..., 0] * cos - local[..., 1] * sin
    y = local[..., 0] * sin + local[..., 1] * cos
    return np.stack([x, y], axis=-1) + center_xy[:, None, :]


def angular_spans(
    ego_xy: NDArrayFloat, center_xy: NDArrayFloat, length_width_m: NDArrayFloat, yaw_rad: NDArrayFloat
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """(B,) theta_L and theta_R of each box seen from `ego_xy`, unwrapped around the box centre."""
    corners = box_corners_xy(center_xy, length_width_m, yaw_rad) - ego_xy
    to_center = center_xy - ego_xy
    center_angle = np.arctan2(to_center[:, 1], to_center[:, 0])
    corner_angle = np.arctan2(corners[..., 1], corners[..., 0])
    # Angles relative to the centre direction avoid the wrap at +-pi.
    relative = np.angle(np.exp(1j * (corner_angle - center_angle[:, None])))
    return center_angle + relative.min(axis=1), center_angle + relative.max(axis=1)


def occlusion_scores(
    ego_xy: NDArrayFloat,
    center_xy: NDArrayFloat,
    length_width_m: NDArrayFloat,
    height_m: NDArrayFloat,
    yaw_rad: NDArrayFloat,
    n_rays: int = DEFAULT_N_RAYS,
) -> NDArrayFloat:
    """Occlusion score O_L1 in [0, 1] of every box, each other box acting as a possible occluder.

    Args:
        ego_xy: (2,) sensor origin; the ego's own box must not be among the boxes.
        center_xy: (B, 2) box centres.
        length_width_m: (B, 2) box length (along yaw) and width.
        height_m: (B,) box heights.
        yaw_rad: (B,) box headings.
        n_rays: rays cast per target, uniformly over its angular span (cell midpoints).

    Returns:
        (B,) fraction of each box's rays blocked by a nearer, tall-enough box.
    """
    if n_rays < 1:
        raise ValueError(f"n_rays must be at least 1, got {n_rays}")
    ego_xy = np.asarray(ego_xy, dtype=np.float64).reshape(2)
    n_boxes = center_xy.shape[0]
    if n_boxes == 0:
        return np.zeros(0)
    distance = np.linalg.norm(center_xy - ego_xy, axis=1)  # (B,)

    theta_left, theta_right = angular_spans(ego_xy, center_xy, length_width_m, yaw_rad)
    fractions = (np.arange(n_rays) + 0.5) / n_rays
    ray_angle = theta_left[:, None] + fractions[None, :] * (theta_right - theta_left)[:, None]  # (M, R)

    # Nearer and tall enough (paper's similar-triangles height rule), never the target itself.
    safe_distance = np.maximum(distance, 1e-9)
    nearer = distance[None, :] < distance[:, None]  # (M, O)
    tall_enough = height_m[None, :] >= height_m[:, None] * (distance[None, :] / safe_distance[:, None])
    # Only occluders whose angular span overlaps the target's can block one of its rays; this
    # prunes most pairs before the per-ray test.
    span_center = 0.5 * (theta_left + theta_right)
    span_half = 0.5 * (theta_right - theta_left)
    gap = np.abs(np.angle(np.exp(1j * (span_center[:, None] - span_center[None, :]))))
    overlapping = gap <= span_half[:, None] + span_half[None, :] + 1e-9
    target_rows, occluder_rows = np.nonzero(nearer & tall_enough & overlapping)

    hits = _ray_hits_boxes(
        ego_xy, ray_angle[target_rows], center_xy[occluder_rows], length_width_m[occluder_rows], yaw_rad[occluder_rows]
    )  # (P, R)
    occluded_ray = np.zeros((n_boxes, n_rays), dtype=bool)
    np.logical_or.at(occluded_ray, target_rows, hits)
    return occluded_ray.mean(axis=1)


def _ray_hits_boxes(
    origin_xy: NDArrayFloat,
    ray_angle: NDArrayFloat,
    center_xy: NDArrayFloat,
    length_width_m: NDArrayFloat,
    yaw_rad: NDArrayFloat,
) -> NDArrayBool:
    """(P, R) whether ray (p, r) from `origin_xy` meets box p, by the slab test in the box frame.

    ray_angle is (P, R); the box arrays are (P, 2), (P, 2) and (P,): one box per row of rays.
    """
    cos_box, sin_box = np.cos(yaw_rad)[:, None], np.sin(yaw_rad)[:, None]  # (P, 1)
    rel = origin_xy - center_xy  # (P, 2)
    # Ray origin in each box frame (rotation by -yaw); independent of the ray.
    origin_x = rel[:, :1] * cos_box + rel[:, 1:] * sin_box
    origin_y = -rel[:, :1] * sin_box + rel[:, 1:] * cos_box
    cos_ray, sin_ray = np.cos(ray_angle), np.sin(ray_angle)
    dir_x = cos_ray * cos_box + sin_ray * sin_box  # (P, R)
    dir_y = -cos_ray * sin_box + sin_ray * cos_box
    dir_x = np.where(np.abs(dir_x) < _PARALLEL_EPS, _PARALLEL_EPS, dir_x)
    dir_y = np.where(np.abs(dir_y) < _PARALLEL_EPS, _PARALLEL_EPS, dir_y)
    half_l = 0.5 * length_width_m[:, :1]
    half_w = 0.5 * length_width_m[:, 1:]
    tx1, tx2 = (-half_l - origin_x) / dir_x, (half_l - origin_x) / dir_x
    ty1, ty2 = (-half_w - origin_y) / dir_y, (half_w - origin_y) / dir_y
    t_near = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
    t_far = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
    return t_far >= np.maximum(t_near, 0.0)
