"""The agent process: the vehicle's stack wired to Zenoh, in lockstep or realtime mode.

Lifecycle: declare subscribers (and the queryable serving the vehicle's certificate; a peer's
certificate is fetched when its alive token appears, or when a packet names an unknown one) -> liveliness `alive/<id>` -> wait
until the collector is alive and the compiled kernels are loaded -> liveliness `ready/<id>` ->
obey the launcher's clock (ticks in lockstep, one start message in realtime) -> on stop, send the
final statistics to the collector and close. Any failure is logged, reported on the ack key and ends the process non-zero.

Peers come and go (launcher/lifetimes.py): an agent learns who is there from the `alive`
liveliness tokens (with history), never from a list fixed at start. `_sender_known` is the one
place that decides whether a packet's sender is taken: a vehicle of the run (its key is in the
config) whose alive token this agent has seen, now or earlier. A peer that left sends nothing
more; its S nodes expire as Algorithm 2 says (collaboration counter `s_nodes_expired`).
"""

from __future__ import annotations

import dataclasses
import os
import queue
import resource
import struct
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from netem.channel import make_channel
from vehicle_agent import compiled
from vehicle_agent.clock import RateGate, SendSpacing
from vehicle_agent.codec.certificates import Certificate, CertificateError, CertificateStore, certificate_from_hex, digest_from_hex
from vehicle_agent.codec.packet import CLOCK_STD_UNKNOWN, ForecastPacket, encode_within_budget
from vehicle_agent.codec.priority import LeftOutTracker, priority_order
from vehicle_agent.codec.signing import PacketSigner, key_from_hex
from vehicle_agent.collaboration.layer import CollaborationLayer, CollaborativeOutput
from vehicle_agent.config import SEQUENCE_INCARNATION_SHIFT, AgentConfig, RunMode
from vehicle_agent.inbox import Freshness, Inbox
from vehicle_agent.peer_watch import PeerWatch
from vehicle_agent.perception.tracker import TrackBank
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.process import log
from vehicle_agent.scenario.model import Scenario
from vehicle_agent.schedule import NO_NEXT_DUE_NS, capture_times_ns, deadline_summary
from vehicle_agent.stack import StackOutput, VehicleStack
from vehicle_agent.transport.certificate_exchange import CertificateFetcher, CertificateServer
from vehicle_agent.transport.keys import COLLECTOR_NAME, RunKeys
from vehicle_agent.transport.messages import (
    STAGE_COLLABORATE,
    STAGE_TICK,
    Ack,
    AgentEvent,
    Collaborate,
    ControlMessage,
    DoneRecord,
    Failed,
    Finished,
    ForecastRecord,
    Receipt,
    Start,
    Stop,
    Tick,
    decode_control,
    decode_message,
    encode_message,
    json_fields,
)
from vehicle_agent.transport.outbox import RecordOutbox
from vehicle_agent.transport.session import SEND_SPACING_FACTOR, client_config

_SEND_TIME = struct.Struct("<q")  # true GPS send time, carried beside the packet for the channel model
STARTUP_TIMEOUT_S = 30.0
DONE_RESEND_S = 1.0  # resend the final record until the collector confirms it
DONE_TIMEOUT_S = 10.0


class AgentFailure(RuntimeError):
    pass


@dataclasses.dataclass
class AgentStats:
    sent: int = 0
    sent_bytes: list[int] = dataclasses.field(default_factory=list)
    sent_targets: list[int] = dataclasses.field(default_factory=list)  # targets that went out, per broadcast
    left_out_targets: int = 0  # targets the packet budget kept out of a broadcast (summed)
    budget_limited: int = 0  # broadcasts whose targets did not all fit
    spaced_sends: int = 0  # realtime: sends held back to keep the spacing a router's sender cap needs
    individual_runtime_s: list[float] = dataclasses.field(default_factory=list)
    collaborative_runtime_s: list[float] = dataclasses.field(default_factory=list)  # local stack + collaboration layer
    collaborative_kernel_wait_s: list[float] = dataclasses.field(default_factory=list)  # of it: waiting for the kernels to load
    tick_runtime_s: list[float] = dataclasses.field(default_factory=list)  # whole tick, I/O included
    peer_wait_s: list[float] = dataclasses.field(default_factory=list)  # lockstep: waiting for announced packets
    forecast_records: int = 0
    shares_usable: int = 0
    callback_errors: int = 0
    stale_fused: int = 0  # packets older than link.max_packet_age_s that reached fusion (PeerWatch): never expected

    def to_json(self, inbox: Inbox, cycle_start_ns: list[int]) -> dict[str, Any]:
        """cycle_start_ns: when each of the vehicle's cycles started (GPS ns), for the packets' age at use."""
        individual = np.asarray(self.individual_runtime_s) * 1e3
        collaborative = np.asarray(self.collaborative_runtime_s) * 1e3
        tick = np.asarray(self.tick_runtime_s) * 1e3
        delay_p50, delay_p95 = inbox.channel_log.delay_percentiles_ms()
        # from leaving the sender to the start of the receiver's cycle that used it: delay + wait for that cycle
        log = inbox.channel_log
        used = np.asarray(log.used_cycle, dtype=np.int64)
        starts = np.asarray(cycle_start_ns, dtype=np.int64)
        rows = (used >= 0) & (used < starts.size)
        age_ms = (starts[used[rows]] - np.asarray(log.send_ns, dtype=np.int64)[rows]) / 1e6
        return {
            "packets": {
                "sent": self.sent,
                "received": inbox.received,
                "bytes_mean": float(np.mean(self.sent_bytes)) if self.sent_bytes else 0.0,
                "bytes_max": int(max(self.sent_bytes, default=0)),
                "targets_mean": float(np.mean(self.sent_targets)) if self.sent_targets else 0.0,
                "received_by_sender": dict(inbox.received_by_sender),
                "sequence_gaps": inbox.sequence_gaps,  # peers' packets that never reached the replay check
                "received_after_stop": inbox.after_close,  # arrived once the final record was being made: not used
                "rejected": inbox.rejected_by_reason(),
                "lost_on_channel": dict(inbox.lost_on_channel),
                "dropped": int(inbox.lost_on_channel.get("dropped", 0)),
                "out_of_range": int(inbox.lost_on_channel.get("out_of_range", 0)),
                "delay_ms_p50": delay_p50,
                "delay_ms_p95": delay_p95,
                "age_at_use_ms_p50": _percentile(age_ms, 50),
                "age_at_use_ms_p95": _percentile(age_ms, 95),
                "left_out_targets": self.left_out_targets,
                "budget_limited": self.budget_limited,
                "spaced_sends": self.spaced_sends,
                "usable": self.shares_usable,
                "stale_fused": self.stale_fused,
                "certificates": inbox.certificate_summary(),  # peers' certificates fetched, cached, refused
            },
            "runtime_ms": {
                "individual_p50": _percentile(individual, 50),
                "individual_p95": _percentile(individual, 95),
                "collaborative_p50": _percentile(collaborative, 50),
                "collaborative_p95": _percentile(collaborative, 95),
                "tick_p50": _percentile(tick, 50),
                "tick_p95": _percentile(tick, 95),
                "peer_wait_p50": _percentile(np.asarray(self.peer_wait_s) * 1e3, 50),
            },
            "callback_errors": self.callback_errors,
        }


def own_certificate(config: AgentConfig, signer: PacketSigner) -> tuple[Certificate, CertificateStore]:
    """The vehicle's certificate (checked: its own, of its signing key) and its receiver-side
    store (the authority's public key and the revocation list; an empty cache)."""
    link = config.link
    if link.certificate_hex is None or link.authority_public_key_hex is None:
        raise AgentFailure(
            f"vehicle {config.vehicle_id!r} has no certificate or authority key (link.certificate_hex, "
            "link.authority_public_key_hex); the launcher issues them"
        )
    try:
        certificate = certificate_from_hex(link.certificate_hex)
    except CertificateError as error:
        raise AgentFailure(f"vehicle {config.vehicle_id!r}: link.certificate_hex: {error}") from None
    if certificate.vehicle_id != config.vehicle_id or certificate.public_key != signer.public_key_bytes:
        raise AgentFailure(f"vehicle {config.vehicle_id!r}: its certificate is not of its own id and signing key")
    authority = key_from_hex(link.authority_public_key_hex)
    if CertificateStore(authority).add(config.vehicle_id, certificate.encode())[1] is not None:  # (revoked or not)
        raise AgentFailure(f"vehicle {config.vehicle_id!r}: its certificate is not signed by the run's authority")
    revoked = [digest_from_hex(digest) for digest in link.revoked_certificates]
    return certificate, CertificateStore(authority, link.revoked_vehicles, revoked)


def peak_rss_mb() -> float:
    """This process's own peak resident set size so far, in MB.

    Linux's VmHWM, not ru_maxrss: ru_maxrss keeps the high-water mark of the process before its
    exec, so an agent the launcher forked reported the launcher's footprint (every agent of a run
    the same ~280 MB, whatever it imported). ru_maxrss (KiB on Linux) where /proc is not there."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def cpu_seconds() -> float:
    """User + system CPU time of this process so far (all its threads, Zenoh's included)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _percentile(values_ms: np.ndarray, q: float) -> float:
    return float(np.percentile(values_ms, q)) if values_ms.size else 0.0


class AgentRuntime:
    def __init__(self, config: AgentConfig) -> None:
        self.config = config
        self.keys = RunKeys(config.run_id)
        self.scenario = Scenario.load(Path(config.scenario_path))
        self.stack = VehicleStack(config, self.scenario)
        link = config.link
        if link.signing_key_hex is None:
            raise AgentFailure(
                f"vehicle {config.vehicle_id!r} has no signing key (link.signing_key_hex); the launcher sets one for every vehicle"
            )
        self.signer = PacketSigner(key_from_hex(link.signing_key_hex))
        self.certificate, store = own_certificate(config, self.signer)
        freshness = Freshness(max_age_ns=int(link.max_packet_age_s * 1e9), future_tolerance_ns=int(link.future_tolerance_s * 1e9))
        self._alive_ever: set[str] = set()  # every process whose alive token appeared (peers that left stay)
        channel = make_channel(config.link.channel_profile, config.seed)
        # peers' certificates: fetched when their packets first name them
        self.inbox = Inbox(config.vehicle_id, config.peers, channel, None, freshness, known_sender=self._sender_known, certificates=store)
        if config.join_s > 0.0:  # a late joiner: its process runs before its first cycle
            join_ns = int(self.scenario.timestamps_ns[0]) + int(round(config.join_s * 1e9))
            self.inbox.heard_from_ns = join_ns - freshness.max_age_ns
        compiled.warm_up(["codec"])  # compiled codec loops ready before the first packet arrives
        self.left_out = LeftOutTracker()
        self.broadcast_gate = RateGate(config.link.broadcast_rate_hz)
        self.send_spacing = SendSpacing(int(1e9 / (SEND_SPACING_FACTOR * config.link.broadcast_rate_hz)))
        self.control: queue.Queue[ControlMessage] = queue.Queue()
        self.stats = AgentStats()
        self.sequence = config.incarnation << SEQUENCE_INCARNATION_SHIFT  # a restart: a fresh sequence space
        self.latest_forecasts: ForecastSet | None = None
        # Aggregating mode: packets wait here between prediction cycles.
        own_std_ns = self.stack.clock.stated_std_ns
        own_std_s = config.fusion.unsynchronised_clock_std_ms / 1e3 if own_std_ns is None else own_std_ns / 1e9
        self.collaboration = (
            CollaborationLayer(config.fusion, config.vehicle_id, own_std_s) if config.fusion.enabled and config.peers else None
        )
        self.pending_packets: list[ForecastPacket] = []
        self.peer_watch = PeerWatch(freshness.max_age_ns)  # whose shares reach fusion, and none stale
        self.collaboration_counters: dict[str, int] = {}
        self.gps_now_ns = int(self.scenario.timestamps_ns[0])
        # the local halves not yet collaborated on: the stack's output and its tracks as they were then
        self.cycle_outputs: dict[int, tuple[StackOutput, TrackBank]] = {}
        # every cycle so far: due (capture), start, end (GPS ns); in realtime also the next slot's due
        self.cycle_due_ns: list[int] = []
        self.cycle_start_ns: list[int] = []
        self.cycle_end_ns: list[int] = []
        self.cycle_next_due_ns: list[int] = []
        self.skipped_frames = 0
        self._alive_seen: set[str] = set()
        self._alive_cond = threading.Condition()
        self.outbox = RecordOutbox()  # records until the collector confirms them
        self._collector_seen = False
        self._realtime_offset_ns: int | None = None  # gps = wall + offset, in realtime
        self._cpu_at_clock_start_s: float | None = None  # process CPU time when the run's clock started

    # --- Zenoh callbacks (run on Zenoh threads: never raise) ----------------------------------

    def _on_clock(self, sample: zenoh.Sample) -> None:
        try:
            self.control.put(decode_control(sample.payload.to_bytes()))
        except Exception as error:  # noqa: BLE001 -- a Zenoh callback must not raise (Zenoh swallows it): counted and logged
            self.stats.callback_errors += 1
            log("bad_control_message", error=repr(error))

    def _on_packet(self, sample: zenoh.Sample) -> None:
        try:
            sender = RunKeys.last_segment(sample.key_expr)
            if sender == self.config.vehicle_id:
                return
            # The channel model delays from the true send time; in realtime a packet is also never
            # usable before it really arrived.
            attachment = sample.attachment
            received_ns = self._realtime_gps_ns() if self.config.mode is RunMode.REALTIME else None
            send_ns = _SEND_TIME.unpack(attachment.to_bytes())[0] if attachment is not None else (received_ns or self.gps_now_ns)
            # the range is judged between the sender's pose and where this vehicle truly was when
            # the packet left (never its pose at whatever moment this thread runs); the rate limit
            # runs on this vehicle's own time (emulated in lockstep)
            now_ns = received_ns if received_ns is not None else self.gps_now_ns
            # realtime: what is already stale on this vehicle's own clock is shed unverified
            clock = self.stack.clock
            estimated_ns = clock.gps_estimate_ns(clock.local_ns(received_ns)) if received_ns is not None else None
            self.inbox.accept(
                sample.payload.to_bytes(),
                send_ns,
                self._true_ego_xy,
                received_ns=received_ns,
                now_ns=now_ns,
                key_sender=sender,
                estimated_now_ns=estimated_ns,
            )
        except Exception as error:  # noqa: BLE001 -- a Zenoh callback must not raise (Zenoh swallows it): counted and logged
            self.stats.callback_errors += 1
            log("packet_callback_error", error=repr(error))

    def _on_certificate(self, sender: str, encoded: bytes | None) -> None:
        """A fetched certificate (on the fetcher's thread): cached if valid, the sender's held packets released."""
        now_ns = self._realtime_gps_ns() if self.config.mode is RunMode.REALTIME else None
        self.inbox.certificate_fetched(sender, encoded, now_ns)

    def _on_receipt(self, sample: zenoh.Sample) -> None:
        try:
            receipt = decode_message(sample.payload.to_bytes(), Receipt)
            if receipt.incarnation == self.config.incarnation:  # not one meant for this vehicle's earlier life
                self.outbox.confirm(receipt.stored, receipt.done)
        except Exception as error:  # noqa: BLE001 -- a Zenoh callback must not raise (Zenoh swallows it): counted and logged
            self.stats.callback_errors += 1
            log("bad_receipt", error=repr(error))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            name = RunKeys.last_segment(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT and name in self.config.peers:
                # its certificate asked for now, while the fleet comes up, not at its first packet
                now_ns = self._realtime_gps_ns() if self.config.mode is RunMode.REALTIME else self.gps_now_ns
                self.inbox.prefetch_certificate(name, now_ns)
            with self._alive_cond:
                if sample.kind == zenoh.SampleKind.PUT:
                    if name == COLLECTOR_NAME and self._collector_seen:
                        self.outbox.request_resend()  # a restarted collector: it has not got what was sent meanwhile
                    self._collector_seen |= name == COLLECTOR_NAME
                    self._alive_seen.add(name)
                    self._alive_ever.add(name)
                else:
                    self._alive_seen.discard(name)
                self._alive_cond.notify_all()
        except Exception as error:  # noqa: BLE001 -- a Zenoh callback must not raise (Zenoh swallows it): counted and logged
            self.stats.callback_errors += 1
            log("alive_callback_error", error=repr(error))

    def _sender_known(self, sender: str) -> bool:
        """Whether packets of `sender` are taken: a vehicle of the run that is, or was, alive."""
        return sender in self.config.peers and sender in self._alive_ever

    # --- lifecycle ---------------------------------------------------------------------------

    def run(self) -> int:
        cfg = self.config
        session = zenoh.open(client_config(cfg.router_endpoint))
        fetcher: CertificateFetcher | None = None
        try:
            # own certificate served, peers' fetched on a worker thread, before any packet can arrive
            certificate_server = CertificateServer(session, self.keys, cfg.vehicle_id, self.certificate.encode())
            fetcher = CertificateFetcher(session, self.keys, self._on_certificate)
            self.inbox.fetch_certificate = fetcher.request
            # realtime: a V2V broadcast is dropped where a link's queue is full, as a radio drops
            # it, never waited for: with BLOCK, one receiver that falls behind (a saturated
            # machine) stalls the router's forwarding of every sender to every receiver, and the
            # whole fleet's packets queue for seconds. Such a drop is a gap in the sender's sequence
            # numbers (packets.sequence_gaps). Lockstep's protocol waits for every announced
            # packet (its channel model decides the losses): BLOCK.
            v2v_congestion = zenoh.CongestionControl.DROP if cfg.mode is RunMode.REALTIME else zenoh.CongestionControl.BLOCK
            self._pred_pub = session.declare_publisher(self.keys.pred(cfg.vehicle_id), congestion_control=v2v_congestion, express=True)
            self._ack_pub = session.declare_publisher(
                self.keys.ack(cfg.vehicle_id), congestion_control=zenoh.CongestionControl.BLOCK, express=True
            )
            self._out_pub = session.declare_publisher(
                self.keys.out(cfg.vehicle_id), congestion_control=zenoh.CongestionControl.BLOCK, express=True
            )
            subscribers = [
                session.declare_subscriber(self.keys.receipt(cfg.vehicle_id), self._on_receipt),
                session.declare_subscriber(self.keys.clock, self._on_clock),
                session.declare_subscriber(self.keys.tick(cfg.vehicle_id), self._on_clock),
                session.liveliness().declare_subscriber(self.keys.alive_all, self._on_alive, history=True),
                # one subscription per vehicle of the run, never the `pred/*` wildcard: the router then
                # drops packets on any other key (a stranger's) before they reach this process, at no
                # cost here; what comes on a member's key meets the inbox's checks
                *(session.declare_subscriber(self.keys.pred(peer), self._on_packet) for peer in cfg.peers),
            ]
            alive_token = session.liveliness().declare_token(self.keys.alive(cfg.vehicle_id))
            log("alive", vehicle=cfg.vehicle_id, pid=os.getpid(), mode=cfg.mode.value, peers=list(cfg.peers))
            # peers are learnt from their alive tokens as they come and go: only the collector is awaited
            self._wait_for_alive({COLLECTOR_NAME}, STARTUP_TIMEOUT_S)
            # ready means able to run a cycle: never a first cycle that waits for its kernels
            # (in a large realtime fleet, seconds of missed frames after the clock started)
            if self.collaboration is not None:
                log("kernels_loaded", waited_s=round(self.collaboration.wait_for_kernels(), 3))
            ready_token = session.liveliness().declare_token(self.keys.ready(cfg.vehicle_id))
            log("ready", vehicle=cfg.vehicle_id)
            try:
                self._control_loop()
            except Exception as error:  # noqa: BLE001 -- any failure is reported to the launcher and ends the agent non-zero
                log("agent_failed", error=repr(error))
                self._ack(Failed(self.config.vehicle_id, repr(error)))
                return 1
            finally:
                self._send_done()
            ready_token.undeclare()
            alive_token.undeclare()
            for subscriber in subscribers:
                subscriber.undeclare()
            certificate_server.close()
            return 0
        finally:
            if fetcher is not None:
                fetcher.close()
            session.close()

    def _wait_for_alive(self, names: set[str], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        with self._alive_cond:
            while not names <= self._alive_seen:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AgentFailure(f"peers {sorted(names - self._alive_seen)} did not come up within {timeout_s:.0f} s")
                self._alive_cond.wait(remaining)

    def _control_loop(self) -> None:
        while True:
            message = self.control.get()
            if self._cpu_at_clock_start_s is None:  # the run's clock starts: what the process spends from here is the run's
                self._cpu_at_clock_start_s = cpu_seconds()
            if isinstance(message, Tick):
                self._on_tick(message)
            elif isinstance(message, Collaborate):
                self._on_collaborate(message)
            elif isinstance(message, Start):
                self._run_realtime(message)
            else:
                # the peers' last packets, counted before the final record; in realtime one still
                # missing after max_packet_age_s would be stale on arrival (and no cycle is left)
                wait_s = self.config.peer_wait_timeout_s
                if self.config.mode is RunMode.REALTIME:
                    wait_s = min(wait_s, self.config.link.max_packet_age_s)
                missing = self.inbox.wait_for(message.expected, wait_s)
                log("stop", reason=message.reason, missing_at_stop=missing)
                return

    # --- lockstep (launcher/emulation.py: the protocol) --------------------------------------------

    def _on_tick(self, message: Tick) -> None:
        """The collaboration of the previous cycle, then the local half of this one: the stack at
        the capture time and the broadcast as sent at the cycle's end."""
        if message.cycle != len(self.cycle_due_ns):
            raise AgentFailure(f"tick {message.cycle} arrived where tick {len(self.cycle_due_ns)} was due")
        if message.collaborate >= 0:
            self._collaborate_on(message.collaborate, message.expected)
        local_started = time.perf_counter()
        self.cycle_due_ns.append(message.capture_gps_ns)
        self.cycle_start_ns.append(message.start_gps_ns)
        self.cycle_end_ns.append(message.send_gps_ns)
        self._local_step(message.capture_gps_ns, message.cycle, message.send_gps_ns)
        self._ack(Ack(self.config.vehicle_id, message.cycle, STAGE_TICK, self.sequence - 1))
        self.stats.tick_runtime_s.append(time.perf_counter() - local_started)

    def _on_collaborate(self, message: Collaborate) -> None:
        """The collaboration of one of the last two cycles (every earlier one rides on a Tick)."""
        self._collaborate_on(message.cycle, message.expected)
        self._ack(Ack(self.config.vehicle_id, message.cycle, STAGE_COLLABORATE, self.sequence - 1))

    def _collaborate_on(self, cycle: int, expected: dict[str, int]) -> None:
        """Once the announced packets are in: those that arrived by the cycle's start, fused."""
        if cycle not in self.cycle_outputs or min(self.cycle_outputs) != cycle:
            raise AgentFailure(f"asked to collaborate on cycle {cycle}; the local halves waiting are {sorted(self.cycle_outputs)}")
        started = time.perf_counter()
        missing = self.inbox.wait_for(expected, self.config.peer_wait_timeout_s)
        if missing:
            raise AgentFailure(
                f"cycle {cycle}: packets announced by {sorted(missing)} never arrived within {self.config.peer_wait_timeout_s} s"
            )
        waited = time.perf_counter()
        self._collaborate_inputs(self.cycle_start_ns[cycle], cycle, expected)
        self._collaborate_step(cycle)
        self.stats.peer_wait_s.append(waited - started)
        self.stats.tick_runtime_s[cycle] += time.perf_counter() - waited  # a cycle's time: both halves

    # --- realtime ------------------------------------------------------------------------------

    def _realtime_gps_ns(self) -> int:
        offset = self._realtime_offset_ns
        return time.time_ns() + offset if offset is not None else self.gps_now_ns

    def _run_realtime(self, start: Start) -> None:
        """Cycles on the wall clock at the vehicle's own phase and clock; each takes what it really takes.

        A frame whose slot passed while the previous cycle was still running is dropped (a sensor
        driver keeps the newest frame): the next cycle takes the latest slot that is due.
        """
        self._realtime_offset_ns = start.gps_start_ns - start.wall_start_ns
        captures = capture_times_ns(self.config, self.stack.clock, self.scenario.timestamps_ns)
        captures = captures[captures <= start.gps_end_ns]
        skipped = 0
        # a vehicle that joins a running fleet (a restart, or a late joiner: its Start begins after
        # the scenario's) begins at its first slot still ahead
        joins_running = self.config.incarnation or start.gps_start_ns > int(self.scenario.timestamps_ns[0])
        k = int(np.searchsorted(captures, self._realtime_gps_ns(), side="left")) if joins_running else 0
        if k:
            log("joined", first_cycle_gps_ns=int(captures[k]) if k < captures.shape[0] else None, slots_before=k)
        while k < captures.shape[0]:
            due_gps_ns = int(captures[k])
            wait_s = (due_gps_ns - self._realtime_gps_ns()) / 1e9
            if wait_s > 0:
                try:
                    message = self.control.get(timeout=wait_s)
                    if isinstance(message, Stop):
                        self.control.put(message)  # let the control loop see it
                        break
                    continue  # nothing else is expected in realtime; wait on
                except queue.Empty:
                    pass
            started_ns = self._realtime_gps_ns()
            started = time.perf_counter()
            cycle = len(self.cycle_due_ns)
            self.cycle_due_ns.append(due_gps_ns)
            self.cycle_start_ns.append(started_ns)
            self._collaborate_inputs(started_ns, cycle)
            self._local_step(due_gps_ns, cycle, None)
            self._collaborate_step(cycle)
            self.cycle_end_ns.append(self._realtime_gps_ns())
            self.stats.tick_runtime_s.append(time.perf_counter() - started)
            # The newest slot that is due now (or the next one): never queue up missed frames.
            now_ns = self._realtime_gps_ns()
            next_k = max(k + 1, int(np.searchsorted(captures, now_ns, side="right")) - 1)
            skipped += next_k - k - 1
            self.cycle_next_due_ns.append(int(captures[k + 1]) if k + 1 < captures.shape[0] else NO_NEXT_DUE_NS)
            k = next_k
        self.skipped_frames = skipped
        deadlines = self._deadlines()
        log("realtime_finished", cycles=len(self.cycle_due_ns), **deadlines)
        self._ack(Finished(self.config.vehicle_id, self.sequence - 1, int(deadlines["missed"])))

    def _deadlines(self) -> dict[str, Any]:
        due = np.asarray(self.cycle_due_ns, dtype=np.int64)
        n = len(self.cycle_end_ns)  # cycles that ran to the end
        if self.cycle_next_due_ns:
            next_due = np.asarray(self.cycle_next_due_ns[:n], dtype=np.int64)
        else:  # lockstep: the next cycle's capture
            next_due = np.append(due[1:n], NO_NEXT_DUE_NS)[:n]
        return deadline_summary(
            due[:n], np.asarray(self.cycle_start_ns[:n]), np.asarray(self.cycle_end_ns[:n]), next_due, self.skipped_frames
        )

    # --- one cycle ------------------------------------------------------------------------------

    def _true_ego_xy(self, gps_ns: int) -> tuple[float, float]:
        """The vehicle's true position at `gps_ns` (clipped to the scenario): the channel model's range."""
        t = self.scenario.timestamps_ns
        state = self.scenario.state_at(int(min(max(gps_ns, int(t[0])), int(t[-1]))))  # on a Zenoh thread: no shared cache
        ego = self.stack.ego_index
        if state.valid[ego]:
            return float(state.xy_m[ego, 0]), float(state.xy_m[ego, 1])
        # out of the scene then: its nearest recorded position (the last before, else the first after)
        valid_frames = np.flatnonzero(self.scenario.valid[:, ego])
        before = valid_frames[valid_frames <= state.frame_index]
        frame = int(before[-1]) if before.size else int(valid_frames[0])
        return float(self.scenario.xy[frame, ego, 0]), float(self.scenario.xy[frame, ego, 1])

    def _local_step(self, capture_gps_ns: int, cycle: int, send_gps_ns: int | None) -> None:
        """Perceive, track, predict at `capture_gps_ns`; publish the individual forecasts; broadcast
        when due, as sent at `send_gps_ns` (None: now, in realtime)."""
        self.gps_now_ns = capture_gps_ns
        output = self.stack.step(capture_gps_ns)
        tracks = self.stack.tracks
        # a copy: the next local half may run before this cycle's collaboration and moves the tracks
        self.cycle_outputs[cycle] = (output, tracks.copy())
        if output.forecasts is not None:
            self.latest_forecasts = output.forecasts
            self.stats.individual_runtime_s.append(output.runtime_s)
            self._publish_forecasts(output, cycle, "individual", output.forecasts)
        if self.latest_forecasts is not None and self.broadcast_gate.due(output.local_time_ns):
            self._broadcast(self.latest_forecasts, send_gps_ns if send_gps_ns is not None else self._realtime_gps_ns())

    def _collaborate_inputs(self, start_gps_ns: int, cycle: int, announced: dict[str, int] | None = None) -> None:
        """The packets usable at the cycle's start, judged fresh on this vehicle's own clock
        (lockstep: of each peer, only those it announced)."""
        clock = self.stack.clock
        estimated_ns = clock.gps_estimate_ns(clock.local_ns(start_gps_ns))
        packets = self.inbox.drain(start_gps_ns, estimated_ns, cycle, max_sequence=announced)
        self.stats.shares_usable += len(packets)
        self.pending_packets.extend(packets)

    def _collaborate_step(self, cycle: int) -> None:
        """Fuse the cycle's local forecasts (kept with its tracks as they were) with the shares drained for it; publish."""
        output, tracks = self.cycle_outputs.pop(cycle)
        if output.forecasts is not None and self.collaboration is not None:
            fused = self._collaborate(output, tracks)
            self._publish_forecasts(output, cycle, "fusion", fused.forecasts, fused)

    def _collaborate(self, output: StackOutput, tracks: TrackBank) -> CollaborativeOutput:
        if self.collaboration is None or output.forecasts is None or output.forecast_frame_gps_ns is None:
            raise AgentFailure("a collaboration cycle without a collaboration layer or without local forecasts")
        # The forecasts are stamped on the local clock; the vehicle knows GPS time only through its estimate.
        prediction_gps_ns = self.stack.clock.gps_estimate_ns(output.forecasts.prediction_time_ns)
        x, y, _ = self.stack.ego_pose_at(output.forecast_frame_gps_ns)
        self.stats.stale_fused += self.peer_watch.fused(self.pending_packets, prediction_gps_ns)
        fused = self.collaboration.cycle(output.forecasts, tracks, self.pending_packets, prediction_gps_ns, np.array([x, y]))
        self.peer_watch.after_cycle(self.collaboration.s_nodes_by_last_sender(), prediction_gps_ns)
        self.pending_packets = []
        self.collaboration_counters = fused.counters
        self.stats.collaborative_runtime_s.append(output.runtime_s + fused.runtime_s)
        self.stats.collaborative_kernel_wait_s.append(fused.kernel_wait_s)
        return fused

    def _broadcast(self, forecasts: ForecastSet, send_gps_ns: int) -> None:
        frame_gps_ns = self.stack.last_frame_gps_ns
        pose = self.stack.ego_pose_at(frame_gps_ns if frame_gps_ns is not None else int(self.scenario.timestamps_ns[0]))
        clock = self.stack.clock
        stamp_ns = clock.local_ns(send_gps_ns)
        packet = ForecastPacket(
            sender_id=self.config.vehicle_id,
            sequence=self.sequence,
            gps_send_time_ns=stamp_ns,  # stamped with the local clock when it leaves ...
            sender_pose=pose,
            forecasts=forecasts,
            position_quantum_m=self.config.link.position_quantum_m,
            clock_offset_ns=clock.stated_offset_ns(stamp_ns),  # ... and the vehicle's estimate of its offset,
            clock_std_ns=CLOCK_STD_UNKNOWN if clock.stated_std_ns is None else clock.stated_std_ns,  # with its accuracy
            certificate_digest=self.certificate.digest,
        )
        peers_xy = np.array(list(self.inbox.peer_xy.values()), dtype=np.float64).reshape(-1, 2)
        waited = self.left_out.packets_since_sent(forecasts.target_id)
        order = priority_order(forecasts, peers_xy, waited)
        encoded = encode_within_budget(packet, self.signer, self.config.link.max_packet_bytes, order)
        self.left_out.record(forecasts.target_id, encoded.included, waited)
        if self.config.mode is RunMode.REALTIME:
            # never two sends closer than the spacing: a router with the sender cap drops what
            # comes faster (transport/session.py); only a vehicle catching up after a late frame waits
            wait_ns = self.send_spacing.wait_ns(time.monotonic_ns())
            if wait_ns > 0:
                time.sleep(wait_ns / 1e9)
                self.stats.spaced_sends += 1
            self.send_spacing.sent(time.monotonic_ns())
        self._pred_pub.put(encoded.payload, attachment=_SEND_TIME.pack(send_gps_ns))
        self.stats.sent += 1
        self.sequence += 1
        self.stats.sent_bytes.append(len(encoded.payload))
        self.stats.sent_targets.append(len(encoded.included))
        self.stats.left_out_targets += int(encoded.left_out)
        self.stats.budget_limited += int(encoded.left_out > 0)

    def _publish_forecasts(
        self, output: StackOutput, tick: int, setting: str, forecasts: ForecastSet, fused: CollaborativeOutput | None = None
    ) -> None:
        if output.forecast_frame_index is None:
            raise AgentFailure(f"tick {tick}: forecasts without the frame they were made from")
        fusion_flags: dict[str, Any] = {}
        if fused is not None:
            fusion_flags = {
                "category": fused.category,
                "pooled": fused.pooled,
                "gate_open": fused.gate_open,
                "local_mean_xy_m": fused.local_mean_xy_m.astype(np.float32),
                "local_var_xy_m2": fused.local_var_xy_m2.astype(np.float32),
            }
        record = ForecastRecord(
            vehicle=self.config.vehicle_id,
            setting=setting,
            tick=tick,
            gps_ns=output.gps_time_ns,
            frame_index=output.forecast_frame_index,
            frame_gps_ns=output.forecast_frame_gps_ns,
            prediction_time_ns=forecasts.prediction_time_ns,
            step_s=forecasts.step_s,
            target_id=forecasts.target_id,
            target_class=forecasts.target_class.astype(np.int8),
            size_m=forecasts.size_m.astype(np.float32),
            state_xy_m=forecasts.state_xy_m,
            yaw_rad=forecasts.yaw_rad.astype(np.float32),
            mean_xy_m=forecasts.mean_xy_m.astype(np.float32),
            var_xy_m2=forecasts.var_xy_m2.astype(np.float32),
            **fusion_flags,
            index=self.outbox.next_index,
            incarnation=self.config.incarnation,
        )
        payload = encode_message(record)
        self.outbox.add(record.index, payload)
        self._out_pub.put(payload)
        self.stats.forecast_records += 1
        self._resend_unconfirmed()

    def _resend_unconfirmed(self, force: bool = False) -> None:
        """Send again the records the collector has not confirmed, when due (RecordOutbox)."""
        for payload in self.outbox.due_for_resend(force):
            self._out_pub.put(payload)

    def _send_done(self) -> None:
        self.inbox.close()  # peers may still be sending: the statistics below must not move while read
        stats = self.stats.to_json(self.inbox, self.cycle_start_ns)
        done = DoneRecord(
            vehicle=self.config.vehicle_id,
            pid=os.getpid(),
            n_forecast_records=self.stats.forecast_records,
            incarnation=self.config.incarnation,
            detections_seen=self.stack.detections_seen,
            ego_missing_frames=self.stack.ego_missing_frames,
            collaboration=self.collaboration_counters,
            tracking=self.stack.tracking_summary(),  # CLEAR MOT of the tracks vs the ground truth in range
            rss_mb=peak_rss_mb(),
            cpu_s=cpu_seconds(),
            cpu_run_s=None if self._cpu_at_clock_start_s is None else cpu_seconds() - self._cpu_at_clock_start_s,
            packets=stats["packets"],
            runtime_ms=stats["runtime_ms"],
            callback_errors=stats["callback_errors"],
            records_resent=self.outbox.resent,
            deadlines=self._deadlines(),
            clock=self._clock_summary(),
            individual_runtime_ms=np.asarray(self.stats.individual_runtime_s) * 1e3,
            collaborative_runtime_ms=np.asarray(self.stats.collaborative_runtime_s) * 1e3,
            collaborative_kernel_wait_ms=np.asarray(self.stats.collaborative_kernel_wait_s) * 1e3,
            sent_bytes=np.asarray(self.stats.sent_bytes, dtype=np.int32),  # per broadcast
            **self.inbox.channel_log.arrays(),  # per received packet: size, delay, loss
        )
        summary = json_fields(done)  # for the log
        record = encode_message(done)
        deadline = time.monotonic() + DONE_TIMEOUT_S
        stored = self.outbox.stored
        try:
            # Closing a session may drop what is still batched: wait for the collector's receipt,
            # which it gives once every forecast record is stored too; longer while its receipts
            # still advance (a collector working through a saturated fleet's backlog)
            first = True
            while True:
                # everything unconfirmed once, then as the outbox's backed-off timeout says (a
                # forced resend each second would send a slow collector its backlog over and over)
                self._resend_unconfirmed(force=first)
                first = False
                self._out_pub.put(record)
                if self.outbox.wait_done(DONE_RESEND_S):
                    log("done", **summary)
                    return
                if self.outbox.stored > stored:
                    stored = self.outbox.stored
                    deadline = max(deadline, time.monotonic() + DONE_TIMEOUT_S)
                if time.monotonic() > deadline:
                    log("done_not_confirmed", timeout_s=DONE_TIMEOUT_S, **summary)
                    return
        except Exception as error:  # noqa: BLE001 -- the final record is best effort at shutdown
            log("done_not_sent", error=repr(error))

    def _clock_summary(self) -> dict[str, Any]:
        """How far the vehicle's offset estimate was from its true offset at its cycles (ms)."""
        errors_ms = np.asarray([self.stack.clock.sync_error_ns(t) for t in self.cycle_due_ns], dtype=np.float64) / 1e6
        return {
            "sync": self.config.clock.sync.model.value if self.config.clock.offset_known else "none",
            "sync_error_ms_mean": float(errors_ms.mean()) if errors_ms.size else 0.0,
            "sync_error_ms_abs_max": float(np.abs(errors_ms).max()) if errors_ms.size else 0.0,
        }

    def _ack(self, event: AgentEvent) -> None:
        self._ack_pub.put(encode_message(event))
