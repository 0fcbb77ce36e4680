"""Ground-truth-ID tracker (paper section 4.1.1): association by object id, one CA Kalman
filter per track, tracklet management by a miss lifetime, and the two signals the fusion gate
reads: the prediction-only streak and the running median of the covariance trace.

All tracks live in one set of arrays (the filter bank), so a frame costs a handful of
vectorized operations whatever the number of targets. The filter-bank steps at the end of the
module are shared with the detection-based tracker (perception/mot.py).
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from vehicle_agent.config import TrackerConfig
from vehicle_agent.perception import kalman
from vehicle_agent.perception.detections import Detections
from vehicle_agent.scenario.model import NS_PER_S
from vehicle_agent.typing import NDArrayFloat, NDArrayInt

HISTORY_FRAMES = 30  # positions kept per track for history-based predictors
_MIN_SPEED_FOR_YAW_MPS = 0.5


@dataclasses.dataclass
class TrackBank:
    """(K, ...) arrays, one row per live track."""

    track_id: NDArrayInt
    object_class: NDArrayInt
    state: NDArrayFloat  # (K, 6) filtered state [x, y, vx, vy, ax, ay]
    covariance: NDArrayFloat  # (K, 6, 6) its covariance
    last_update_ns: NDArrayInt  # (K,) time the filter was last propagated to
    size_m: NDArrayFloat  # (K, 3) EMA of the detected box size
    yaw_rad: NDArrayFloat  # (K,)
    hits: NDArrayInt  # (K,) detection updates so far
    age_frames: NDArrayInt  # (K,) frames since creation
    streak: NDArrayInt  # (K,) consecutive predict-only frames (paper's l)
    cov_trace_history: NDArrayFloat  # (K, M) recent covariance traces, NaN-padded
    history_xy_m: NDArrayFloat  # (K, HISTORY_FRAMES, 2) recent estimated positions, newest last
    history_valid: NDArrayInt  # (K,) how many history rows are filled

    @classmethod
    def empty(cls, trace_history: int) -> TrackBank:
        return cls(
            track_id=np.zeros(0, dtype=np.int64),
            object_class=np.zeros(0, dtype=np.int64),
            state=np.zeros((0, 6)),
            covariance=np.zeros((0, 6, 6)),
            last_update_ns=np.zeros(0, dtype=np.int64),
            size_m=np.zeros((0, 3)),
            yaw_rad=np.zeros(0),
            hits=np.zeros(0, dtype=np.int64),
            age_frames=np.zeros(0, dtype=np.int64),
            streak=np.zeros(0, dtype=np.int64),
            cov_trace_history=np.zeros((0, trace_history)),
            history_xy_m=np.zeros((0, HISTORY_FRAMES, 2)),
            history_valid=np.zeros(0, dtype=np.int64),
        )

    def __len__(self) -> int:
        return int(self.track_id.shape[0])

    def select(self, keep: np.ndarray) -> TrackBank:
        return TrackBank(*(getattr(self, name)[keep] for name in _TRACK_BANK_FIELDS))

    def copy(self) -> TrackBank:
        """A bank of copies of every array (what select(all rows) gives, without the indexing)."""
        return TrackBank(*(getattr(self, name).copy() for name in _TRACK_BANK_FIELDS))

    @staticmethod
    def concat(a: TrackBank, b: TrackBank) -> TrackBank:
        return TrackBank(*(np.concatenate([getattr(a, name), getattr(b, name)]) for name in _TRACK_BANK_FIELDS))

    @property
    def cov_trace(self) -> NDArrayFloat:
        """(K,) trace of the current filter covariance (paper's u)."""
        return np.einsum("kii->k", self.covariance)

    @property
    def cov_trace_median(self) -> NDArrayFloat:
        """(K,) running median of the covariance trace over the tracklet's recent history."""
        if len(self) == 0:
            return np.zeros(0)
        # np.nanmedian is slow on small rows: sort (NaN last) and pick the middle of the filled part.
        ordered = np.sort(self.cov_trace_history, axis=1)
        count = np.maximum(np.sum(~np.isnan(ordered), axis=1), 1)
        rows = np.arange(len(self))
        return 0.5 * (ordered[rows, (count - 1) // 2] + ordered[rows, count // 2])


_TRACK_BANK_FIELDS = tuple(field.name for field in dataclasses.fields(TrackBank))  # in order: the positional arguments


class Tracker(Protocol):
    """What the stack needs of a tracker: one step per sensor frame, and the output tracks."""

    @property
    def tracks(self) -> TrackBank:
        """The tracks handed to the predictor (and read by the fusion gate) after the last step."""
        ...

    def step(self, detections: Detections, frame_time_ns: int) -> TrackBank: ...


class GroundTruthIdTracker:
    """Associates detections to tracks by ground-truth id; see the module docstring."""

    def __init__(self, config: TrackerConfig) -> None:
        self.config = config
        self.tracks = TrackBank.empty(config.cov_trace_history)

    def step(self, detections: Detections, frame_time_ns: int) -> TrackBank:
        """Advance every track to `frame_time_ns`, correct the detected ones, manage the set."""
        cfg = self.config
        tracks = self.tracks
        predict_tracks(tracks, frame_time_ns, cfg.accel_noise_std_mps2)

        # Association by id: which detections belong to which existing track.
        if len(tracks):
            order = np.argsort(tracks.track_id, kind="stable")
            slot = np.minimum(np.searchsorted(tracks.track_id[order], detections.object_id), len(tracks) - 1)
            known = tracks.track_id[order[slot]] == detections.object_id
            det_rows = np.flatnonzero(known)
            track_rows = order[slot[known]]
        else:
            known = np.zeros(len(detections), dtype=bool)
            det_rows = track_rows = np.zeros(0, dtype=np.int64)

        correct_tracks(tracks, track_rows, detections, det_rows, cfg)
        coast_tracks(tracks, track_rows)

        # Drop tracks that coasted past their lifetime.
        tracks = tracks.select(tracks.streak <= cfg.lifetime_frames)

        # New tracks for detections with unseen ids.
        new_rows = np.flatnonzero(~known)
        if new_rows.size:
            tracks = TrackBank.concat(tracks, new_tracks(detections.object_id[new_rows], detections, new_rows, frame_time_ns, cfg))

        record_history(tracks)
        self.tracks = tracks
        return tracks


# --- steps shared by the trackers (in place on the bank, vectorized over tracks) ---------------


def predict_tracks(tracks: TrackBank, frame_time_ns: int, accel_noise_std_mps2: float) -> None:
    """Propagate every track to `frame_time_ns` and age it by one frame."""
    if not len(tracks):
        return
    dt_s = (frame_time_ns - tracks.last_update_ns) / NS_PER_S
    tracks.state, tracks.covariance = kalman.predict(tracks.state, tracks.covariance, dt_s, accel_noise_std_mps2)
    tracks.last_update_ns = np.full(len(tracks), frame_time_ns, dtype=np.int64)
    tracks.age_frames = tracks.age_frames + 1


def correct_tracks(tracks: TrackBank, track_rows: NDArrayInt, detections: Detections, det_rows: NDArrayInt, config: TrackerConfig) -> None:
    """Kalman update of tracks `track_rows` with detections `det_rows` (pairs), box EMA, hits."""
    if not det_rows.size:
        return
    x_upd, p_upd = kalman.update(tracks.state[track_rows], tracks.covariance[track_rows], detections.xy_m[det_rows], config.measurement_std)
    tracks.state[track_rows] = x_upd
    tracks.covariance[track_rows] = p_upd
    alpha = config.size_ema_alpha
    tracks.size_m[track_rows] = (1 - alpha) * tracks.size_m[track_rows] + alpha * detections.size_m[det_rows]
    tracks.yaw_rad[track_rows] = detections.yaw_rad[det_rows]
    tracks.hits[track_rows] += 1
    tracks.object_class[track_rows] = detections.object_class[det_rows]


def coast_tracks(tracks: TrackBank, updated_rows: NDArrayInt) -> None:
    """Streak bookkeeping: reset for updated tracks, +1 for the others, whose heading then
    follows the estimated velocity when they move."""
    updated = np.zeros(len(tracks), dtype=bool)
    updated[updated_rows] = True
    tracks.streak = np.where(updated, 0, tracks.streak + 1)
    coasting = ~updated
    if np.any(coasting):
        velocity = tracks.state[coasting, 2:4]
        moving = np.linalg.norm(velocity, axis=1) > _MIN_SPEED_FOR_YAW_MPS
        coast_yaw = tracks.yaw_rad[coasting]
        coast_yaw[moving] = np.arctan2(velocity[moving, 1], velocity[moving, 0])
        tracks.yaw_rad[coasting] = coast_yaw


def new_tracks(
    track_id: NDArrayInt,
    detections: Detections,
    rows: NDArrayInt,
    frame_time_ns: int,
    config: TrackerConfig,
    velocity_mps: NDArrayFloat | None = None,
    velocity_var_mps2: NDArrayFloat | None = None,
) -> TrackBank:
    """Tracks born at detections `rows`, with ids `track_id`; position from the detection and,
    where given, (n, 2) initial velocities with (n,) per-axis variances (else zero, prior variance)."""
    n = rows.size
    x = np.zeros((n, 6))
    x[:, :2] = detections.xy_m[rows]
    p = kalman.initial_covariance(n, config.measurement_std, config.initial_velocity_std_mps, config.initial_accel_std_mps2)
    if velocity_mps is not None:
        x[:, 2:4] = velocity_mps
    if velocity_var_mps2 is not None:
        p[:, 2, 2] = velocity_var_mps2
        p[:, 3, 3] = velocity_var_mps2
    return TrackBank(
        track_id=np.asarray(track_id, dtype=np.int64).copy(),
        object_class=detections.object_class[rows].copy(),
        state=x,
        covariance=p,
        last_update_ns=np.full(n, frame_time_ns, dtype=np.int64),
        size_m=detections.size_m[rows].copy(),
        yaw_rad=detections.yaw_rad[rows].copy(),
        hits=np.ones(n, dtype=np.int64),
        age_frames=np.zeros(n, dtype=np.int64),
        streak=np.zeros(n, dtype=np.int64),
        cov_trace_history=np.full((n, config.cov_trace_history), np.nan),
        history_xy_m=np.zeros((n, HISTORY_FRAMES, 2)),
        history_valid=np.zeros(n, dtype=np.int64),
    )


def record_history(tracks: TrackBank) -> None:
    """Append the current covariance trace and position to every track's history."""
    if not len(tracks):
        return
    tracks.cov_trace_history = _shifted_in(tracks.cov_trace_history, tracks.cov_trace)
    tracks.history_xy_m = _shifted_in(tracks.history_xy_m, tracks.state[:, :2])
    tracks.history_valid = np.minimum(tracks.history_valid + 1, HISTORY_FRAMES)


def _shifted_in(history: np.ndarray, newest: np.ndarray) -> np.ndarray:
    """A new (K, M, ...) history: every row moved one place toward the oldest (the oldest dropped)
    and `newest` (K, ...) last (np.roll by -1 along axis 1, then the last slot set, in one copy)."""
    out = np.empty_like(history)
    out[:, :-1] = history[:, 1:]
    out[:, -1] = newest
    return out
