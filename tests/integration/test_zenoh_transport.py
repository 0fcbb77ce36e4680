"""Packets and liveliness over real Zenoh sessions: a router on a random loopback port, clients
connected to it, multicast scouting off, bounded waits, every session closed."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from netem.channel import IdealChannel
from tests.integration.support import wait_for
from vehicle_agent.codec.packet import ForecastPacket, encode_packet
from vehicle_agent.inbox import Inbox
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.transport.keys import RunKeys
from vehicle_agent.transport.session import SenderRateCap, client_config, free_tcp_port, router_config

pytestmark = pytest.mark.integration


@pytest.fixture()
def router_endpoint() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = zenoh.open(router_config(endpoint))
    try:
        yield endpoint
    finally:
        router.close()


@pytest.fixture()
def clients(router_endpoint: str) -> Iterator[list[zenoh.Session]]:
    sessions = [zenoh.open(client_config(router_endpoint)) for _ in range(2)]
    try:
        yield sessions
    finally:
        for session in sessions:
            session.close()


def _packet(sequence: int) -> bytes:
    rng = np.random.default_rng(sequence)
    k, h = 5, 20
    state = rng.uniform(-50, 50, (k, 2))
    forecasts = ForecastSet(
        prediction_time_ns=10**18,
        step_s=0.1,
        target_id=np.arange(k),
        target_class=np.zeros(k, dtype=np.int64),
        size_m=np.tile([4.5, 1.9, 1.5], (k, 1)),
        state_xy_m=state,
        velocity_mps=rng.normal(size=(k, 2)),
        yaw_rad=np.zeros(k),
        mean_xy_m=state[:, None, :] + rng.normal(size=(k, h, 2)),
        var_xy_m2=np.full((k, h, 2), 0.25),
    )
    return encode_packet(ForecastPacket("iv_a", sequence, 10**18, (0.0, 0.0, 0.0), forecasts))


def test_packets_cross_the_router_in_order(clients: list[zenoh.Session]) -> None:
    sender, receiver = clients
    keys = RunKeys("test")
    inbox = Inbox("iv_b", ("iv_a",), IdealChannel())
    subscriber = receiver.declare_subscriber(keys.pred_all, lambda sample: inbox.accept(sample.payload.to_bytes(), 10**18, (0.0, 0.0)))
    alive = threading.Event()
    watcher = sender.liveliness().declare_subscriber(keys.alive_all, lambda sample: alive.set(), history=True)
    token = receiver.liveliness().declare_token(keys.alive("iv_b"))
    assert alive.wait(10.0), "the receiver's liveliness token never reached the sender"
    publisher = sender.declare_publisher(keys.pred("iv_a"))
    for sequence in range(20):
        publisher.put(_packet(sequence))
    assert inbox.wait_for({"iv_a": 19}, timeout_s=10.0) == {}
    drained = inbox.drain(10**18 + 1)  # by a cycle starting after they were sent
    assert [p.sequence for p in drained] == list(range(20))
    assert inbox.rejected == {}
    token.undeclare()
    watcher.undeclare()
    subscriber.undeclare()


def test_garbage_on_the_wire_is_counted_not_fatal(clients: list[zenoh.Session]) -> None:
    sender, receiver = clients
    keys = RunKeys("test")
    inbox = Inbox("iv_b", ("iv_a",), IdealChannel())
    subscriber = receiver.declare_subscriber(keys.pred_all, lambda sample: inbox.accept(sample.payload.to_bytes(), 10**18, (0.0, 0.0)))
    publisher = sender.declare_publisher(keys.pred("iv_a"))
    # Subscriptions propagate asynchronously: resend until the receiver sees traffic.
    assert wait_for(lambda: (publisher.put(b"\x00" * 7), sum(inbox.rejected.values()) > 0)[1], 10.0)
    publisher.put(_packet(0))
    assert inbox.wait_for({"iv_a": 0}, timeout_s=10.0) == {}
    assert inbox.rejected["undecodable"] >= 1 and inbox.received == 1
    subscriber.undeclare()


def test_the_routers_sender_cap_cuts_one_sessions_flood_and_passes_another_sessions_packets() -> None:
    """A realtime run's router (SenderRateCap): a session flooding a member's forecast key and a
    rogue key at ~5,000 puts/s gets at most the cap through, counted per session, while the
    genuine sender's 10 Hz packets on the same key all arrive."""
    keys = RunKeys("capped")
    cap = SenderRateCap(f"{keys.root}/pred/**", 50.0)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = zenoh.open(router_config(endpoint, sender_cap=cap))
    sessions = [zenoh.open(client_config(endpoint)) for _ in range(3)]
    try:
        receiver, genuine, intruder = sessions
        got = {b"genuine": 0, b"flood": 0}
        lock = threading.Lock()

        def count(sample: zenoh.Sample) -> None:
            with lock:
                got[sample.payload.to_bytes()] += 1

        subscriber = receiver.declare_subscriber(f"{keys.root}/pred/**", count)
        genuine_publisher = genuine.declare_publisher(keys.pred("iv_a"))
        flood_publishers = [intruder.declare_publisher(keys.pred(key)) for key in ("iv_a", "rogue")]
        assert wait_for(lambda: genuine_publisher.matching_status.matching, timeout_s=5.0)
        sent_genuine, flooded = 0, 0
        started = time.monotonic()
        next_genuine_s = started
        while time.monotonic() - started < 2.0:
            if time.monotonic() >= next_genuine_s:
                genuine_publisher.put(b"genuine")
                sent_genuine += 1
                next_genuine_s += 0.1
            flood_publishers[flooded % 2].put(b"flood")
            flooded += 1
            if flooded % 50 == 0:
                time.sleep(0.01)
        elapsed_s = time.monotonic() - started
        assert wait_for(lambda: got[b"genuine"] == sent_genuine, timeout_s=5.0), (got, sent_genuine)
        assert flooded > 10 * cap.rate_hz * elapsed_s  # the flood was far above the cap ...
        assert got[b"flood"] <= cap.rate_hz * elapsed_s + 5, (got, flooded, elapsed_s)  # ... and the cap held it
        subscriber.undeclare()
    finally:
        for session in sessions:
            session.close()
        router.close()


def test_a_sender_cap_must_be_positive() -> None:
    with pytest.raises(ValueError, match="sender rate cap"):
        SenderRateCap("v2v/run/pred/**", 0.0)
