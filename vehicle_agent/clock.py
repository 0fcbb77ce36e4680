"""A vehicle's local clock: GPS time seen through a configured offset and drift.

The vehicle schedules its frames, predictions and broadcasts on its local clock and stamps its
packets with that reading as its GPS-time estimate, so clock error shows up in what peers
receive exactly as it would on the road.
"""

from __future__ import annotations

import dataclasses

from vehicle_agent.config import ClockConfig
from vehicle_agent.scenario.model import NS_PER_S


@dataclasses.dataclass(frozen=True)
class LocalClock:
    config: ClockConfig
    epoch_gps_ns: int  # drift accumulates from here (the scenario start)

    def local_ns(self, gps_ns: int) -> int:
        """The local clock reading when GPS time is `gps_ns`."""
        elapsed_ns = gps_ns - self.epoch_gps_ns
        error_ns = self.config.offset_s * NS_PER_S + self.config.drift_ppm * 1e-6 * elapsed_ns
        return gps_ns + int(round(error_ns))

    def stated_offset_ns(self, gps_ns: int) -> int:
        """The (local - GPS) offset the vehicle states in its packets at GPS time `gps_ns`."""
        return self.local_ns(gps_ns) - gps_ns if self.config.offset_known else 0

    def to_gps_ns(self, local_ns: int, gps_ns: int) -> int:
        """The vehicle's GPS-time estimate of a local stamp (exact when the offset is known)."""
        return local_ns - self.stated_offset_ns(gps_ns)


SLACK_FRACTION = 0.05  # of a RateGate period: 5 ms at 10 Hz


@dataclasses.dataclass
class RateGate:
    """Says when a periodic task (frames, predictions, broadcasts) is due on the local clock.

    A task is due at the first clock reading at or past its next slot, less a slack of
    SLACK_FRACTION of the period (at least 0.5 ms, for rounding of non-integer periods): recorded
    sensor timestamps jitter around their nominal grid (real 10 Hz logs by about +-1 ms), and a
    frame stamped just before its slot must not be skipped. Slots are on the grid
    `first_ns + k * period`, so a run whose ticks are finer than the rate never drifts.
    """

    rate_hz: float
    next_due_ns: int | None = None

    @property
    def period_ns(self) -> int:
        return int(round(NS_PER_S / self.rate_hz))

    @property
    def slack_ns(self) -> int:
        return max(500_000, int(SLACK_FRACTION * self.period_ns))

    def due(self, local_ns: int) -> bool:
        if self.next_due_ns is None:
            self.next_due_ns = local_ns
        slack_ns = self.slack_ns
        if local_ns + slack_ns < self.next_due_ns:
            return False
        while self.next_due_ns <= local_ns + slack_ns:
            self.next_due_ns += self.period_ns
        return True
