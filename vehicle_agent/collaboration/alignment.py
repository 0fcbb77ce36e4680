"""Temporal alignment of a received forecast packet to the receiver's prediction timeline.

Every time is converted to GPS time with the offset the sender states in its packet. Samples
before the receiver's prediction time t_i are dropped (paper section 3.1); the share's current
state is its trajectory at t_i (linear interpolation between the sender's state and its
samples, or the first remaining sample when the sender's forecast starts after t_i); the
remaining samples are re-anchored as seconds after t_i. Senders may use any frame rate,
prediction rate, horizon or step: only their own stamps and step are used. Where the clocks
may disagree (the sender's stated sync accuracy and the receiver's own), each sample's variance
grows by what that time error moves it (`align_packet`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vehicle_agent.codec.packet import ForecastPacket
from vehicle_agent.scenario.model import NS_PER_S
from vehicle_agent.typing import NDArrayFloat, NDArrayInt


@dataclasses.dataclass(frozen=True, eq=False)
class AlignedShares:
    """The K targets of one packet on the receiver's timeline (S samples left after alignment)."""

    sender_id: str
    sequence: int
    target_id: NDArrayInt  # (K,) sender's track ids
    target_class: NDArrayInt  # (K,)
    size_m: NDArrayFloat  # (K, 3)
    yaw_rad: NDArrayFloat  # (K,)
    state_xy_m: NDArrayFloat  # (K, 2) at the receiver's prediction time
    state_var_xy_m2: NDArrayFloat  # (K, 2)
    times_s: NDArrayFloat  # (S,) seconds after the receiver's prediction time, >= 0
    mean_xy_m: NDArrayFloat  # (K, S, 2)
    var_xy_m2: NDArrayFloat  # (K, S, 2)

    @property
    def n_targets(self) -> int:
        return int(self.target_id.shape[0])


def clock_time_var_s2(sender_clock_std_ns: int, receiver_clock_std_s: float, unsynchronised_std_s: float) -> float:
    """The variance (s^2) of the error between a sender's and the receiver's GPS-time estimates:
    the sender's stated sync accuracy (negative: it states no offset, then `unsynchronised_std_s`)
    and the receiver's own, independent."""
    sender_s = unsynchronised_std_s if sender_clock_std_ns < 0 else sender_clock_std_ns / NS_PER_S
    return sender_s * sender_s + receiver_clock_std_s * receiver_clock_std_s


def align_packet(packet: ForecastPacket, receiver_time_gps_ns: int, time_var_s2: float = 0.0) -> AlignedShares | None:
    """Align `packet` to the receiver's prediction time; None when every sample is older.

    time_var_s2: the variance of the two clocks' relative error (`clock_time_var_s2`). A sample
    taken at the wrong time is off by its velocity times that error, so each sample's variance
    grows by v^2 * time_var_s2 per axis (v from the share's own trajectory: the finite
    difference into the sample, the first step's for the state). Shares of clocks that disagree
    then count as what they are, never as certain positions that contradict each other.
    """
    forecasts = packet.forecasts
    if forecasts.n_targets == 0:
        return None
    start_gps_ns = forecasts.prediction_time_ns - packet.clock_offset_ns
    # Times of [state, sample_1 .. sample_H] relative to t_i, in seconds: offset + k * step, in
    # Python floats (a handful are needed; the same operations as one numpy array of them).
    offset_s = float((start_gps_ns - receiver_time_gps_ns) / NS_PER_S)
    step_s = float(forecasts.step_s)
    n_steps = forecasts.n_steps
    if not offset_s + n_steps * step_s >= -1e-9:  # sample times increase: the kept samples are a suffix
        return None
    first = 0
    while not offset_s + (first + 1) * step_s >= -1e-9:
        first += 1

    state_xy, mean_xy, var_xy = forecasts.state_xy_m, forecasts.mean_xy_m, forecasts.var_xy_m2
    if time_var_s2 > 0.0:
        # v^2 * time_var_s2 into each sample, v the finite difference of [state, samples] over
        # step_s, built in one (K, H, 2) array (the same operations as np.diff of the path)
        growth = np.empty_like(mean_xy)
        np.subtract(mean_xy[:, :1], state_xy[:, None, :], out=growth[:, :1])
        np.subtract(mean_xy[:, 1:], mean_xy[:, :-1], out=growth[:, 1:])
        growth /= step_s
        growth *= growth
        growth *= time_var_s2
        var_xy = var_xy + growth
    # the state's variance is its first sample's (the first step's velocity)
    if offset_s >= 0.0:
        state, state_var = state_xy, var_xy[:, 0]
    else:
        # t_i lies after the state: interpolate between the bracketing samples (same tolerance
        # as for keeping samples, so a sample a hair before t_i is used as it is).
        right = 1 + first
        right_s = offset_s + right * step_s
        if right_s <= 0.0:
            state, state_var = mean_xy[:, right - 1], var_xy[:, right - 1]
        else:
            left_s = offset_s + (right - 1) * step_s
            weight = -left_s / (right_s - left_s)
            p0, v0 = (state_xy, var_xy[:, 0]) if right == 1 else (mean_xy[:, right - 2], var_xy[:, right - 2])
            state = (1.0 - weight) * p0 + weight * mean_xy[:, right - 1]
            state_var = (1.0 - weight) * v0 + weight * var_xy[:, right - 1]
    return AlignedShares(
        sender_id=packet.sender_id,
        sequence=packet.sequence,
        target_id=forecasts.target_id,
        target_class=forecasts.target_class,
        size_m=forecasts.size_m,
        yaw_rad=forecasts.yaw_rad,
        state_xy_m=state,
        state_var_xy_m2=state_var,
        times_s=np.maximum(np.arange(1 + first, n_steps + 1) * step_s + offset_s, 0.0),
        mean_xy_m=mean_xy[:, first:],
        var_xy_m2=var_xy[:, first:],
    )
