"""Temporal alignment of a received forecast packet to the receiver's prediction timeline.

Every time is converted to GPS time with the offset the sender states in its packet. Samples
before the receiver's prediction time t_i are dropped (paper section 3.1); the share's current
state is its trajectory at t_i (linear interpolation between the sender's state and its
samples, or the first remaining sample when the sender's forecast starts after t_i); the
remaining samples are re-anchored as seconds after t_i. Senders may use any frame rate,
prediction rate, horizon or step: only their own stamps and step are used.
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


def align_packet(packet: ForecastPacket, receiver_time_gps_ns: int) -> AlignedShares | None:
    """Align `packet` to the receiver's prediction time; None when every sample is older."""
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

    def relative(k: int) -> float:
        return offset_s + k * step_s

    def at(index: int) -> tuple[NDArrayFloat, NDArrayFloat]:
        """(position, variance) (K, 2) of trajectory point `index` (0 = the sender's state)."""
        if index == 0:
            return forecasts.state_xy_m, forecasts.var_xy_m2[:, 0]
        return forecasts.mean_xy_m[:, index - 1], forecasts.var_xy_m2[:, index - 1]

    if relative(0) >= 0.0:
        state, state_var = at(0)
    else:
        # t_i lies after the state: interpolate between the bracketing samples (same tolerance
        # as for keeping samples, so a sample a hair before t_i is used as it is).
        right = 1 + first
        if relative(right) <= 0.0:
            state, state_var = at(right)
        else:
            weight = -relative(right - 1) / (relative(right) - relative(right - 1))
            (p0, v0), (p1, v1) = at(right - 1), at(right)
            state, state_var = (1.0 - weight) * p0 + weight * p1, (1.0 - weight) * v0 + weight * v1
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
        mean_xy_m=forecasts.mean_xy_m[:, first:],
        var_xy_m2=forecasts.var_xy_m2[:, first:],
    )
