"""The agent process: the vehicle's stack wired to Zenoh, in lockstep or realtime mode.

Lifecycle: declare subscribers -> liveliness `alive/<id>` -> wait until every peer and the
collector are alive -> liveliness `ready/<id>` -> obey the launcher's clock (ticks in lockstep,
one start message in realtime) -> on stop, send the final statistics to the collector and
close. Any failure is logged, reported on the ack key and ends the process non-zero.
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
from vehicle_agent.clock import RateGate
from vehicle_agent.codec.packet import ForecastPacket, encode_within_budget
from vehicle_agent.codec.priority import LeftOutTracker, priority_order
from vehicle_agent.codec.signing import PacketSigner, PacketVerifier, key_from_hex
from vehicle_agent.collaboration.layer import CollaborationLayer, CollaborativeOutput
from vehicle_agent.config import AgentConfig, RunMode
from vehicle_agent.inbox import Freshness, Inbox
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.process import log
from vehicle_agent.scenario.model import Scenario
from vehicle_agent.stack import StackOutput, VehicleStack
from vehicle_agent.transport.keys import COLLECTOR_NAME, RunKeys
from vehicle_agent.transport.messages import (
    Ack,
    AgentEvent,
    ControlMessage,
    DoneRecord,
    Failed,
    Finished,
    ForecastRecord,
    Start,
    Stop,
    Tick,
    decode_control,
    encode_message,
    json_fields,
)
from vehicle_agent.transport.session import client_config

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
    individual_runtime_s: list[float] = dataclasses.field(default_factory=list)
    collaborative_runtime_s: list[float] = dataclasses.field(default_factory=list)  # local stack + collaboration layer
    tick_runtime_s: list[float] = dataclasses.field(default_factory=list)  # whole tick, I/O included
    peer_wait_s: list[float] = dataclasses.field(default_factory=list)  # lockstep: waiting for announced packets
    forecast_records: int = 0
    shares_usable: int = 0
    callback_errors: int = 0

    def to_json(self, inbox: Inbox) -> dict[str, Any]:
        individual = np.asarray(self.individual_runtime_s) * 1e3
        collaborative = np.asarray(self.collaborative_runtime_s) * 1e3
        tick = np.asarray(self.tick_runtime_s) * 1e3
        delay_p50, delay_p95 = inbox.channel_log.delay_percentiles_ms()
        return {
            "packets": {
                "sent": self.sent,
                "received": inbox.received,
                "bytes_mean": float(np.mean(self.sent_bytes)) if self.sent_bytes else 0.0,
                "bytes_max": int(max(self.sent_bytes, default=0)),
                "targets_mean": float(np.mean(self.sent_targets)) if self.sent_targets else 0.0,
                "received_by_sender": dict(inbox.received_by_sender),
                "rejected": inbox.rejected_by_reason(),
                "lost_on_channel": dict(inbox.lost_on_channel),
                "dropped": int(inbox.lost_on_channel.get("dropped", 0)),
                "out_of_range": int(inbox.lost_on_channel.get("out_of_range", 0)),
                "delay_ms_p50": delay_p50,
                "delay_ms_p95": delay_p95,
                "left_out_targets": self.left_out_targets,
                "budget_limited": self.budget_limited,
                "usable": self.shares_usable,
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


def peak_rss_mb() -> float:
    """This process's peak resident set size so far, in MB (Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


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
        unkeyed = sorted(set(config.peers) - set(link.peer_public_keys))
        if unkeyed:
            raise AgentFailure(f"vehicle {config.vehicle_id!r} has no public key for peers {unkeyed} (link.peer_public_keys)")
        self.signer = PacketSigner(key_from_hex(link.signing_key_hex))
        verifier = PacketVerifier({peer: key_from_hex(key) for peer, key in link.peer_public_keys.items() if peer in config.peers})
        freshness = Freshness(max_age_ns=int(link.max_packet_age_s * 1e9), future_tolerance_ns=int(link.future_tolerance_s * 1e9))
        self.inbox = Inbox(config.vehicle_id, config.peers, make_channel(config.link.channel_profile, config.seed), verifier, freshness)
        compiled.warm_up(["codec"])  # compiled codec loops ready before the first packet arrives
        self.left_out = LeftOutTracker()
        self.broadcast_gate = RateGate(config.link.broadcast_rate_hz)
        self.control: queue.Queue[ControlMessage] = queue.Queue()
        self.stats = AgentStats()
        self.sequence = 0
        self.latest_forecasts: ForecastSet | None = None
        # Aggregating mode: packets wait here between prediction cycles.
        self.collaboration = CollaborationLayer(config.fusion, config.vehicle_id) if config.fusion.enabled and config.peers else None
        self.pending_packets: list[ForecastPacket] = []
        self.collaboration_counters: dict[str, int] = {}
        self.ego_xy = (0.0, 0.0)
        self.gps_now_ns = int(self.scenario.timestamps_ns[0])
        self._alive_seen: set[str] = set()
        self._alive_cond = threading.Condition()
        self._realtime_offset_ns: int | None = None  # gps = wall + offset, in realtime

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
            self.inbox.accept(sample.payload.to_bytes(), send_ns, self.ego_xy, received_ns=received_ns)
        except Exception as error:  # noqa: BLE001 -- a Zenoh callback must not raise (Zenoh swallows it): counted and logged
            self.stats.callback_errors += 1
            log("packet_callback_error", error=repr(error))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            name = RunKeys.last_segment(sample.key_expr)
            with self._alive_cond:
                if sample.kind == zenoh.SampleKind.PUT:
                    self._alive_seen.add(name)
                else:
                    self._alive_seen.discard(name)
                self._alive_cond.notify_all()
        except Exception as error:  # noqa: BLE001 -- a Zenoh callback must not raise (Zenoh swallows it): counted and logged
            self.stats.callback_errors += 1
            log("alive_callback_error", error=repr(error))

    # --- lifecycle ---------------------------------------------------------------------------

    def run(self) -> int:
        cfg = self.config
        session = zenoh.open(client_config(cfg.router_endpoint))
        try:
            self._pred_pub = session.declare_publisher(
                self.keys.pred(cfg.vehicle_id), congestion_control=zenoh.CongestionControl.BLOCK, express=True
            )
            self._ack_pub = session.declare_publisher(
                self.keys.ack(cfg.vehicle_id), congestion_control=zenoh.CongestionControl.BLOCK, express=True
            )
            self._out_pub = session.declare_publisher(
                self.keys.out(cfg.vehicle_id), congestion_control=zenoh.CongestionControl.BLOCK, express=True
            )
            self._receipt = threading.Event()
            subscribers = [
                session.declare_subscriber(self.keys.receipt(cfg.vehicle_id), lambda sample: self._receipt.set()),
                session.declare_subscriber(self.keys.clock, self._on_clock),
                session.declare_subscriber(self.keys.pred_all, self._on_packet),
                session.liveliness().declare_subscriber(self.keys.alive_all, self._on_alive, history=True),
            ]
            alive_token = session.liveliness().declare_token(self.keys.alive(cfg.vehicle_id))
            log("alive", vehicle=cfg.vehicle_id, pid=os.getpid(), mode=cfg.mode.value, peers=list(cfg.peers))
            self._wait_for_alive({*cfg.peers, COLLECTOR_NAME}, STARTUP_TIMEOUT_S)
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
            return 0
        finally:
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
            if isinstance(message, Tick):
                self._on_tick(message)
            elif isinstance(message, Start):
                self._run_realtime(message)
            else:
                missing = self.inbox.wait_for(message.expected, self.config.peer_wait_timeout_s)
                log("stop", reason=message.reason, missing_at_stop=missing)
                return

    # --- lockstep ------------------------------------------------------------------------------

    def _on_tick(self, message: Tick) -> None:
        tick, expected = message.tick, message.expected
        started = time.perf_counter()
        missing = self.inbox.wait_for(expected, self.config.peer_wait_timeout_s)
        if missing:
            raise AgentFailure(
                f"tick {tick}: packets announced by {sorted(missing)} never arrived within {self.config.peer_wait_timeout_s} s"
            )
        waited = time.perf_counter()
        self._process(message.gps_ns, tick, announced=expected)
        self._ack(Ack(self.config.vehicle_id, tick, self.sequence - 1))
        self.stats.peer_wait_s.append(waited - started)
        self.stats.tick_runtime_s.append(time.perf_counter() - waited)

    # --- realtime ------------------------------------------------------------------------------

    def _realtime_gps_ns(self) -> int:
        offset = self._realtime_offset_ns
        return time.time_ns() + offset if offset is not None else self.gps_now_ns

    def _run_realtime(self, start: Start) -> None:
        wall_start_ns, gps_start_ns, gps_end_ns = start.wall_start_ns, start.gps_start_ns, start.gps_end_ns
        self._realtime_offset_ns = gps_start_ns - wall_start_ns
        cfg = self.config
        period_ns = int(1e9 / max(cfg.perception.frame_rate_hz, cfg.prediction.rate_hz, cfg.link.broadcast_rate_hz))
        tick = 0
        late_ticks = 0
        while True:
            due_wall_ns = wall_start_ns + tick * period_ns
            wait_s = (due_wall_ns - time.time_ns()) / 1e9
            if wait_s > 0:
                try:
                    message = self.control.get(timeout=wait_s)
                    if isinstance(message, Stop):
                        self.control.put(message)  # let the control loop see it
                        break
                except queue.Empty:
                    pass
            gps_ns = self._realtime_gps_ns()
            if gps_ns > gps_end_ns:
                break
            started = time.perf_counter()
            self._process(gps_ns, tick)
            self.stats.tick_runtime_s.append(time.perf_counter() - started)
            # Never queue up missed ticks: skip to the next slot in the future.
            next_tick = (time.time_ns() - wall_start_ns) // period_ns + 1
            late_ticks += max(0, next_tick - tick - 1)
            tick = max(tick + 1, next_tick)
        log("realtime_finished", ticks=tick, late_ticks=late_ticks)
        self._ack(Finished(self.config.vehicle_id, self.sequence - 1, late_ticks))

    # --- one tick -------------------------------------------------------------------------------

    def _process(self, gps_ns: int, tick: int, announced: dict[str, int] | None = None) -> None:
        self.gps_now_ns = gps_ns
        output = self.stack.step(gps_ns)
        if output.frame_index is not None:
            x, y, _ = self.stack.ego_pose(output.frame_index)
            self.ego_xy = (x, y)
        packets = self.inbox.drain(gps_ns, announced)
        self.stats.shares_usable += len(packets)
        self.pending_packets.extend(packets)
        if output.forecasts is not None:
            self.latest_forecasts = output.forecasts
            self.stats.individual_runtime_s.append(output.runtime_s)
            self._publish_forecasts(output, tick, "individual", output.forecasts)
            if self.collaboration is not None:
                fused = self._collaborate(output)
                self._publish_forecasts(output, tick, "fusion", fused.forecasts, fused)
        if self.latest_forecasts is not None and self.broadcast_gate.due(output.local_time_ns):
            self._broadcast(self.latest_forecasts, output)

    def _collaborate(self, output: StackOutput) -> CollaborativeOutput:
        if self.collaboration is None or output.forecasts is None or output.forecast_frame_index is None:
            raise AgentFailure("a collaboration cycle without a collaboration layer or without local forecasts")
        frame_gps_ns = int(self.scenario.timestamps_ns[output.forecast_frame_index])
        prediction_gps_ns = self.stack.clock.to_gps_ns(output.forecasts.prediction_time_ns, frame_gps_ns)
        x, y, _ = self.stack.ego_pose(output.forecast_frame_index)
        fused = self.collaboration.cycle(output.forecasts, self.stack.tracks, self.pending_packets, prediction_gps_ns, np.array([x, y]))
        self.pending_packets = []
        self.collaboration_counters = fused.counters
        self.stats.collaborative_runtime_s.append(output.runtime_s + fused.runtime_s)
        return fused

    def _broadcast(self, forecasts: ForecastSet, output: StackOutput) -> None:
        frame = output.frame_index if output.frame_index is not None else self.stack.last_frame_index
        pose = self.stack.ego_pose(frame if frame is not None else 0)
        packet = ForecastPacket(
            sender_id=self.config.vehicle_id,
            sequence=self.sequence,
            gps_send_time_ns=output.local_time_ns,  # stamped with the local clock ...
            sender_pose=pose,
            forecasts=forecasts,
            position_quantum_m=self.config.link.position_quantum_m,
            clock_offset_ns=self.stack.clock.stated_offset_ns(output.gps_time_ns),  # ... and its stated offset
        )
        peers_xy = np.array(list(self.inbox.peer_xy.values()), dtype=np.float64).reshape(-1, 2)
        order = priority_order(forecasts, peers_xy, self.left_out.packets_since_sent(forecasts.target_id))
        encoded = encode_within_budget(packet, self.signer, self.config.link.max_packet_bytes, order)
        self.left_out.record(forecasts.target_id, encoded.included)
        self._pred_pub.put(encoded.payload, attachment=_SEND_TIME.pack(output.gps_time_ns))
        self.sequence += 1
        self.stats.sent += 1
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
        )
        self._out_pub.put(encode_message(record))
        self.stats.forecast_records += 1

    def _send_done(self) -> None:
        stats = self.stats.to_json(self.inbox)
        done = DoneRecord(
            vehicle=self.config.vehicle_id,
            pid=os.getpid(),
            n_forecast_records=self.stats.forecast_records,
            detections_seen=self.stack.detections_seen,
            ego_missing_frames=self.stack.ego_missing_frames,
            collaboration=self.collaboration_counters,
            tracking=self.stack.tracking_summary(),  # CLEAR MOT of the tracks vs the ground truth in range
            rss_mb=peak_rss_mb(),
            packets=stats["packets"],
            runtime_ms=stats["runtime_ms"],
            callback_errors=stats["callback_errors"],
            individual_runtime_ms=np.asarray(self.stats.individual_runtime_s) * 1e3,
            collaborative_runtime_ms=np.asarray(self.stats.collaborative_runtime_s) * 1e3,
            sent_bytes=np.asarray(self.stats.sent_bytes, dtype=np.int32),  # per broadcast
            **self.inbox.channel_log.arrays(),  # per received packet: size, delay, loss
        )
        summary = json_fields(done)  # for the log
        record = encode_message(done)
        deadline = time.monotonic() + DONE_TIMEOUT_S
        try:
            # Closing a session may drop what is still batched: wait for the collector's receipt.
            while True:
                self._out_pub.put(record)
                if self._receipt.wait(DONE_RESEND_S):
                    log("done", **summary)
                    return
                if time.monotonic() > deadline:
                    log("done_not_confirmed", timeout_s=DONE_TIMEOUT_S, **summary)
                    return
        except Exception as error:  # noqa: BLE001 -- the final record is best effort at shutdown
            log("done_not_sent", error=repr(error))

    def _ack(self, event: AgentEvent) -> None:
        self._ack_pub.put(encode_message(event))
