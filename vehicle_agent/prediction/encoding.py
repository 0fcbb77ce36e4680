"""Input and output frames of the learned predictors, shared by training, evaluation and the agent.

Input: a track's last H positions on the model's time step, oldest first, newest (the current
position) last, with a validity mask (a short track is padded at the front: padded rows are
zero and masked, never invented). They are expressed relative to the current position and,
when `rotate` is on, rotated into the track's heading frame (x forward, y left), so one
manoeuvre looks the same wherever and in whichever direction it happens.

Heading: the direction from the oldest valid history position to the current one when the
track moved at least MIN_TRAVEL_M over its history; otherwise (standing, or one or two
frames of history) the box yaw. Both sides of training and inference compute it the same way
from the same inputs, so no annotation convention leaks in.

Output: per future step k = 1..F a Gaussian displacement d_k = s(t+k) - s(t+k-1) with mean
mu_k and diagonal covariance diag(sigma_k^2) in the same frame. Positions integrate them:
mean s(t+k) = s(t) + sum_{j<=k} mu_j and, ASSUMING the step displacements are independent,
Var s(t+k) = sum_{j<=k} sigma_j^2 (per axis). Back in the world frame the (diagonal) heading-
frame covariance R diag(a, b) R^T gets off-diagonal terms; ForecastSet carries per-axis
marginal variances, so we keep its diagonal: var_x = c^2 a + s^2 b, var_y = s^2 a + c^2 b.
"""

from __future__ import annotations

import numpy as np

from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

MIN_TRAVEL_M = 0.5  # below this much travel over the history the motion direction is noise


def history_heading_rad(
    relative_xy_m: NDArrayFloat, valid: NDArrayBool, yaw_rad: NDArrayFloat, min_travel_m: float = MIN_TRAVEL_M
) -> NDArrayFloat:
    """(B,) heading of each history: the oldest-valid-to-current direction, or the box yaw.

    Args:
        relative_xy_m: (B, H, 2) positions relative to the current one (row H-1 is zero).
        valid: (B, H) mask; the current row is always valid.
        yaw_rad: (B,) box yaw, the fallback for tracks that barely moved.
    """
    n = relative_xy_m.shape[0]
    if n == 0:
        return np.zeros(0)
    oldest = np.argmax(valid, axis=1)  # first True per row
    travel = -relative_xy_m[np.arange(n), oldest]  # current minus oldest
    moved = np.hypot(travel[:, 0], travel[:, 1]) >= min_travel_m
    return np.where(moved, np.arctan2(travel[:, 1], travel[:, 0]), yaw_rad)


def encode_history(
    history_xy_m: NDArrayFloat, valid: NDArrayBool, yaw_rad: NDArrayFloat, rotate: bool
) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """Relative (and heading-frame) histories.

    Args:
        history_xy_m: (B, H, 2) absolute positions, oldest first, current last.
        valid: (B, H) validity; the current row must be valid.
        yaw_rad: (B,) box yaw (heading fallback).
        rotate: rotate into the heading frame (else translation only, heading 0).

    Returns:
        (B, H, 2) model-frame positions (0 where invalid), (B, 2) origin (the current
        position), (B,) heading used for the rotation.
    """
    origin = history_xy_m[:, -1, :].copy()
    relative = np.where(valid[..., None], history_xy_m - origin[:, None, :], 0.0)
    heading = history_heading_rad(relative, valid, yaw_rad) if rotate else np.zeros(origin.shape[0])
    return rotate_xy(relative, -heading), origin, heading


def rotate_xy(xy: NDArrayFloat, angle_rad: NDArrayFloat) -> NDArrayFloat:
    """(B, ..., 2) vectors rotated by (B,) angles (counter-clockwise)."""
    c = np.cos(angle_rad).reshape((-1,) + (1,) * (xy.ndim - 2))
    s = np.sin(angle_rad).reshape(c.shape)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def integrate_displacements(mean_step: NDArrayFloat, var_step: NDArrayFloat) -> tuple[NDArrayFloat, NDArrayFloat]:
    """(B, F, 2) per-step displacement means and variances -> offsets from the current position
    and their variances: cumulative sums (variances add under the independence assumption)."""
    return np.cumsum(mean_step, axis=1), np.cumsum(var_step, axis=1)


def to_world(
    mean_offset: NDArrayFloat, var_offset: NDArrayFloat, origin_xy_m: NDArrayFloat, heading_rad: NDArrayFloat
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Model-frame (B, F, 2) offsets and diagonal variances -> world positions and per-axis
    marginal variances (the diagonal of R diag(var) R^T)."""
    mean_xy = rotate_xy(mean_offset, heading_rad) + origin_xy_m[:, None, :]
    c2 = (np.cos(heading_rad) ** 2)[:, None]
    s2 = (np.sin(heading_rad) ** 2)[:, None]
    a, b = var_offset[..., 0], var_offset[..., 1]
    var_xy = np.stack([c2 * a + s2 * b, s2 * a + c2 * b], axis=-1)
    return mean_xy, var_xy


def class_one_hot(object_class: NDArrayInt, n_classes: int) -> NDArrayFloat:
    """(B, n_classes) one-hot rows; classes outside 0..n_classes-1 get an all-zero row."""
    out = np.zeros((object_class.shape[0], n_classes))
    known = (object_class >= 0) & (object_class < n_classes)
    out[np.flatnonzero(known), object_class[known]] = 1.0
    return out
