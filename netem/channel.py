"""Channel models applied in the application, at the receiver, per (sender, receiver, packet).

A model decides the emulated arrival time or the loss of every packet from the run seed and the
link's stable key, so lockstep runs deliver identically whatever the OS scheduling. Times are
GPS nanoseconds in lockstep and wall-derived GPS nanoseconds in realtime.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol


@dataclasses.dataclass(frozen=True)
class Delivery:
    """Outcome of one packet on one link."""

    arrival_ns: int | None  # None: lost on the channel
    reason: str | None = None  # why it was lost ("out_of_range", "dropped", ...)

    @property
    def lost(self) -> bool:
        return self.arrival_ns is None


class ChannelModel(Protocol):
    name: str

    def deliver(self, sender: str, receiver: str, sequence: int, size_bytes: int, send_ns: int, distance_m: float) -> Delivery:
        """Arrival time (or loss) of packet `sequence` from `sender` at `receiver`."""
        ...


@dataclasses.dataclass(frozen=True)
class IdealChannel:
    """No delay, no loss, unlimited range: the profile `none`."""

    name: str = "none"

    def deliver(self, sender: str, receiver: str, sequence: int, size_bytes: int, send_ns: int, distance_m: float) -> Delivery:
        return Delivery(arrival_ns=send_ns)


PROFILES = ("none",)


def make_channel(profile: str, seed: int) -> ChannelModel:
    """The channel model of a run profile."""
    if profile == "none":
        return IdealChannel()
    raise ValueError(f"unknown channel profile {profile!r}; available: {', '.join(PROFILES)}")
