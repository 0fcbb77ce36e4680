"""The receive path: raw packets from Zenoh callbacks -> decoded, counted, channel-delayed inbox.

`accept` runs on Zenoh's threads and never raises: a bad buffer is counted by reason. The
agent's thread asks `wait_for` whether everything its peers announced has arrived (lockstep)
and `drain` for the packets usable at its current time.
"""

from __future__ import annotations

import collections
import dataclasses
import heapq
import threading
import time

import numpy as np

from netem.channel import ChannelModel
from vehicle_agent.codec.packet import ForecastPacket, PacketError, decode_packet


@dataclasses.dataclass(order=True)
class _Pending:
    arrival_ns: int
    sender: str
    sequence: int
    packet: ForecastPacket = dataclasses.field(compare=False)


class Inbox:
    def __init__(self, receiver_id: str, peers: tuple[str, ...], channel: ChannelModel) -> None:
        self.receiver_id = receiver_id
        self.peers = set(peers)
        self.channel = channel
        self._cond = threading.Condition()
        self._pending: list[_Pending] = []
        self._last_sequence: dict[str, int] = {peer: -1 for peer in peers}  # highest seen, delivered or lost
        self.received = 0
        self.received_bytes = 0
        self.rejected: collections.Counter[str] = collections.Counter()
        self.lost_on_channel: collections.Counter[str] = collections.Counter()
        self.received_by_sender: collections.Counter[str] = collections.Counter()

    def accept(self, payload: bytes, send_ns: int, receiver_xy: tuple[float, float]) -> None:
        """Take one raw packet that left its sender at (true) time `send_ns`; never raises."""
        try:
            packet = decode_packet(payload)
        except PacketError as error:
            with self._cond:
                self.rejected[error.reason] += 1
            return
        except Exception:  # a decoder bug must not kill the receive thread
            with self._cond:
                self.rejected["decoder_error"] += 1
            return
        with self._cond:
            if packet.sender_id not in self.peers:
                self.rejected["unknown_sender"] += 1
                return
            if packet.sequence <= self._last_sequence[packet.sender_id]:
                self.rejected["replayed"] += 1
                return
            self._last_sequence[packet.sender_id] = packet.sequence
            self.received += 1
            self.received_bytes += len(payload)
            self.received_by_sender[packet.sender_id] += 1
            sender_xy = np.asarray(packet.sender_pose[:2])
            distance_m = float(np.hypot(*(sender_xy - np.asarray(receiver_xy))))
            delivery = self.channel.deliver(packet.sender_id, self.receiver_id, packet.sequence, len(payload), send_ns, distance_m)
            if delivery.arrival_ns is None:
                self.lost_on_channel[delivery.reason or "lost"] += 1
            else:
                heapq.heappush(self._pending, _Pending(delivery.arrival_ns, packet.sender_id, packet.sequence, packet))
            self._cond.notify_all()

    def wait_for(self, expected_sequence: dict[str, int], timeout_s: float) -> dict[str, int]:
        """Block until every peer's packets up to its announced sequence were seen.

        Returns the peers still missing packets (empty when complete) after at most `timeout_s`.
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                missing = {peer: seq for peer, seq in expected_sequence.items() if peer in self.peers and self._last_sequence[peer] < seq}
                remaining = deadline - time.monotonic()
                if not missing or remaining <= 0:
                    return missing
                self._cond.wait(remaining)

    def drain(self, now_ns: int, announced: dict[str, int] | None = None) -> list[ForecastPacket]:
        """Packets whose emulated arrival is at or before `now_ns`, in arrival order.

        announced: in lockstep, the highest sequence per sender that this tick may use (what the
        tick announced); a faster peer's packet from the current tick stays pending, so what a
        vehicle fuses never depends on OS scheduling.
        """
        usable: list[ForecastPacket] = []
        held: list[_Pending] = []
        with self._cond:
            while self._pending and self._pending[0].arrival_ns <= now_ns:
                item = heapq.heappop(self._pending)
                if announced is not None and item.sequence > announced.get(item.sender, -1):
                    held.append(item)
                else:
                    usable.append(item.packet)
            for item in held:
                heapq.heappush(self._pending, item)
        return usable
