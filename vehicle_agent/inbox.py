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
              under the lock (another thread may have taken it meanwhile). With certificates
              (vehicle_agent/codec/certificates.py) the certificate lookup comes between admission
              and signature: a cached digest is a dict lookup; an unknown one holds the packet
              (at most MAX_HELD_PER_SENDER a sender) while the sender's certificate is fetched
              (`fetch_certificate`, asynchronous, at most Admission.fetch_rate_hz a sender), and a
              held packet counts as not yet received (`wait_for`) until it is verified; the
              fetch's outcome lets it through or counts it (`unknown_certificate`,
              `revoked_certificate`, ...). The sender, sequence and digest of a well-formed signed
              packet are first read with a few struct calls (codec.packet.peek_admission): a
              replayed or rate-limited one is counted without any decode. A flood of garbage,
              replays or strangers' packets thus costs a header parse each, and forged packets
              under a peer's name at most its bucket's rate of verifications (they can starve that
              peer's own packets: without a link-layer identity nothing tells them apart);
  on arrival  (realtime) a peer's packet on its own key whose peeked header is already older
              than `max_age_ns` on the receiver's clock is counted `stale` before the rest of the
              checks below: a receiver that fell behind (a saturated machine) sheds its backlog at
              a header parse a packet, and so does a replay of an old packet;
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
from vehicle_agent.codec.certificates import CertificateStore
from vehicle_agent.codec.packet import (
    ADMISSION_REASONS,
    CertificateKey,
    CertificateUnknown,
    ForecastPacket,
    PacketError,
    PeekedHeader,
    decode_packet,
    peek_admission,
)
from vehicle_agent.codec.packet import REASONS as DECODE_REASONS
from vehicle_agent.codec.signing import PacketKey, PacketVerifier
from vehicle_agent.config import SEQUENCE_INCARNATION_SHIFT

# Every reason the receive path can count, so metrics.json lists them all (zeros included).
REJECTION_REASONS = (
    *DECODE_REASONS,  # the certificate reasons included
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
    # certificate fetches for unknown digests, per sender: a flood of random digests asks little
    fetch_rate_hz: float = 0.5
    fetch_burst: float = 2.0

    def __post_init__(self) -> None:
        if not (self.max_rate_hz > 0 and self.burst >= 1):
            raise ValueError(f"max_rate_hz must be positive and burst >= 1, got {self.max_rate_hz}, {self.burst}")
        if not (self.fetch_rate_hz > 0 and self.fetch_burst >= 1):
            raise ValueError(f"fetch_rate_hz must be positive and fetch_burst >= 1, got {self.fetch_rate_hz}, {self.fetch_burst}")


MAX_HELD_PER_SENDER = 32  # packets held per sender while its certificate is fetched
MAX_SHED_TRACKED = 1024  # per sender, the sequences shed as stale remembered for the gap count


@dataclasses.dataclass(frozen=True)
class _Held:
    """A packet waiting for its sender's certificate, with what accept() was given."""

    payload: bytes
    send_ns: int
    receiver_xy: tuple[float, float] | Callable[[int], tuple[float, float]]
    received_ns: int | None
    now_ns: int
    sequence: int  # the header's: held at most once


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
        certificates: CertificateStore | None = None,
    ) -> None:
        """verifier: the peers' public keys; None accepts unsigned packets (unit tests and tools
        only: the agent passes `certificates` instead). known_sender: whether a peer's packets are
        taken now (the agent's: it is, or was, alive); default: every peer. certificates: the
        receiver's certificate store; the agent then sets `fetch_certificate` and reports fetches
        to certificate_fetched."""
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
        self._first_sequence: dict[str, int] = {}  # the first taken of the sender's current life (sequence gaps)
        self._shed_sequence: dict[str, int] = {}  # highest shed as stale on arrival, unverified (_shed_stale)
        self._shed_above: dict[str, set[int]] = {}  # shed sequences above the sender's highest passed: not gaps
        self.received = 0
        self.received_bytes = 0
        self.sequence_gaps = 0  # peers' sequence numbers skipped (see accept): packets that never arrived
        self.rejected: collections.Counter[str] = collections.Counter()
        self.lost_on_channel: collections.Counter[str] = collections.Counter()
        self.received_by_sender: collections.Counter[str] = collections.Counter()
        self.channel_log = ChannelLog()
        self.closed = False  # after close(): the agent's final statistics are being read
        self.after_close = 0  # packets that arrived after it (beyond the receiver's run)
        # the pose of each peer in its latest packet a cycle used (deterministic: never one still in flight)
        self.peer_xy: dict[str, tuple[float, float]] = {}
        self.certificates = certificates
        # asks for a sender's certificate; must not block (the agent's fetcher answers certificate_fetched)
        self.fetch_certificate: Callable[[str], None] | None = None
        self._held: dict[str, list[_Held]] = {}
        self._fetching: set[str] = set()
        self._held_sequences: dict[str, set[int]] = {}  # per sender, the sequences now held (each at most once)
        self._fetch_tokens: dict[str, tuple[float, int]] = {}
        self.certificate_counters: collections.Counter[str] = collections.Counter()  # fetches asked, answered, failed
        # peers revoked as vehicles: none of their packets can pass, so wait_for does not wait on them
        self._revoked_peers = frozenset() if certificates is None else self.peers & certificates.revoked_vehicles

    def accept(
        self,
        payload: bytes,
        send_ns: int,
        receiver_xy: tuple[float, float] | Callable[[int], tuple[float, float]],
        received_ns: int | None = None,
        now_ns: int | None = None,
        key_sender: str | None = None,
        estimated_now_ns: int | None = None,
    ) -> None:
        """Take one raw packet that left its sender at (true) time `send_ns`; never raises.

        receiver_xy: where the receiver was then, or a function of send_ns that tells it (asked
        only for a packet that passed every check). received_ns: in realtime, when it really
        arrived: it is usable from the later of that and the channel model's arrival time (the
        real link's own delay is never hidden). now_ns: the receiver's time, for the rate limit
        and the certificates' validity (default: received_ns, else send_ns). key_sender: the
        vehicle the packet's Zenoh key names (v2v/<run>/pred/<vehicle>); a header naming another
        sender is refused as wrong_key before it touches that sender's rate limit.
        estimated_now_ns: in realtime, the receiver's estimate of GPS time as the packet arrives.
        A packet its header dates more than max_age_ns before it is stale for every later cycle
        (drain's rule; the estimate only grows, but for a sync update's step of at most the sync
        error, milliseconds against max_age's second): it is counted as `stale` on its peeked header,
        before any verification, so that a receiver that fell behind catches up at ~2 us a
        packet instead of verifying and decoding a backlog no cycle can use.
        """
        self._accept(
            payload, send_ns, receiver_xy, received_ns, now_ns, held=False, key_sender=key_sender, estimated_now_ns=estimated_now_ns
        )

    def _accept(
        self,
        payload: bytes,
        send_ns: int,
        receiver_xy: tuple[float, float] | Callable[[int], tuple[float, float]],
        received_ns: int | None,
        now_ns: int | None,
        held: bool,
        key_sender: str | None = None,
        estimated_now_ns: int | None = None,
    ) -> None:
        """accept(); `held`: a packet that was held for its certificate (admitted already, not held again)."""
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
        admit: Callable[[str, int], str | None] | None = None
        if not held:
            # a replay or a flood is refused on a struct-read of the header (~1.5 us), before any
            # decode (~20 us); what the peek cannot read, the full decode checks and names
            peeked = peek_admission(payload)
            if peeked is not None and self._admissible(peeked.sender_id):
                if self._peeked_refusal(payload, peeked, send_ns, receiver_xy, received_ns, admission_ns, key_sender, estimated_now_ns):
                    return
            else:
                admit = lambda sender, sequence: self._admit(sender, sequence, admission_ns, key_sender)
        try:
            packet = decode_packet(payload, self.verifier, admit, self._certificate_key(admission_ns))
        except CertificateUnknown as error:
            refused = (
                "unknown_certificate"
                if held
                else self._hold(error, _Held(payload, send_ns, receiver_xy, received_ns, admission_ns, error.sequence))
            )
            if refused is not None:
                with self._cond:
                    self.rejected[refused] += 1
            return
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
            # a packet released from the hold may be older than one of its sender's that passed
            # meanwhile: it was admitted (above the highest then) and is delivered once
            released = held and packet.sequence in self._held_sequences.get(packet.sender_id, ())
            if packet.sequence <= self._last_sequence[packet.sender_id] and not released:
                self.rejected["replayed"] += 1
                return
            last = self._last_sequence[packet.sender_id]
            shed = self._shed_above.pop(packet.sender_id, set())  # arrived and shed as stale: no gaps
            if later := {q for q in shed if q > packet.sequence}:
                self._shed_above[packet.sender_id] = later
            if last >= 0 and packet.sequence >> SEQUENCE_INCARNATION_SHIFT == last >> SEQUENCE_INCARNATION_SHIFT:
                # numbers skipped within one life: packets that never got this far (lost on the way,
                # dropped at a full link queue in realtime, cut by the router's sender cap, refused
                # before the replay check); one released
                # from the hold below the highest was one of them, unless it is below the first
                # this receiver took of that life (numbers before it were never counted)
                if packet.sequence > last:
                    self.sequence_gaps += packet.sequence - last - 1 - sum(1 for q in shed if last < q < packet.sequence)
                elif packet.sequence > self._first_sequence[packet.sender_id]:
                    self.sequence_gaps -= 1
            elif last < 0 or packet.sequence > last:  # the first packet of a sender's life
                self._first_sequence[packet.sender_id] = packet.sequence
            self._last_sequence[packet.sender_id] = max(packet.sequence, last)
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
        fixed, so the final record can read them while Zenoh's threads still deliver. Packets
        still held for a certificate are counted as unknown_certificate."""
        with self._cond:
            self.closed = True
            still_held = sum(len(items) for items in self._held.values())
            if still_held:
                self.rejected["unknown_certificate"] += still_held
            self._held.clear()
            self._held_sequences.clear()

    # --- certificates ---------------------------------------------------------------------------

    def _certificate_key(self, now_ns: int) -> CertificateKey | None:
        store = self.certificates
        if store is None:
            return None

        def key_of(sender: str, digest: int) -> PacketKey | str:
            if sender not in self.peers:  # before any certificate work: strangers are never fetched
                return "unknown_sender"
            with self._cond:
                return store.lookup(sender, digest, now_ns)

        return key_of

    def _hold(self, unknown: CertificateUnknown, item: _Held) -> str | None:
        """Keep a packet whose certificate is unknown while the sender's certificate is fetched;
        None when held, else the reason to count it under: unknown_certificate (no fetcher,
        fetches over the sender's budget, hold full) or replayed (that sequence is held already)."""
        sender, ask = unknown.sender_id, False
        with self._cond:
            if self.closed or self.fetch_certificate is None:
                return "unknown_certificate"
            sequences = self._held_sequences.setdefault(sender, set())
            if unknown.sequence in sequences:
                return "replayed"
            if sender not in self._fetching:
                if not self._start_fetch(sender, item.now_ns):
                    return "unknown_certificate"
                ask = True
            held = self._held.setdefault(sender, [])
            if len(held) >= MAX_HELD_PER_SENDER:
                self.certificate_counters["hold_full"] += 1
                return "unknown_certificate"
            held.append(item)
            sequences.add(unknown.sequence)
            self.certificate_counters["held"] += 1
        if ask:
            self.fetch_certificate(sender)
        return None

    def _start_fetch(self, sender: str, now_ns: int) -> bool:
        """Under the lock: take one of the sender's fetch tokens and mark its fetch under way;
        False (counted fetch_rate_limited) when its budget is spent."""
        rate, burst = self.admission.fetch_rate_hz, self.admission.fetch_burst
        tokens, at_ns = self._fetch_tokens.get(sender, (burst, now_ns))
        tokens = min(burst, tokens + max(now_ns - at_ns, 0) * 1e-9 * rate)
        if tokens < 1.0:
            self._fetch_tokens[sender] = (tokens, max(at_ns, now_ns))
            self.certificate_counters["fetch_rate_limited"] += 1
            return False
        self._fetch_tokens[sender] = (tokens - 1.0, max(at_ns, now_ns))
        self._fetching.add(sender)
        self.certificate_counters["fetches"] += 1
        return True

    def prefetch_certificate(self, sender: str, now_ns: int) -> None:
        """Ask for a peer's certificate as soon as it appears (the agent calls this on its alive
        token), not at its first packet: in a large fleet whose machine is saturated once the
        clock runs, a fetch then takes seconds, and the packets held meanwhile overflow the hold.
        Under the same per-sender fetch budget as a fetch a packet starts; nothing for a stranger,
        a revoked vehicle, one whose fetch is under way or whose certificate is cached (a new
        certificate, a restarted vehicle's, is fetched when a packet names it)."""
        with self._cond:
            if self.closed or self.fetch_certificate is None or self.certificates is None or sender not in self.peers:
                return
            if sender in self._revoked_peers or sender in self._fetching or self.certificates.has_vehicle(sender):
                return
            if not self._start_fetch(sender, now_ns):
                return
        self.fetch_certificate(sender)

    def certificate_fetched(self, sender: str, encoded: bytes | None, now_ns: int | None = None) -> None:
        """The answer to fetch_certificate(sender): its certificate's bytes, or None (no answer in
        time). A valid certificate is cached; then the sender's held packets go through the rest
        of the checks (those naming another digest count as unknown_certificate). now_ns: in
        realtime, the receiver's time now (a held packet is not usable before it was verified)."""
        with self._cond:
            if encoded is None:
                self.certificate_counters["fetch_failed"] += 1
            elif self.certificates is not None:
                _, reason = self.certificates.add(sender, encoded)
                self.certificate_counters["fetched" if reason is None else f"fetched_{reason}"] += 1
        # what is held for this sender meanwhile (the fetch is still its) goes through the same way
        while True:
            with self._cond:
                held = self._held.pop(sender, [])
                if not held:
                    self._fetching.discard(sender)
                    self._cond.notify_all()
                    return
            for item in held:
                received_ns = item.received_ns if item.received_ns is None or now_ns is None else max(item.received_ns, now_ns)
                self._accept(item.payload, item.send_ns, item.receiver_xy, received_ns, item.now_ns, held=True)
                with self._cond:
                    self._held_sequences.get(sender, set()).discard(item.sequence)

    def certificate_summary(self) -> dict[str, int]:
        """Counters for metrics.json: fetches asked, answered with a valid certificate (fetched) or
        a refused one (fetched_<reason>), unanswered (fetch_failed) or not asked for the sender's
        fetch budget (fetch_rate_limited); packets held for a fetch, or not held for a full hold;
        certificates cached, and refused by reason. How many packets were held depends on how fast
        the fetches were answered; what was finally received (and so any fused result) does not."""
        with self._cond:
            counters = {
                key: int(self.certificate_counters.get(key, 0))
                for key in ("fetches", "fetched", "fetch_failed", "fetch_rate_limited", "held", "hold_full")
            }
            counters |= {key: int(n) for key, n in self.certificate_counters.items() if key not in counters}  # fetched_<reason>
            if self.certificates is not None:
                counters |= self.certificates.counters()
        return counters

    def _peeked_refusal(
        self,
        payload: bytes,
        peeked: PeekedHeader,
        send_ns: int,
        receiver_xy: tuple[float, float] | Callable[[int], tuple[float, float]],
        received_ns: int | None,
        admission_ns: int,
        key_sender: str | None,
        estimated_now_ns: int | None,
    ) -> bool:
        """The checks before the decode, on a peeked header: True when the packet was refused
        (counted) or held for its certificate. The key it came on first, then (realtime) whether
        it is stale on arrival (accept's estimated_now_ns). With certificates, a dict lookup of the digest
        comes before the sender's rate limit, so packets under a revoked, foreign or expired
        certificate, or an unknown one (held, within the fetch budget), take none of the
        sender's tokens: only packets under its valid certificate do, up to the signature."""
        sender, sequence, digest = peeked.sender_id, peeked.sequence, peeked.certificate_digest
        refused: str | None = None
        if key_sender is not None and sender != key_sender:
            refused = "wrong_key"
        elif estimated_now_ns is not None and estimated_now_ns - peeked.gps_ns > self.freshness.max_age_ns:
            self._shed_stale(sender, sequence)
            return True
        elif self.certificates is not None:
            with self._cond:
                key = self.certificates.lookup(sender, digest, admission_ns)
            if key == "unknown_certificate":
                with self._cond:
                    replayed = sequence <= self._last_sequence.get(sender, -1)
                if replayed:
                    refused = "replayed"
                else:
                    unknown = CertificateUnknown(sender, digest, sequence)
                    refused = self._hold(unknown, _Held(payload, send_ns, receiver_xy, received_ns, admission_ns, sequence))
                    if refused is None:
                        return True  # held until the fetch answers
            elif isinstance(key, str):
                refused = key
        if refused is None:
            refused = self._admit(sender, sequence, admission_ns)
        if refused is None:
            return False
        with self._cond:
            self.rejected[refused] += 1
        return True

    def _shed_stale(self, sender: str, sequence: int) -> None:
        """A packet stale on arrival, refused on its unverified header (accept's estimated_now_ns).
        Its sequence is kept apart from the replay check's (an unverified number must never refuse
        a genuine packet): only wait_for reads it, so that a stop does not wait for packets that
        arrived and were shed. A forged one can at most end that wait early."""
        with self._cond:
            self.rejected["stale"] += 1
            if sender in self.peers:
                self._shed_sequence[sender] = max(sequence, self._shed_sequence.get(sender, -1))
                above = self._shed_above.setdefault(sender, set())
                if sequence > self._last_sequence[sender] and len(above) < MAX_SHED_TRACKED:
                    above.add(sequence)
                self._cond.notify_all()

    def _admissible(self, sender: str) -> bool:
        """Whether decode_packet would reach its admission check for a signed packet of `sender`
        (so the peeked header may be admitted in its place): a peer, with certificates or a
        verifier; anyone without either (tools)."""
        if self.certificates is not None:
            return sender in self.peers
        return self.verifier is None or self.verifier.knows(sender)

    def _admit(self, sender: str, sequence: int, now_ns: int, key_sender: str | None = None) -> str | None:
        """The cheap checks before the signature: the sender its key names, a sequence above the
        highest seen, and a token."""
        with self._cond:
            if self.certificates is not None and sender not in self.peers:  # no per-sender state for strangers
                return "unknown_sender"
            if key_sender is not None and sender != key_sender:
                return "wrong_key"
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
        """Block until every peer's packets up to its announced sequence were seen (taken, lost on
        the channel, or shed as stale on arrival).

        Returns the peers still missing packets (empty when complete) after at most `timeout_s`.
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                missing = {
                    peer: seq
                    for peer, seq in expected_sequence.items()
                    if peer in self.peers
                    and peer not in self._revoked_peers
                    and (
                        max(self._last_sequence[peer], self._shed_sequence.get(peer, -1)) < seq
                        or any(held <= seq for held in self._held_sequences.get(peer, ()))
                    )
                }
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
