"""Detection-based multi-object tracker (paper section 4.1.2, the real-deployment tracker).

The same bank of constant-acceleration Kalman filters as the ground-truth-ID tracker, but
associated from geometry and class alone; detections' object ids are never read. Per frame:

1. predict every track to the frame time;
2. gate every (track, detection) pair: same class, Euclidean distance between the predicted
   and detected centres within a gate that depends on the class group (vehicles / vulnerable
   road users) and on the track state (tentative / confirmed), and NIS (the squared
   Mahalanobis distance of the detection under the predicted position covariance plus the
   measurement noise, S = H P H^T + R) within a fixed threshold;
3. assign one-to-one with the Hungarian algorithm on the NIS costs of the admissible pairs;
4. update the matched tracks; count a miss (the prediction-only streak) for the others;
5. prune tentative tracks after `tentative_lifetime_frames` misses and confirmed ones after
   `lifetime_frames`;
6. start a tentative track at every unmatched detection; its velocity is bootstrapped from the
   nearest same-class detection of the previous frame that no confirmed track claimed, when
   that implies a plausible speed.

A track is confirmed once it has `min_hits` detections and stays confirmed; only confirmed
tracks are output to the predictor and the fusion gate. Every step is vectorized over tracks
and detections.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vehicle_agent.config import TrackerConfig
from vehicle_agent.perception.detections import Detections
from vehicle_agent.perception.tracker import TrackBank, coast_tracks, correct_tracks, new_tracks, predict_tracks, record_history
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass
from vehicle_agent.scipy_parts import linear_sum_assignment
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

VRU_CLASSES = np.array([ObjectClass.CYCLIST, ObjectClass.PEDESTRIAN], dtype=np.int64)


@dataclasses.dataclass(frozen=True, eq=False)
class _PreviousFrame:
    """The last frame's detections, kept for the velocity bootstrap."""

    time_ns: int
    xy_m: NDArrayFloat  # (D, 2)
    object_class: NDArrayInt  # (D,)
    usable: NDArrayBool  # (D,) not claimed by a confirmed track


def euclidean_gates_m(object_class: NDArrayInt, confirmed: NDArrayBool, config: TrackerConfig) -> NDArrayFloat:
    """(K,) Euclidean gate of each track by class group and track state."""
    vru = np.isin(object_class, VRU_CLASSES)
    vehicle_gate = np.where(confirmed, config.gate_vehicle_confirmed_m, config.gate_vehicle_tentative_m)
    vru_gate = np.where(confirmed, config.gate_vru_confirmed_m, config.gate_vru_tentative_m)
    return np.where(vru, vru_gate, vehicle_gate)


def association_costs(
    track_xy_m: NDArrayFloat,
    track_position_cov_m2: NDArrayFloat,
    track_class: NDArrayInt,
    track_gate_m: NDArrayFloat,
    det_xy_m: NDArrayFloat,
    det_class: NDArrayInt,
    measurement_std_m: float,
    nis_gate: float,
) -> tuple[NDArrayFloat, NDArrayBool]:
    """NIS cost and admissibility of every (track, detection) pair.

    Args:
        track_xy_m: (K, 2) predicted track positions.
        track_position_cov_m2: (K, 2, 2) predicted position covariances (H P H^T).
        track_class: (K,) track classes.
        track_gate_m: (K,) Euclidean gate of each track.
        det_xy_m: (D, 2) detected positions.
        det_class: (D,) detected classes.
        measurement_std_m: measurement noise per axis (R = std^2 I).
        nis_gate: largest admissible NIS.

    Returns:
        (K, D) NIS values and (K, D) mask of the pairs that pass class, Euclidean and NIS gates.
    """
    innovation = det_xy_m[None, :, :] - track_xy_m[:, None, :]  # (K, D, 2)
    distance_m = np.sqrt(np.sum(innovation * innovation, axis=2))
    s = track_position_cov_m2 + np.eye(2)[None] * measurement_std_m**2
    # Closed-form inverse of the 2x2 innovation covariances: cheaper than np.linalg.inv per track.
    det = s[:, 0, 0] * s[:, 1, 1] - s[:, 0, 1] * s[:, 1, 0]
    s_inv = np.empty_like(s)
    s_inv[:, 0, 0], s_inv[:, 1, 1] = s[:, 1, 1] / det, s[:, 0, 0] / det
    s_inv[:, 0, 1], s_inv[:, 1, 0] = -s[:, 0, 1] / det, -s[:, 1, 0] / det
    nis = np.einsum("kdi,kij,kdj->kd", innovation, s_inv, innovation)
    admissible = (track_class[:, None] == det_class[None, :]) & (distance_m <= track_gate_m[:, None]) & (nis <= nis_gate)
    return nis, admissible


def assign(cost: NDArrayFloat, admissible: NDArrayBool) -> tuple[NDArrayInt, NDArrayInt]:
    """One-to-one assignment of rows to columns over the admissible pairs (Hungarian).

    Inadmissible pairs cost more than every admissible pair together, so the solution has the
    most admissible pairs possible and, among those, the least total cost; the inadmissible pairs
    the solver needed to complete the matching are then dropped.

    Returns:
        (M,) row indices and (M,) column indices of the assigned pairs.
    """
    rows = np.flatnonzero(admissible.any(axis=1))
    cols = np.flatnonzero(admissible.any(axis=0))
    if rows.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    sub_admissible = admissible[np.ix_(rows, cols)]
    sub_cost = cost[np.ix_(rows, cols)]
    big = 1.0 + float(np.sum(sub_cost[sub_admissible]))
    chosen_rows, chosen_cols = linear_sum_assignment(np.where(sub_admissible, sub_cost, big))
    keep = sub_admissible[chosen_rows, chosen_cols]
    return rows[chosen_rows[keep]].astype(np.int64), cols[chosen_cols[keep]].astype(np.int64)


def bootstrap_velocity(
    new_xy_m: NDArrayFloat,
    new_class: NDArrayInt,
    previous: _PreviousFrame,
    frame_time_ns: int,
    max_speed_mps: float,
) -> tuple[NDArrayFloat, NDArrayBool]:
    """(N, 2) velocities from the nearest usable same-class detection of the previous frame and
    the (N,) mask of the new detections that found one within `max_speed_mps * dt`."""
    dt_s = (frame_time_ns - previous.time_ns) / NS_PER_S
    n = new_xy_m.shape[0]
    if dt_s <= 0 or previous.xy_m.shape[0] == 0 or n == 0:
        return np.zeros((n, 2)), np.zeros(n, dtype=bool)
    offset = new_xy_m[:, None, :] - previous.xy_m[None, :, :]  # (N, P, 2)
    distance_m = np.sqrt(np.sum(offset * offset, axis=2))
    candidate = (new_class[:, None] == previous.object_class[None, :]) & previous.usable[None, :] & (distance_m <= max_speed_mps * dt_s)
    distance_m = np.where(candidate, distance_m, np.inf)
    nearest = np.argmin(distance_m, axis=1)
    found = np.isfinite(distance_m[np.arange(n), nearest])
    velocity = np.where(found[:, None], offset[np.arange(n), nearest] / dt_s, 0.0)
    return velocity, found


class MultiObjectTracker:
    """Detection-based tracker; see the module docstring. `tracks` holds the confirmed tracks."""

    def __init__(self, config: TrackerConfig) -> None:
        self.config = config
        self.bank = TrackBank.empty(config.cov_trace_history)  # every live track, tentative ones included
        self.tracks = TrackBank.empty(config.cov_trace_history)
        self.next_track_id = 0
        self._previous: _PreviousFrame | None = None

    def step(self, detections: Detections, frame_time_ns: int) -> TrackBank:
        """Advance, associate, update and manage the tracks; return the confirmed ones."""
        cfg = self.config
        bank = self.bank
        predict_tracks(bank, frame_time_ns, cfg.accel_noise_std_mps2)

        was_confirmed = bank.hits >= cfg.min_hits
        gates_m = euclidean_gates_m(bank.object_class, was_confirmed, cfg)
        cost, admissible = association_costs(
            bank.state[:, :2],
            bank.covariance[:, :2, :2],
            bank.object_class,
            gates_m,
            detections.xy_m,
            detections.object_class,
            cfg.measurement_std,
            cfg.nis_gate,
        )
        track_rows, det_rows = assign(cost, admissible)
        correct_tracks(bank, track_rows, detections, det_rows, cfg)
        coast_tracks(bank, track_rows)

        claimed = np.zeros(len(detections), dtype=bool)
        claimed[det_rows[was_confirmed[track_rows]]] = True
        lifetime = np.where(bank.hits >= cfg.min_hits, cfg.lifetime_frames, cfg.tentative_lifetime_frames)
        bank = bank.select(bank.streak <= lifetime)

        unmatched = np.ones(len(detections), dtype=bool)
        unmatched[det_rows] = False
        born = np.flatnonzero(unmatched)
        if born.size:
            bank = TrackBank.concat(bank, self._births(detections, born, frame_time_ns))

        record_history(bank)
        self._previous = _PreviousFrame(frame_time_ns, detections.xy_m.copy(), detections.object_class.copy(), ~claimed)
        self.bank = bank
        self.tracks = bank.select(bank.hits >= cfg.min_hits)
        return self.tracks

    def _births(self, detections: Detections, rows: NDArrayInt, frame_time_ns: int) -> TrackBank:
        cfg = self.config
        track_id = np.arange(self.next_track_id, self.next_track_id + rows.size, dtype=np.int64)
        self.next_track_id += rows.size
        velocity: NDArrayFloat | None = None
        velocity_var: NDArrayFloat | None = None
        if cfg.bootstrap_velocity and self._previous is not None:
            velocity, found = bootstrap_velocity(
                detections.xy_m[rows], detections.object_class[rows], self._previous, frame_time_ns, cfg.bootstrap_max_speed_mps
            )
            # A difference of two measurements has per-axis variance 2 R / dt^2; never claim
            # more certainty than that, nor less than the prior.
            dt_s = (frame_time_ns - self._previous.time_ns) / NS_PER_S
            prior_var = cfg.initial_velocity_std_mps**2
            difference_var = 2.0 * cfg.measurement_std**2 / dt_s**2 if dt_s > 0 else prior_var
            velocity_var = np.where(found, min(difference_var, prior_var), prior_var)
        return new_tracks(track_id, detections, rows, frame_time_ns, cfg, velocity, velocity_var)
