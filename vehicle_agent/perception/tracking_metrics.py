"""CLEAR MOT tracking metrics (MOTA, MOTP, ID switches) of one vehicle's tracker output.

Per perceived frame, the ground truth is the world at the frame's capture time (objects
interpolated between the scenario's frames, `Scenario.state_at`): every non-IV object valid then
within the perception range of the ego's true position (occluded objects included: missing them
is a false negative), and the hypotheses are the tracker's output tracks whose estimated centre lies within
that range. Objects and tracks are matched on BEV centre distance with threshold
`match_threshold_m` (default 2 m) in the CLEAR MOT way:

1. a correspondence of the previous frame is kept if both are still present and within the
   threshold;
2. the remaining objects and tracks are matched by the Hungarian algorithm on centre distance,
   pairs beyond the threshold excluded;
3. a match of an object to a different track than the one it was last matched to (in any
   earlier frame) is an ID switch.

Unmatched objects are false negatives (FN), unmatched tracks false positives (FP), and over the
run MOTA = 1 - (FN + FP + IDSW) / GT, with GT the number of object-frames; MOTP is the mean
centre distance of the matches.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from vehicle_agent.scenario.model import Scenario, SceneState
from vehicle_agent.scipy_parts import linear_sum_assignment
from vehicle_agent.typing import NDArrayFloat, NDArrayInt

MATCH_THRESHOLD_M = 2.0


@dataclasses.dataclass(frozen=True)
class FrameCounts:
    gt: int
    matches: int
    false_negatives: int
    false_positives: int
    id_switches: int
    distance_sum_m: float


@dataclasses.dataclass
class ClearMotAccumulator:
    """Accumulates CLEAR MOT counts frame by frame; see the module docstring."""

    match_threshold_m: float = MATCH_THRESHOLD_M
    gt_count: int = 0
    matches: int = 0
    false_negatives: int = 0
    false_positives: int = 0
    id_switches: int = 0
    distance_sum_m: float = 0.0
    frames: int = 0
    # Last frame's correspondences (object id -> track id), and the last track every object
    # was ever matched to.
    _previous_gt: NDArrayInt = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    _previous_track: NDArrayInt = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    _last_gt: NDArrayInt = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    _last_track: NDArrayInt = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        if self.match_threshold_m <= 0:
            raise ValueError(f"match_threshold_m must be positive, got {self.match_threshold_m}")

    def update(self, gt_id: NDArrayInt, gt_xy_m: NDArrayFloat, track_id: NDArrayInt, track_xy_m: NDArrayFloat) -> FrameCounts:
        """Score one frame: (G,) unique object ids at (G, 2), (H,) unique track ids at (H, 2)."""
        gt_id = np.asarray(gt_id, dtype=np.int64)
        track_id = np.asarray(track_id, dtype=np.int64)
        n_gt, n_tracks = gt_id.shape[0], track_id.shape[0]
        offset = np.asarray(gt_xy_m, dtype=np.float64).reshape(n_gt, 1, 2) - np.asarray(track_xy_m, dtype=np.float64).reshape(
            1, n_tracks, 2
        )
        distance_m = np.sqrt(np.sum(offset * offset, axis=2))  # (G, H)
        within = distance_m <= self.match_threshold_m

        # 1. Keep last frame's correspondences that are still valid.
        gt_rows = _index_in(gt_id, self._previous_gt)
        track_rows = _index_in(track_id, self._previous_track)
        present = (gt_rows >= 0) & (track_rows >= 0)
        kept_gt, kept_track = gt_rows[present], track_rows[present]
        still = within[kept_gt, kept_track]
        kept_gt, kept_track = kept_gt[still], kept_track[still]

        # 2. Hungarian on the rest, pairs beyond the threshold excluded.
        free_gt, free_track = _rows_not_in(n_gt, kept_gt), _rows_not_in(n_tracks, kept_track)
        free_distance_m = distance_m[free_gt][:, free_track]
        new_gt, new_track = _hungarian_within(free_distance_m, free_distance_m <= self.match_threshold_m)
        new_gt, new_track = free_gt[new_gt], free_track[new_track]

        # 3. ID switches: a new correspondence of an object last matched to another track.
        last_rows = _index_in_sorted(self._last_gt, gt_id[new_gt])
        last_track = self._last_track[np.maximum(last_rows, 0)] if self._last_track.size else np.full(last_rows.shape, -1)
        switched = (last_rows >= 0) & (last_track != track_id[new_track])
        n_switches = int(np.count_nonzero(switched))

        matched_gt = np.concatenate([kept_gt, new_gt])
        matched_track = np.concatenate([kept_track, new_track])
        self._previous_gt, self._previous_track = _sorted_pairs(gt_id[matched_gt], track_id[matched_track])
        self._remember(gt_id[matched_gt], track_id[matched_track])

        n_matches = int(matched_gt.size)
        counts = FrameCounts(
            gt=int(n_gt),
            matches=n_matches,
            false_negatives=int(n_gt) - n_matches,
            false_positives=int(n_tracks) - n_matches,
            id_switches=n_switches,
            distance_sum_m=float(np.sum(distance_m[matched_gt, matched_track])),
        )
        self.gt_count += counts.gt
        self.matches += counts.matches
        self.false_negatives += counts.false_negatives
        self.false_positives += counts.false_positives
        self.id_switches += counts.id_switches
        self.distance_sum_m += counts.distance_sum_m
        self.frames += 1
        return counts

    @property
    def mota(self) -> float | None:
        """1 - (FN + FP + IDSW) / GT; None before any ground truth was seen."""
        if self.gt_count == 0:
            return None
        return 1.0 - (self.false_negatives + self.false_positives + self.id_switches) / self.gt_count

    @property
    def motp_m(self) -> float | None:
        return self.distance_sum_m / self.matches if self.matches else None

    def summary(self) -> dict[str, Any]:
        """The counts and scores as plain JSON values."""
        return {
            "mota": self.mota,
            "motp_m": self.motp_m,
            "id_switches": self.id_switches,
            "false_negatives": self.false_negatives,
            "false_positives": self.false_positives,
            "gt_count": self.gt_count,
            "matches": self.matches,
            "frames": self.frames,
            "match_threshold_m": self.match_threshold_m,
        }

    def _remember(self, gt_id: NDArrayInt, track_id: NDArrayInt) -> None:
        if gt_id.size == 0:
            return
        keep = np.ones(self._last_gt.size, dtype=bool)  # _last_gt is sorted: one searchsorted pass
        rows = _index_in_sorted(self._last_gt, gt_id)
        keep[rows[rows >= 0]] = False
        self._last_gt, self._last_track = _sorted_pairs(
            np.concatenate([self._last_gt[keep], gt_id]), np.concatenate([self._last_track[keep], track_id])
        )


class TrackingEvaluator:
    """Scores one vehicle's tracker output against the scenario's ground truth, per perceived frame."""

    def __init__(self, scenario: Scenario, ego_object_id: int, range_m: float, match_threshold_m: float = MATCH_THRESHOLD_M) -> None:
        if range_m <= 0:
            raise ValueError(f"range_m must be positive, got {range_m}")
        self.scenario = scenario
        self.ego_index = scenario.index_of(ego_object_id)
        self.range_m = range_m
        self.accumulator = ClearMotAccumulator(match_threshold_m)
        self._is_target = ~scenario.is_iv

    def update(self, state: SceneState, track_id: NDArrayInt, track_xy_m: NDArrayFloat) -> FrameCounts:
        """Score the (H,) tracks at (H, 2) of a frame captured in the world `state`
        (Scenario.state_at of the capture time)."""
        ego_xy = state.xy_m[self.ego_index]
        in_range = np.linalg.norm(state.xy_m - ego_xy, axis=1) <= self.range_m
        gt = np.flatnonzero(state.valid & self._is_target & in_range)
        track_xy_m = np.asarray(track_xy_m, dtype=np.float64).reshape(-1, 2)
        track_in_range = np.linalg.norm(track_xy_m - ego_xy, axis=1) <= self.range_m
        return self.accumulator.update(
            self.scenario.object_ids[gt], state.xy_m[gt], np.asarray(track_id)[track_in_range], track_xy_m[track_in_range]
        )

    def summary(self) -> dict[str, Any]:
        return self.accumulator.summary()


def _index_in(haystack: NDArrayInt, needles: NDArrayInt) -> NDArrayInt:
    """(N,) index of every needle in the unsorted (M,) `haystack` of unique ids, -1 if absent."""
    needles = np.asarray(needles, dtype=np.int64)
    if haystack.size == 0 or needles.size == 0:
        return np.full(needles.shape[0], -1, dtype=np.int64)
    order = np.argsort(haystack, kind="stable")
    slot = np.minimum(np.searchsorted(haystack[order], needles), haystack.size - 1)
    found = haystack[order[slot]] == needles
    return np.where(found, order[slot], -1).astype(np.int64)


def _index_in_sorted(haystack: NDArrayInt, needles: NDArrayInt) -> NDArrayInt:
    """`_index_in` for a sorted `haystack` (the accumulator's own id arrays)."""
    if haystack.size == 0 or needles.size == 0:
        return np.full(needles.shape[0], -1, dtype=np.int64)
    slot = np.minimum(np.searchsorted(haystack, needles), haystack.size - 1)
    return np.where(haystack[slot] == needles, slot, -1).astype(np.int64)


def _rows_not_in(n: int, rows: NDArrayInt) -> NDArrayInt:
    """The sorted rows 0..n-1 not in `rows` (np.setdiff1d(np.arange(n), rows), without its sorts)."""
    free = np.ones(n, dtype=bool)
    free[rows] = False
    return np.flatnonzero(free)


def _hungarian_within(distance_m: NDArrayFloat, within: np.ndarray) -> tuple[NDArrayInt, NDArrayInt]:
    """Min-distance one-to-one matching over the pairs within the threshold, with the most pairs
    possible (pairs beyond it cost more than all admissible pairs together)."""
    if distance_m.size == 0 or not within.any():
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    big = 1.0 + float(np.sum(distance_m[within]))
    rows, cols = linear_sum_assignment(np.where(within, distance_m, big))
    keep = within[rows, cols]
    return rows[keep].astype(np.int64), cols[keep].astype(np.int64)


def _sorted_pairs(keys: NDArrayInt, values: NDArrayInt) -> tuple[NDArrayInt, NDArrayInt]:
    order = np.argsort(keys, kind="stable")
    return keys[order].astype(np.int64), values[order].astype(np.int64)
