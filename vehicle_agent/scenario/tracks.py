"""From per-row observations (one row per object per frame) to the model's dense (T, N) arrays.

Raw datasets list one row per object and frame; the scenario model wants dense (T, N, ...)
arrays with a validity mask. These helpers do that scatter, pick one value per object from
its rows (the majority label, the median size), and derive velocities and headings from
positions, all vectorized over rows.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from vehicle_agent.scenario.model import NS_PER_S
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt


@dataclasses.dataclass(frozen=True, eq=False)
class RowIndex:
    """Where each of R raw rows goes in the dense (T, N) grid.

    Attributes:
        frame: (R,) frame index of each row.
        obj: (R,) object index of each row.
        n_frames, n_objects: the grid's shape.
    """

    frame: NDArrayInt
    obj: NDArrayInt
    n_frames: int
    n_objects: int

    def duplicates(self) -> NDArrayInt:
        """Rows whose (frame, object) cell an earlier row already fills."""
        cell = self.frame * self.n_objects + self.obj
        _, first = np.unique(cell, return_index=True)
        seen_first = np.zeros(cell.size, dtype=np.bool_)
        seen_first[first] = True
        return np.flatnonzero(~seen_first)

    def valid(self) -> NDArrayBool:
        """(T, N) cells that some row fills."""
        mask = np.zeros((self.n_frames, self.n_objects), dtype=np.bool_)
        mask[self.frame, self.obj] = True
        return mask

    def scatter(self, values: np.ndarray, fill: float = 0.0) -> NDArrayFloat:
        """(T, N, ...) float64 grid of per-row `values` (R, ...); cells without a row get `fill`."""
        values = np.asarray(values, dtype=np.float64)
        grid = np.full((self.n_frames, self.n_objects, *values.shape[1:]), fill, dtype=np.float64)
        grid[self.frame, self.obj] = values
        return grid

    def majority(self, label: NDArrayInt, n_labels: int) -> NDArrayInt:
        """(N,) most frequent of the per-row `label` values (0 .. n_labels-1) of each object (lowest on ties)."""
        counts = np.zeros((self.n_objects, n_labels), dtype=np.int64)
        np.add.at(counts, (self.obj, label), 1)
        return counts.argmax(axis=1)

    def median(self, values: NDArrayFloat) -> NDArrayFloat:
        """(N, ...) per-object median of the per-row `values` (R, ...); NaN for an object without rows."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # "All-NaN slice" for objects without rows
            return np.nanmedian(self.scatter(values, fill=np.nan), axis=0)


def object_order(first_frame: NDArrayInt, key: np.ndarray) -> NDArrayInt:
    """Permutation putting objects in order of first appearance, then by their raw key (stable ids)."""
    return np.lexsort((key, first_frame))


def appearance_rank(
    frame_of_row: NDArrayInt, object_of_row: NDArrayInt, key: np.ndarray, n_frames: int, first_key: np.ndarray | None = None
) -> tuple[NDArrayInt, NDArrayInt]:
    """Order of the objects with (K,) raw `key` by their first frame among the rows, and the rank
    of each object in it (rank[order] = 0..K-1); `object_of_row` indexes `key`.

    As `object_order` (first appearance, then the key), or, given (K,) `first_key`, by that first.
    """
    first_frame = np.full(key.size, n_frames, dtype=np.int64)
    np.minimum.at(first_frame, object_of_row, frame_of_row)
    order = object_order(first_frame, key) if first_key is None else np.lexsort((key, first_frame, first_key))
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return order, rank


def rotation_yaw(rotation: NDArrayFloat) -> NDArrayFloat:
    """(...,) heading of the x axis of (..., 3, 3) rotations in the ground plane."""
    return np.arctan2(rotation[..., 1, 0], rotation[..., 0, 0])


def finite_difference_velocity(xy_m: NDArrayFloat, valid: NDArrayBool, timestamps_ns: NDArrayInt) -> NDArrayFloat:
    """(T, N, 2) velocity from (T, N, 2) positions on a possibly irregular (T,) timeline.

    Central differences where both neighbouring frames are valid, one-sided at the ends of a
    valid run, zero for isolated frames and where invalid. The real frame times are used, so
    jitter in the recording's sweep times does not leak into the speeds.
    """
    t_s = (timestamps_ns - timestamps_ns[0]).astype(np.float64) / NS_PER_S
    step_ok = valid[1:] & valid[:-1]  # (T-1, N): both ends of the step exist
    step_velocity = (xy_m[1:] - xy_m[:-1]) / np.diff(t_s)[:, None, None]  # (T-1, N, 2)
    prev_ok = np.zeros_like(valid)
    next_ok = np.zeros_like(valid)
    prev_ok[1:] = step_ok
    next_ok[:-1] = step_ok
    forward = np.zeros_like(xy_m)
    backward = np.zeros_like(xy_m)
    forward[:-1] = step_velocity
    backward[1:] = step_velocity
    central = np.zeros_like(xy_m)
    if t_s.size > 2:
        central[1:-1] = (xy_m[2:] - xy_m[:-2]) / (t_s[2:] - t_s[:-2])[:, None, None]
    velocity = np.where(
        (prev_ok & next_ok)[..., None],
        central,
        np.where(next_ok[..., None], forward, np.where(prev_ok[..., None], backward, 0.0)),
    )
    return np.where(valid[..., None], velocity, 0.0)


def heading_from_velocity(velocity_mps: NDArrayFloat, valid: NDArrayBool, min_speed_mps: float) -> NDArrayFloat:
    """(T, N) heading of the motion for data without headings (e.g. pedestrians).

    Where an object moves slower than `min_speed_mps` its direction is noise, so the last
    reliable heading is held (before its first reliable one: the first reliable one; never
    moving: 0). Invalid cells are 0.
    """
    n_frames = velocity_mps.shape[0]
    raw = np.arctan2(velocity_mps[..., 1], velocity_mps[..., 0])
    reliable = valid & (np.linalg.norm(velocity_mps, axis=-1) >= min_speed_mps)
    frames = np.arange(n_frames)[:, None]
    # Forward fill: index of the latest reliable frame so far; backward fill for the leading gap.
    last = np.maximum.accumulate(np.where(reliable, frames, -1), axis=0)
    next_ = np.flip(np.minimum.accumulate(np.flip(np.where(reliable, frames, n_frames), axis=0), axis=0), axis=0)
    source = np.where(last >= 0, last, next_)
    has_source = source < n_frames
    columns = np.broadcast_to(np.arange(raw.shape[1]), raw.shape)
    heading = np.where(has_source, raw[np.minimum(source, n_frames - 1), columns], 0.0)
    return np.where(valid, heading, 0.0)


def white_noise_std_m(xy_m: NDArrayFloat, valid: NDArrayBool, timestamps_ns: NDArrayInt, max_spacing_ratio: float = 1.2) -> float:
    """Per-axis standard deviation of white noise on (T, N, 2) positions.

    On a smooth trajectory sampled at a steady rate, white position noise of std sigma makes the
    second difference x[t+1] - 2 x[t] + x[t-1] a zero-mean variable of variance 6 sigma^2, whatever
    the motion (a smooth motion adds only its acceleration times the step squared: 0.03 m at 3 m/s^2
    and 10 Hz). The estimate is the root mean square of the second differences over 6, pooled over
    both axes and every valid triple of frames whose two steps are within `max_spacing_ratio` of
    each other: the variance a Kalman filter should assume. A mean, not a median: perception noise
    is heavy-tailed, and the rare large jumps are what a filter that assumes exact boxes turns into
    acceleration. 0.0 when no triple qualifies.
    """
    step_ns = np.diff(timestamps_ns).astype(np.float64)
    if step_ns.size < 2:
        return 0.0
    even = np.maximum(step_ns[1:], step_ns[:-1]) <= max_spacing_ratio * np.minimum(step_ns[1:], step_ns[:-1])  # (T-2,)
    triple = valid[2:] & valid[1:-1] & valid[:-2] & even[:, None]  # (T-2, N)
    second = (xy_m[2:] - 2.0 * xy_m[1:-1] + xy_m[:-2])[triple]  # (K, 2)
    if second.size == 0:
        return 0.0
    return float(np.sqrt(np.mean(second * second) / 6.0))
