"""The receive path: raw packets from Zenoh callbacks -> verified, counted, channel-delayed inbox.

`accept` runs on Zenoh's threads and never raises: a bad buffer is counted by reason. The
agent's thread asks `wait_for` whether everything its peers announced has arrived (lockstep)
and `drain` for the packets usable when a cycle starts: those that arrived by then.

Checks, in order, each rejection counted under its reason (REJECTION_REASONS):
  on accept   the cheap ones first: the header parses, the sender is a peer (`undecodable`,
              `unknown_schema_version`, `unknown_sender`, ...), its sequence number is above the
              highest seen (`replayed`) and the sender's token bucket has a token (`rate_limited`:
              at most Admission.max_rate_hz packets per second of the receiver's time, bursts of
              Admission.burst); only then the signature (`bad_signature`, the costly step), the
              rest of the decode (`out_of_range`, ...; vehicle_agent.codec) and the sequence again
              under the lock (another thread may have taken it meanwhile). A flood of garbage,
              replays or strangers' packets thus costs a header parse each, and forged packets
              under a peer's name at most its bucket's rate of verifications (they can starve that
              peer's own packets: without a link-layer identity nothing tells them apart);
  on drain    freshness on the receiver's own clock (its estimate of GPS time) when the packet
              becomes usable: older than `max_age_ns` (`stale`), or dated later than
              `future_tolerance_ns` ahead (`future`). The packet's GPS time is its stamp less
              the clock offset its sender states (the sender's estimate).
Every packet that passes accept goes through the channel model, which decides when it becomes
usable or whether it is lost; each outcome is recorded (size, delay or loss reason) for metrics.
"""

from __future__ import annotations

import collections
import dataclasses
import heapq
import threading
import time
from collections.abc import Callable, Mapping

import numpy as np

from netem.channel import ChannelModel
from vehicle_agent.codec.packet import ADMISSION_REASONS, ForecastPacket, PacketError, decode_packet
from vehicle_agent.codec.packet import REASONS as DECODE_REASONS
from vehicle_agent.codec.signing import PacketVerifier

# Every reason the receive path can count, so metrics.json lists them all (zeros included).
REJECTION_REASONS = (
    *DECODE_REASONS,
    *ADMISSION_REASONS,
    "stale",
    "future",
    "decoder_error",
)


@dataclasses.dataclass(frozen=True)
class Freshness:
    """How old, or how far in the future, a packet's GPS time may be when it becomes usable."""

    max_age_ns: int = 1_000_000_000
    future_tolerance_ns: int = 200_000_000

    def __post_init__(self) -> None:
        if self.max_age_ns <= 0 or self.future_tolerance_ns < 0:
            raise ValueError(f"max_age_ns must be positive and future_tolerance_ns >= 0, got {self.max_age_ns}, {self.future_tolerance_ns}")


@dataclasses.dataclass(frozen=True)
class Admission:
    """The per-sender rate limit checked before a signature is verified: a token bucket refilled
    at max_rate_hz per second of the receiver's own time (emulated in lockstep, so a fast
    emulation is no flood), holding at most `burst` tokens. A vehicle broadcasts at 10-20 Hz."""

    max_rate_hz: float = 50.0
    burst: float = 25.0

    def __post_init__(self) -> None:
        if not (self.max_rate_hz > 0 and self.burst >= 1):
            raise ValueError(f"max_rate_hz must be positive and burst >= 1, got {self.max_rate_hz}, {self.burst}")


@dataclasses.dataclass(order=True)
class _Pending:
    arrival_ns: int
    sender: str
    sequence: int
    send_ns: int = dataclasses.field(compare=False)
    log_index: int = dataclasses.field(compare=False)  # its entry in the ChannelLog
    packet: ForecastPacket = dataclasses.field(compare=False)


NOT_USED = -1  # ChannelLog.used_cycle of a packet no cycle used (lost, stale, future, or still pending)


@dataclasses.dataclass
class ChannelLog:
    """One entry per packet that reached the channel model: who sent it, its size, when it left
    and arrived (true GPS time) or why it was lost, and which of the receiver's cycles used it."""

    sender: list[str] = dataclasses.field(default_factory=list)
    sequence: list[int] = dataclasses.field(default_factory=list)
    size_bytes: list[int] = dataclasses.field(default_factory=list)
    send_ns: list[int] = dataclasses.field(default_factory=list)
    arrival_ns: list[int] = dataclasses.field(default_factory=list)  # -1 when lost
    lost_reason: list[str] = dataclasses.field(default_factory=list)  # "" when delivered
    used_cycle: list[int] = dataclasses.field(default_factory=list)  # NOT_USED until a cycle takes it

    def append(self, sender: str, sequence: int, size_bytes: int, send_ns: int, arrival_ns: int | None, reason: str | None) -> int:
        """Log one packet; returns its index."""
        self.sender.append(sender)
        self.sequence.append(int(sequence))
        self.size_bytes.append(size_bytes)
        self.send_ns.append(int(send_ns))
        self.arrival_ns.append(-1 if arrival_ns is None else int(arrival_ns))
        self.lost_reason.append("" if arrival_ns is not None else (reason or "lost"))
        self.used_cycle.append(NOT_USED)
        return len(self.sender) - 1

    @property
    def delay_ns(self) -> list[int]:
        """Per packet, arrival - send (-1 where lost)."""
        return [-1 if arrival < 0 else arrival - send for send, arrival in zip(self.send_ns, self.arrival_ns, strict=True)]

    def arrays(self) -> dict[str, np.ndarray]:
        """Columns for the agent's final record (the launcher pools them over the run)."""
        return {
            "channel_size_bytes": np.asarray(self.size_bytes, dtype=np.int32),
            "channel_delay_ms": np.asarray(self.delay_ns, dtype=np.float64) / 1e6,  # -1e-6 where lost
            "channel_dropped": np.asarray([reason == "dropped" for reason in self.lost_reason], dtype=bool),
            "channel_out_of_range": np.asarray([reason == "out_of_range" for reason in self.lost_reason], dtype=bool),
            "channel_sender": np.asarray(self.sender, dtype=np.str_),
            "channel_sequence": np.asarray(self.sequence, dtype=np.int64),
            "channel_send_gps_ns": np.asarray(self.send_ns, dtype=np.int64),
            "channel_arrival_gps_ns": np.asarray(self.arrival_ns, dtype=np.int64),
            "channel_used_cycle": np.asarray(self.used_cycle, dtype=np.int32),
        }

    def delay_percentiles_ms(self) -> tuple[float, float]:
        delays = np.asarray(self.delay_ns, dtype=np.float64)
        delays = delays[delays >= 0] / 1e6
        if not delays.size:
            return 0.0, 0.0
        p50, p95 = np.percentile(delays, [50, 95])
        return float(p50), float(p95)


class Inbox:
    def __init__(
        self,
        receiver_id: str,
        peers: tuple[str, ...],
        channel: ChannelModel,
        verifier: PacketVerifier | None = None,
        freshness: Freshness = Freshness(),
        admission: Admission = Admission(),
        known_sender: Callable[[str], bool] | None = None,
    ) -> None:
        """verifier: the peers' public keys; None accepts unsigned packets (unit tests and tools
        only: the agent always passes one). known_sender: whether a peer's packets are taken now
        (the agent's: it is, or was, alive); default: every peer."""
        self.receiver_id = receiver_id
        self.peers = set(peers)
        self.known_sender = known_sender
        self.heard_from_ns: int | None = None  # packets sent before this (true GPS ns) are not taken: `before_join`
        self.channel = channel
        self.verifier = verifier
        self.freshness = freshness
        self.admission = admission
        self._tokens: dict[str, tuple[float, int]] = {}  # per sender: (tokens, at receiver time ns)
        self._cond = threading.Condition()
        self._pending: list[_Pending] = []
        self._last_sequence: dict[str, int] = {peer: -1 for peer in peers}  # highest seen, delivered or lost
        self.received = 0
        self.received_bytes = 0
        self.rejected: collections.Counter[str] = collections.Counter()
        self.lost_on_channel: collections.Counter[str] = collections.Counter()
        self.received_by_sender: collections.Counter[str] = collections.Counter()
        self.channel_log = ChannelLog()
        self.closed = False  # after close(): the agent's final statistics are being read
        self.after_close = 0  # packets that arrived after it (beyond the receiver's run)
        # the pose of each peer in its latest packet a cycle used (deterministic: never one still in flight)
        self.peer_xy: dict[str, tuple[float, float]] = {}

    def accept(
        self,
        payload: bytes,
        send_ns: int,
        receiver_xy: tuple[float, float] | Callable[[int], tuple[float, float]],
        received_ns: int | None = None,
        now_ns: int | None = None,
    ) -> None:
        """Take one raw packet that left its sender at (true) time `send_ns`; never raises.

        receiver_xy: where the receiver was then, or a function of send_ns that tells it (asked
        only for a packet that passed every check). received_ns: in realtime, when it really
        arrived: it is usable from the later of that and the channel model's arrival time (the
        real link's own delay is never hidden). now_ns: the receiver's time, for the rate limit
        (default: received_ns, else send_ns).
        """
        if self.closed:
            with self._cond:
                self.after_close += 1
            return
        if self.heard_from_ns is not None and send_ns < self.heard_from_ns:
            # sent long before the receiver joined: no cycle of it can use the packet, and a
            # backlog taken at the receiver's time before its first cycle would exhaust the rate limit
            with self._cond:
                self.rejected["before_join"] += 1
            return
        admission_ns = now_ns if now_ns is not None else (received_ns if received_ns is not None else send_ns)
        try:
            packet = decode_packet(payload, self.verifier, lambda sender, sequence: self._admit(sender, sequence, admission_ns))
        except PacketError as error:
            with self._cond:
                self.rejected[error.reason] += 1
            return
        except Exception:  # noqa: BLE001 -- a decoder bug must not kill the receive thread
            with self._cond:
                self.rejected["decoder_error"] += 1
            return
        with self._cond:
            if self.closed:
                self.after_close += 1
                return
            if packet.sender_id not in self.peers or (self.known_sender is not None and not self.known_sender(packet.sender_id)):
                self.rejected["unknown_sender"] += 1
                return
            if packet.sequence <= self._last_sequence[packet.sender_id]:
                self.rejected["replayed"] += 1
                return
            self._last_sequence[packet.sender_id] = packet.sequence
            self.received += 1
            self.received_bytes += len(payload)
            self.received_by_sender[packet.sender_id] += 1
            sender_xy = (float(packet.sender_pose[0]), float(packet.sender_pose[1]))
            if callable(receiver_xy):
                receiver_xy = receiver_xy(send_ns)
            distance_m = float(np.hypot(sender_xy[0] - receiver_xy[0], sender_xy[1] - receiver_xy[1]))
            delivery = self.channel.deliver(packet.sender_id, self.receiver_id, packet.sequence, len(payload), send_ns, distance_m)
            if delivery.arrival_ns is None:
                self.lost_on_channel[delivery.reason or "lost"] += 1
                self.channel_log.append(packet.sender_id, packet.sequence, len(payload), send_ns, None, delivery.reason)
            else:
                arrival_ns = delivery.arrival_ns if received_ns is None else max(delivery.arrival_ns, received_ns)
                index = self.channel_log.append(packet.sender_id, packet.sequence, len(payload), send_ns, arrival_ns, None)
                heapq.heappush(self._pending, _Pending(arrival_ns, packet.sender_id, packet.sequence, send_ns, index, packet))
            self._cond.notify_all()

    def close(self) -> None:
        """Take no more packets (counted in after_close): from here on the logs and counters are
        fixed, so the final record can read them while Zenoh's threads still deliver."""
        with self._cond:
            self.closed = True

    def _admit(self, sender: str, sequence: int, now_ns: int) -> str | None:
        """The cheap checks before the signature: a sequence above the highest seen, and a token."""
        with self._cond:
            if sender in self._last_sequence and sequence <= self._last_sequence[sender]:
                return "replayed"
            rate, burst = self.admission.max_rate_hz, self.admission.burst
            tokens, at_ns = self._tokens.get(sender, (burst, now_ns))
            tokens = min(burst, tokens + max(now_ns - at_ns, 0) * 1e-9 * rate)
            if tokens < 1.0:
                self._tokens[sender] = (tokens, max(at_ns, now_ns))
                return "rate_limited"
            self._tokens[sender] = (tokens - 1.0, max(at_ns, now_ns))
            return None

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

    def drain(
        self, now_ns: int, estimated_now_ns: int | None = None, cycle: int = NOT_USED, max_sequence: Mapping[str, int] | None = None
    ) -> list[ForecastPacket]:
        """Fresh packets that arrived at or before `now_ns` (true GPS time: the channel model's
        clock), in arrival order; `cycle` (the receiver's) is logged as the one that used them.

        max_sequence (lockstep: the announced sequences): a packet of a sender numbered above its
        entry is held back. For a live sender that changes nothing (every packet usable at now_ns
        was announced); for one that died, only what it announced counts, whatever happened to
        reach this receiver before it died.

        A packet sent at now_ns itself (no latency, no delay) is left for the next cycle: a cycle
        reads its inbox when it starts, so what a cycle starting at the same instant sends is
        never usable in it. Freshness is judged on the receiver's own clock: `estimated_now_ns` is
        its estimate of GPS time (default: now_ns), the packet's its stamp less its stated offset.
        """
        usable: list[ForecastPacket] = []
        held: list[_Pending] = []
        estimated_ns = now_ns if estimated_now_ns is None else estimated_now_ns
        max_age_ns, tolerance_ns = self.freshness.max_age_ns, self.freshness.future_tolerance_ns
        with self._cond:
            while self._pending and self._pending[0].arrival_ns <= now_ns:
                item = heapq.heappop(self._pending)
                if item.send_ns >= now_ns or (max_sequence is not None and item.sequence > max_sequence.get(item.sender, item.sequence)):
                    held.append(item)
                    continue
                packet_gps_ns = item.packet.gps_send_time_ns - item.packet.clock_offset_ns
                if estimated_ns - packet_gps_ns > max_age_ns:
                    self.rejected["stale"] += 1
                elif packet_gps_ns - estimated_ns > tolerance_ns:
                    self.rejected["future"] += 1
                else:
                    usable.append(item.packet)
                    self.channel_log.used_cycle[item.log_index] = cycle
                    pose = item.packet.sender_pose
                    self.peer_xy[item.sender] = (float(pose[0]), float(pose[1]))
            for item in held:
                heapq.heappush(self._pending, item)
        return usable

    def rejected_by_reason(self) -> dict[str, int]:
        """Every reason with its count, zeros included (unexpected reasons appended)."""
        with self._cond:
            counts = {reason: int(self.rejected.get(reason, 0)) for reason in REJECTION_REASONS}
            counts |= {reason: int(n) for reason, n in self.rejected.items() if reason not in counts}
        return counts
