"""Inbox: decode/count/dedupe on accept, channel-delayed drain, and the lockstep wait."""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from netem.channel import ChannelModel, Delivery, IdealChannel
from vehicle_agent.codec.packet import ForecastPacket, encode_packet
from vehicle_agent.config import SEQUENCE_INCARNATION_SHIFT
from vehicle_agent.inbox import REJECTION_REASONS, Admission, Freshness, Inbox
from vehicle_agent.prediction.forecast import ForecastSet

RECEIVER_XY = (0.0, 0.0)
JOIN_TIMEOUT_S = 5.0


def one_target_forecasts(prediction_time_ns: int) -> ForecastSet:
    """One car's two-step forecast: what the inbox tests' packets carry."""
    return ForecastSet(
        prediction_time_ns=prediction_time_ns,
        step_s=0.1,
        target_id=np.array([3]),
        target_class=np.array([0]),
        size_m=np.array([[4.5, 1.8, 1.5]]),
        state_xy_m=np.array([[10.0, 5.0]]),
        velocity_mps=np.array([[2.0, 0.0]]),
        yaw_rad=np.array([0.0]),
        mean_xy_m=np.array([[[10.2, 5.0], [10.4, 5.0]]]),
        var_xy_m2=np.array([[[0.1, 0.1], [0.2, 0.2]]]),
    )


def _payload(sender: str, sequence: int, send_ns: int = 1_000_000_000, pose: tuple[float, float, float] = (30.0, 40.0, 0.0)) -> bytes:
    forecasts = one_target_forecasts(send_ns)
    packet = ForecastPacket(sender_id=sender, sequence=sequence, gps_send_time_ns=send_ns, sender_pose=pose, forecasts=forecasts)
    return encode_packet(packet)


class _FixedDelay:
    """Delays each packet by a per-sequence amount; records what the inbox asked."""

    name = "fixed-delay"

    def __init__(self, delay_ns_by_sequence: dict[int, int]) -> None:
        self.delay_ns_by_sequence = delay_ns_by_sequence
        self.calls: list[tuple[str, str, int, int, int, float]] = []

    def deliver(self, sender: str, receiver: str, sequence: int, size_bytes: int, send_ns: int, distance_m: float) -> Delivery:
        self.calls.append((sender, receiver, sequence, size_bytes, send_ns, distance_m))
        return Delivery(arrival_ns=send_ns + self.delay_ns_by_sequence.get(sequence, 0))


# These tests feed many packets at one instant; the rate limit has tests of its own.
NO_RATE_LIMIT = Admission(max_rate_hz=1e12, burst=1e12)


def _inbox(channel: ChannelModel | None = None) -> Inbox:
    return Inbox("iv_0", ("iv_1", "iv_2"), channel or IdealChannel(), admission=NO_RATE_LIMIT)


def test_valid_packet_counted_and_drained_once_sent() -> None:
    inbox = _inbox()
    payload = _payload("iv_1", 0, send_ns=2_000_000_000)
    inbox.accept(payload, send_ns=2_000_000_000, receiver_xy=RECEIVER_XY)
    assert inbox.received == 1 and inbox.received_bytes == len(payload)
    assert inbox.received_by_sender == {"iv_1": 1}
    assert not inbox.rejected and not inbox.lost_on_channel
    assert inbox.drain(1_999_999_999) == []  # not before it was sent
    assert inbox.drain(2_000_000_000) == []  # nor by a cycle starting at the instant it was sent
    packets = inbox.drain(2_000_000_001)
    assert [(p.sender_id, p.sequence) for p in packets] == [("iv_1", 0)]
    assert packets[0].forecasts.target_id.tolist() == [3]
    assert inbox.drain(3_000_000_000) == []  # drained once


def test_channel_sees_distance_size_and_link() -> None:
    channel = _FixedDelay({})
    inbox = _inbox(channel)
    payload = _payload("iv_2", 4, send_ns=7, pose=(30.0, 40.0, 1.0))
    inbox.accept(payload, send_ns=7, receiver_xy=(0.0, 0.0))
    (sender, receiver, sequence, size, send_ns, distance) = channel.calls[0]
    assert (sender, receiver, sequence, size, send_ns) == ("iv_2", "iv_0", 4, len(payload), 7)
    assert distance == pytest.approx(50.0)  # 3-4-5 triangle


def test_delayed_packet_not_drained_before_arrival() -> None:
    inbox = _inbox(_FixedDelay({0: 30_000_000}))
    inbox.accept(_payload("iv_1", 0, send_ns=1_000_000_000), send_ns=1_000_000_000, receiver_xy=RECEIVER_XY)
    assert inbox.drain(1_029_999_999) == []
    assert len(inbox.drain(1_030_000_000)) == 1


def test_unknown_sender_rejected() -> None:
    inbox = _inbox()
    inbox.accept(_payload("iv_9", 0), send_ns=0, receiver_xy=RECEIVER_XY)
    assert inbox.rejected == {"unknown_sender": 1}
    assert inbox.received == 0
    assert inbox.drain(10**12) == []


def test_own_packet_is_unknown_sender() -> None:
    inbox = _inbox()
    inbox.accept(_payload("iv_0", 0), send_ns=0, receiver_xy=RECEIVER_XY)
    assert inbox.rejected == {"unknown_sender": 1}


@pytest.mark.parametrize("second_sequence", [5, 3], ids=["same", "older"])
def test_replayed_or_older_sequence_rejected(second_sequence: int) -> None:
    inbox = _inbox()
    inbox.accept(_payload("iv_1", 5), send_ns=0, receiver_xy=RECEIVER_XY)
    inbox.accept(_payload("iv_1", second_sequence), send_ns=0, receiver_xy=RECEIVER_XY)
    assert inbox.rejected == {"replayed": 1}
    assert inbox.received == 1
    assert len(inbox.drain(1_100_000_000)) == 1


def test_sequences_are_tracked_per_sender() -> None:
    inbox = _inbox()
    inbox.accept(_payload("iv_1", 5), send_ns=0, receiver_xy=RECEIVER_XY)
    inbox.accept(_payload("iv_2", 5), send_ns=0, receiver_xy=RECEIVER_XY)
    assert not inbox.rejected and inbox.received == 2


def test_sequence_gaps_count_a_peers_packets_that_never_arrived_within_one_life() -> None:
    """Numbers skipped between a peer's packets are counted; the first packet heard, a restart's
    fresh sequence space and another peer's numbers are not gaps."""
    inbox = _inbox()
    for sender, sequence in [("iv_1", 5), ("iv_1", 6), ("iv_1", 9), ("iv_2", 0), ("iv_2", 1), ("iv_1", 10)]:
        inbox.accept(_payload(sender, sequence), send_ns=1_000_000_000, receiver_xy=RECEIVER_XY)
    assert inbox.sequence_gaps == 2  # iv_1's 7 and 8
    restarted = 1 << SEQUENCE_INCARNATION_SHIFT  # iv_1's next life numbers from here
    for sequence in (restarted, restarted + 1, restarted + 3):
        inbox.accept(_payload("iv_1", sequence), send_ns=1_000_000_000, receiver_xy=RECEIVER_XY)
    assert inbox.sequence_gaps == 3 and inbox.received == 9


@pytest.mark.parametrize(
    "payload", [b"", b"\x00" * 3, b"garbage bytes that are not a packet", bytes(range(256))], ids=["empty", "short", "text", "ramp"]
)
def test_garbage_counted_undecodable_never_raises(payload: bytes) -> None:
    inbox = _inbox()
    inbox.accept(payload, send_ns=0, receiver_xy=RECEIVER_XY)
    assert inbox.rejected == {"undecodable": 1}
    assert inbox.received == 0


def test_decoder_crash_counted_not_raised() -> None:
    inbox = _inbox()
    with mock.patch("vehicle_agent.inbox.decode_packet", side_effect=RuntimeError("bug")):
        inbox.accept(_payload("iv_1", 0), send_ns=0, receiver_xy=RECEIVER_XY)
    assert inbox.rejected == {"decoder_error": 1}


def test_drain_returns_arrival_order() -> None:
    # Sent in sequence order, but the channel reorders: arrivals 1.05 s, 1.01 s, 1.03 s.
    inbox = _inbox(_FixedDelay({0: 50_000_000, 1: 10_000_000, 2: 30_000_000}))
    for sequence in range(3):
        inbox.accept(_payload("iv_1", sequence), send_ns=1_000_000_000, receiver_xy=RECEIVER_XY)
    assert [p.sequence for p in inbox.drain(1_020_000_000)] == [1]
    assert [p.sequence for p in inbox.drain(2_000_000_000)] == [2, 0]


def test_drain_interleaves_senders_by_arrival() -> None:
    inbox = _inbox(_FixedDelay({0: 20_000_000, 1: 0}))
    inbox.accept(_payload("iv_1", 0), send_ns=0, receiver_xy=RECEIVER_XY)  # arrives at 20 ms
    inbox.accept(_payload("iv_2", 1), send_ns=5_000_000, receiver_xy=RECEIVER_XY)  # arrives at 5 ms
    assert [(p.sender_id, p.sequence) for p in inbox.drain(10**9)] == [("iv_2", 1), ("iv_1", 0)]


def test_wait_for_returns_empty_when_announced_sequences_arrived() -> None:
    inbox = _inbox()
    inbox.accept(_payload("iv_1", 2), send_ns=0, receiver_xy=RECEIVER_XY)
    inbox.accept(_payload("iv_2", 0), send_ns=0, receiver_xy=RECEIVER_XY)
    assert inbox.wait_for({"iv_1": 2, "iv_2": 0}, timeout_s=0.05) == {}
    assert inbox.wait_for({"iv_1": 1}, timeout_s=0.05) == {}  # a later sequence covers earlier ones
    assert inbox.wait_for({}, timeout_s=0.05) == {}


def test_wait_for_reports_missing_peers_after_timeout() -> None:
    inbox = _inbox()
    inbox.accept(_payload("iv_1", 1), send_ns=0, receiver_xy=RECEIVER_XY)
    start = time.monotonic()
    missing = inbox.wait_for({"iv_1": 3, "iv_2": 0}, timeout_s=0.05)
    assert missing == {"iv_1": 3, "iv_2": 0}
    assert time.monotonic() - start >= 0.04


def test_wait_for_ignores_non_peers() -> None:
    assert _inbox().wait_for({"iv_9": 4}, timeout_s=0.05) == {}


def test_lost_packet_still_counts_as_seen_for_wait_for() -> None:
    # Lockstep must not stall on a packet the channel dropped: it was "seen" and declared lost.
    channel = mock.Mock(spec=["name", "deliver"])
    channel.deliver.return_value = Delivery(arrival_ns=None, reason="dropped")
    inbox = _inbox(channel)
    inbox.accept(_payload("iv_1", 0), send_ns=0, receiver_xy=RECEIVER_XY)
    assert inbox.wait_for({"iv_1": 0}, timeout_s=0.05) == {}


class _SignallingCondition(threading.Condition):
    """A condition that says when a thread starts waiting on it."""

    def __init__(self) -> None:
        super().__init__()
        self.waiting = threading.Event()

    def wait(self, timeout: float | None = None) -> bool:
        self.waiting.set()  # still holding the lock: a notifier cannot get in before the wait
        return super().wait(timeout)


def test_wait_for_woken_by_accept_from_another_thread() -> None:
    inbox = _inbox()
    condition = _SignallingCondition()
    inbox._cond = condition  # white-box: to accept only once the waiter is really blocked
    result: dict[str, dict[str, int]] = {}

    def waiter() -> None:
        result["missing"] = inbox.wait_for({"iv_1": 0}, timeout_s=JOIN_TIMEOUT_S)

    thread = threading.Thread(target=waiter, daemon=True)
    start = time.monotonic()
    thread.start()
    assert condition.waiting.wait(JOIN_TIMEOUT_S)
    inbox.accept(_payload("iv_1", 0), send_ns=0, receiver_xy=RECEIVER_XY)  # as a Zenoh callback would
    thread.join(JOIN_TIMEOUT_S)
    assert not thread.is_alive()
    assert result["missing"] == {}
    assert time.monotonic() - start < JOIN_TIMEOUT_S / 2  # woken by the accept, not by the timeout


def test_concurrent_accepts_are_all_counted() -> None:
    inbox = _inbox()
    payloads = {sender: [_payload(sender, seq) for seq in range(50)] for sender in ("iv_1", "iv_2")}

    def feed(sender: str) -> None:
        for payload in payloads[sender]:
            inbox.accept(payload, send_ns=0, receiver_xy=RECEIVER_XY)

    threads = [threading.Thread(target=feed, args=(sender,), daemon=True) for sender in payloads]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(JOIN_TIMEOUT_S)
        assert not thread.is_alive()
    assert inbox.received == 100 and not inbox.rejected
    assert inbox.wait_for({"iv_1": 49, "iv_2": 49}, timeout_s=0.05) == {}
    assert len(inbox.drain(1_000_000_000)) == 100


def test_dropping_channel_counts_loss_and_drains_nothing() -> None:
    channel = mock.Mock(spec=["name", "deliver"])
    channel.deliver.side_effect = [
        Delivery(arrival_ns=None, reason="dropped"),
        Delivery(arrival_ns=None, reason="out_of_range"),
        Delivery(arrival_ns=None),
    ]
    inbox = _inbox(channel)
    for sequence in range(3):
        inbox.accept(_payload("iv_1", sequence), send_ns=0, receiver_xy=RECEIVER_XY)
    assert inbox.lost_on_channel == {"dropped": 1, "out_of_range": 1, "lost": 1}
    assert inbox.received == 3  # decoded and accepted, then lost on the emulated link
    assert inbox.drain(10**15) == []
    assert channel.deliver.call_count == 3


def test_a_packet_sent_at_a_cycles_start_waits_for_the_next_cycle() -> None:
    inbox = _inbox()
    inbox.accept(_payload("iv_1", 0, send_ns=1_000), 1_000, RECEIVER_XY)
    inbox.accept(_payload("iv_1", 1, send_ns=2_000), 2_000, RECEIVER_XY)  # sent at the instant the cycle starts
    assert [p.sequence for p in inbox.drain(2_000, cycle=4)] == [0]
    assert [p.sequence for p in inbox.drain(3_000, cycle=5)] == [1]
    assert inbox.channel_log.used_cycle == [4, 5]  # which of the receiver's cycles used each packet


def test_only_announced_packets_are_drained_when_sequences_are_capped() -> None:
    """Lockstep hands the announced sequences to drain: a packet numbered above its sender's
    entry (a dead sender's last, unannounced broadcast) is held back, not used or lost."""
    inbox = _inbox()
    for sequence in (0, 1, 2):
        inbox.accept(_payload("iv_1", sequence, send_ns=10 + sequence), send_ns=10 + sequence, receiver_xy=RECEIVER_XY)
    inbox.accept(_payload("iv_2", 0, send_ns=10), send_ns=10, receiver_xy=RECEIVER_XY)
    capped = inbox.drain(100, max_sequence={"iv_1": 1})
    assert [(p.sender_id, p.sequence) for p in capped] == [("iv_1", 0), ("iv_2", 0), ("iv_1", 1)]  # iv_2: no entry, no cap
    assert [(p.sender_id, p.sequence) for p in inbox.drain(100)] == [("iv_1", 2)]  # held, not dropped


def test_freshness_is_judged_on_the_receivers_own_clock() -> None:
    inbox = Inbox("iv_0", ("iv_1",), IdealChannel(), freshness=Freshness(max_age_ns=500_000_000, future_tolerance_ns=100_000_000))
    inbox.accept(_payload("iv_1", 0, send_ns=1_000_000_000), 1_000_000_000, RECEIVER_XY)
    inbox.accept(_payload("iv_1", 1, send_ns=1_050_000_000), 1_050_000_000, RECEIVER_XY)
    # truly 100 ms old, but the receiver believes it is 600 ms later than it is: packet 0 looks stale
    assert inbox.drain(1_100_000_000, estimated_now_ns=1_700_000_000) == []
    assert inbox.rejected == {"stale": 2}
    inbox.accept(_payload("iv_1", 2, send_ns=1_200_000_000), 1_200_000_000, RECEIVER_XY)
    # a receiver whose estimate runs 300 ms behind sees the packet from its future
    assert inbox.drain(1_250_000_000, estimated_now_ns=950_000_000) == []
    assert inbox.rejected["future"] == 1


def test_peer_poses_come_from_used_packets_only() -> None:
    inbox = _inbox(_FixedDelay({0: 0, 1: 500_000_000}))
    inbox.accept(_payload("iv_1", 0, pose=(1.0, 2.0, 0.0)), 1_000_000_000, RECEIVER_XY)
    inbox.accept(_payload("iv_1", 1, pose=(5.0, 6.0, 0.0)), 1_100_000_000, RECEIVER_XY)  # still in flight
    assert inbox.peer_xy == {}  # nothing used yet: a pose in flight must not steer the sender's priority
    inbox.drain(1_200_000_000)
    assert inbox.peer_xy == {"iv_1": (1.0, 2.0)}


def test_stale_packet_rejected_when_it_becomes_usable() -> None:
    inbox = Inbox("iv_0", ("iv_1",), IdealChannel(), freshness=Freshness(max_age_ns=500_000_000, future_tolerance_ns=0))
    inbox.accept(_payload("iv_1", 0, send_ns=1_000_000_000), 1_000_000_000, RECEIVER_XY)
    inbox.accept(_payload("iv_1", 1, send_ns=1_400_000_000), 1_400_000_000, RECEIVER_XY)
    assert [p.sequence for p in inbox.drain(1_500_000_001)] == [1]  # 0 is 500 ms + 1 ns old by now
    assert inbox.rejected == {"stale": 1}


def test_future_dated_packet_rejected_beyond_the_clock_tolerance() -> None:
    inbox = Inbox("iv_0", ("iv_1",), IdealChannel(), freshness=Freshness(max_age_ns=10**9, future_tolerance_ns=100_000_000))
    # Stamped 150 ms and 50 ms ahead of the true send time (a sender clock running fast).
    inbox.accept(_payload("iv_1", 0, send_ns=1_150_000_000), 1_000_000_000, RECEIVER_XY)
    inbox.accept(_payload("iv_1", 1, send_ns=1_050_000_000), 1_000_000_000, RECEIVER_XY)
    assert [p.sequence for p in inbox.drain(1_000_000_001)] == [1]
    assert inbox.rejected == {"future": 1}


def test_stated_clock_offset_is_removed_before_the_freshness_check() -> None:
    forecasts_packet = _payload("iv_1", 0, send_ns=1_300_000_000)
    inbox = Inbox("iv_0", ("iv_1",), IdealChannel(), freshness=Freshness(max_age_ns=10**9, future_tolerance_ns=100_000_000))
    with mock.patch("vehicle_agent.inbox.decode_packet") as decode:
        from vehicle_agent.codec.packet import decode_packet

        packet = decode_packet(forecasts_packet)
        decode.return_value = dataclasses.replace(packet, clock_offset_ns=300_000_000)  # stamp is 300 ms ahead, and says so
        inbox.accept(forecasts_packet, 1_000_000_000, RECEIVER_XY)
    assert len(inbox.drain(1_000_000_001)) == 1 and not inbox.rejected


def test_realtime_packet_never_usable_before_it_really_arrived() -> None:
    inbox = _inbox(_FixedDelay({0: 20_000_000}))
    inbox.accept(_payload("iv_1", 0, send_ns=1_000_000_000), 1_000_000_000, RECEIVER_XY, received_ns=1_050_000_000)
    assert inbox.drain(1_049_999_999) == []
    assert len(inbox.drain(1_050_000_000)) == 1
    assert inbox.channel_log.delay_ns == [50_000_000]


def test_channel_log_records_delays_and_losses() -> None:
    channel = mock.Mock(spec=["name", "deliver"])
    channel.deliver.side_effect = [Delivery(arrival_ns=1_030_000_000), Delivery(arrival_ns=None, reason="dropped")]
    inbox = _inbox(channel)
    sizes = []
    for sequence in range(2):
        payload = _payload("iv_1", sequence)
        sizes.append(len(payload))
        inbox.accept(payload, 1_000_000_000, RECEIVER_XY)
    arrays = inbox.channel_log.arrays()
    assert arrays["channel_size_bytes"].tolist() == sizes
    assert arrays["channel_delay_ms"][0] == pytest.approx(30.0) and arrays["channel_delay_ms"][1] < 0
    assert arrays["channel_dropped"].tolist() == [False, True]
    assert inbox.channel_log.delay_percentiles_ms() == (pytest.approx(30.0), pytest.approx(30.0))


def test_rejected_by_reason_lists_every_reason() -> None:
    inbox = _inbox()
    inbox.accept(b"junk", 0, RECEIVER_XY)
    counts = inbox.rejected_by_reason()
    assert set(REJECTION_REASONS) <= set(counts) and counts["undecodable"] == 1 and sum(counts.values()) == 1


# --- signed packets: the receive path as the agent runs it -------------------------------------


def _signed_inbox(max_age_ns: int = 500_000_000, tolerance_ns: int = 100_000_000):
    from vehicle_agent.codec.signing import PacketVerifier, derive_keypair

    keys = {vehicle: derive_keypair(7, vehicle) for vehicle in ("iv_1", "iv_2", "intruder")}
    verifier = PacketVerifier({vehicle: keys[vehicle][1] for vehicle in ("iv_1", "iv_2")})
    inbox = Inbox("iv_0", ("iv_1", "iv_2"), IdealChannel(), verifier, Freshness(max_age_ns, tolerance_ns), NO_RATE_LIMIT)
    return inbox, {vehicle: private for vehicle, (private, _) in keys.items()}


def _signed(sender: str, sequence: int, private: bytes, send_ns: int = 1_000_000_000) -> bytes:
    from vehicle_agent.codec.packet import decode_packet, encode_within_budget
    from vehicle_agent.codec.signing import PacketSigner

    packet = dataclasses.replace(decode_packet(_payload(sender, sequence, send_ns)), sender_id=sender)
    return encode_within_budget(packet, PacketSigner(private), 1500).payload


def test_signed_packet_from_a_known_peer_is_accepted() -> None:
    inbox, keys = _signed_inbox()
    inbox.accept(_signed("iv_1", 0, keys["iv_1"]), 1_000_000_000, RECEIVER_XY)
    assert [p.sender_id for p in inbox.drain(1_000_000_001)] == ["iv_1"] and not inbox.rejected


def test_each_attack_is_rejected_under_its_reason() -> None:
    inbox, keys = _signed_inbox()
    good = _signed("iv_1", 5, keys["iv_1"])
    forged = bytearray(good)
    forged[len(forged) // 2] ^= 0x01  # one flipped bit in the signed body
    attacks = [
        (_signed("intruder", 0, keys["intruder"]), "unknown_sender"),  # a vehicle nobody gave a key
        (_signed("iv_2", 0, keys["intruder"]), "bad_signature"),  # claims to be iv_2, signed with another key
        (bytes(forged), None),  # rejected under a reason that depends on the byte hit
        (_payload("iv_1", 9), "bad_signature"),  # unsigned: a verifier-carrying inbox refuses it
    ]
    inbox.accept(good, 1_000_000_000, RECEIVER_XY)
    inbox.accept(good, 1_000_000_000, RECEIVER_XY)  # the same packet again: a replay
    for payload, _ in attacks:
        inbox.accept(payload, 1_000_000_000, RECEIVER_XY)
    counts = inbox.rejected_by_reason()
    # The flipped bit may land in the signature, the body or the sender id: some reason, never acceptance.
    # (a forged copy under a sequence already seen is refused as a replay, before its signature is checked)
    assert counts["replayed"] >= 1 and counts["unknown_sender"] >= 1 and counts["bad_signature"] >= 2
    assert sum(counts.values()) == 1 + len(attacks)
    assert [p.sequence for p in inbox.drain(1_000_000_001)] == [5]  # only the genuine packet, once


def test_replays_and_floods_are_refused_before_any_signature_is_verified() -> None:
    """The cheap checks come first: a replay, and packets beyond the sender's token bucket, cost
    no verification; the bucket refills with the receiver's time."""
    inbox, keys = _signed_inbox()
    inbox.admission = Admission(max_rate_hz=10.0, burst=3)
    verify = mock.Mock(wraps=inbox.verifier.verify)
    inbox.verifier.verify = verify  # type: ignore[method-assign]
    genuine = _signed("iv_1", 0, keys["iv_1"])
    inbox.accept(genuine, 1_000_000_000, RECEIVER_XY, now_ns=0)
    for _ in range(50):
        inbox.accept(genuine, 1_000_000_000, RECEIVER_XY, now_ns=0)  # replays
    assert verify.call_count == 1 and inbox.rejected["replayed"] == 50
    forged = [_signed("iv_1", sequence, keys["intruder"]) for sequence in range(1, 40)]  # fresh sequences, wrong key
    for payload in forged:
        inbox.accept(payload, 1_000_000_000, RECEIVER_XY, now_ns=0)
    assert verify.call_count == 1 + 2 and inbox.rejected["bad_signature"] == 2  # the bucket's two tokens left
    assert inbox.rejected["rate_limited"] == len(forged) - 2
    inbox.accept(_signed("iv_1", 50, keys["iv_1"]), 1_000_000_000, RECEIVER_XY, now_ns=100_000_000)  # 0.1 s later: one token
    assert [p.sequence for p in inbox.drain(1_000_000_001)] == [0, 50]
    other = _signed("iv_2", 0, keys["iv_2"])  # another sender's bucket is its own
    inbox.accept(other, 1_000_000_000, RECEIVER_XY, now_ns=100_000_000)
    assert [p.sender_id for p in inbox.drain(1_000_000_001)] == ["iv_2"]


def test_replays_and_rate_limited_packets_are_counted_without_a_decode() -> None:
    """A well-formed signed header is read by a peek: what admission refuses never reaches the
    decoder; a packet the peek cannot read (cut, garbage) still gets the decoder's reason."""
    inbox, keys = _signed_inbox()
    inbox.admission = Admission(max_rate_hz=10.0, burst=3)
    genuine = _signed("iv_1", 0, keys["iv_1"])
    inbox.accept(genuine, 1_000_000_000, RECEIVER_XY, now_ns=0)
    with mock.patch("vehicle_agent.inbox.decode_packet", side_effect=AssertionError("decoded")) as decode:
        for _ in range(20):
            inbox.accept(genuine, 1_000_000_000, RECEIVER_XY, now_ns=0)
        for sequence in range(1, 3):  # the bucket's two tokens left pass admission and are decoded (the mock refuses them)
            inbox.accept(_signed("iv_1", sequence, keys["iv_1"]), 1_000_000_000, RECEIVER_XY, now_ns=0)
        for sequence in range(3, 13):
            inbox.accept(_signed("iv_1", sequence, keys["iv_1"]), 1_000_000_000, RECEIVER_XY, now_ns=0)
    assert decode.call_count == 2 and inbox.rejected["decoder_error"] == 2
    assert inbox.rejected["replayed"] == 20 and inbox.rejected["rate_limited"] == 10
    inbox.accept(genuine[:50], 1_000_000_000, RECEIVER_XY, now_ns=0)
    inbox.accept(_signed("iv_9", 0, keys["intruder"]), 1_000_000_000, RECEIVER_XY, now_ns=0)  # not a peer: the decoder says so
    assert inbox.rejected["undecodable"] == 1 and inbox.rejected["unknown_sender"] == 1


def test_the_receivers_position_is_asked_only_for_packets_that_pass() -> None:
    inbox = _inbox()
    where = mock.Mock(return_value=RECEIVER_XY)
    inbox.accept(b"junk", 5, where)
    inbox.accept(_payload("iv_1", 0, send_ns=7), 7, where)
    where.assert_called_once_with(7)


def test_admission_must_have_a_positive_rate_and_room_for_a_packet() -> None:
    with pytest.raises(ValueError, match="max_rate_hz"):
        Admission(max_rate_hz=0.0)
    with pytest.raises(ValueError, match="burst"):
        Admission(burst=0.5)


def test_signed_stale_and_future_packets_are_rejected_at_drain() -> None:
    inbox, keys = _signed_inbox(max_age_ns=300_000_000, tolerance_ns=100_000_000)
    inbox.accept(_signed("iv_1", 0, keys["iv_1"], send_ns=1_000_000_000), 1_000_000_000, RECEIVER_XY)
    inbox.accept(_signed("iv_2", 0, keys["iv_2"], send_ns=1_700_000_000), 1_400_000_000, RECEIVER_XY)  # 300 ms ahead
    assert inbox.drain(1_400_000_001) == []
    assert inbox.rejected == {"stale": 1, "future": 1}


def test_a_realtime_receiver_sheds_what_is_stale_on_arrival_unverified_and_unheld_by_the_stop() -> None:
    """A receiver that fell behind: a packet already older than max_age on its clock when it
    arrives is counted stale on its header alone (no verification, no decode, no token, no
    replay state), and the stop's wait does not wait for it."""
    inbox, keys = _signed_inbox(max_age_ns=300_000_000, tolerance_ns=100_000_000)
    verify = mock.Mock(wraps=inbox.verifier.verify)
    inbox.verifier.verify = verify  # type: ignore[method-assign]
    stale = _signed("iv_1", 4, keys["iv_1"], send_ns=1_000_000_000)
    forged_stale = _signed("iv_2", 9, keys["intruder"], send_ns=1_000_000_000)
    with mock.patch("vehicle_agent.inbox.decode_packet", side_effect=AssertionError("decoded")):
        inbox.accept(stale, 1_000_000_000, RECEIVER_XY, received_ns=1_400_000_000, estimated_now_ns=1_300_000_001)
        inbox.accept(forged_stale, 1_000_000_000, RECEIVER_XY, received_ns=1_400_000_000, estimated_now_ns=1_300_000_001)
    assert verify.call_count == 0 and inbox.rejected == {"stale": 2} and inbox.received == 0
    assert inbox.wait_for({"iv_1": 4}, timeout_s=0.0) == {}  # arrived and shed: nothing to wait for
    # exactly at max_age it is not stale (drain's rule), and an unverified shed sequence refuses nothing:
    # the same sender's genuine, older-numbered packet still passes
    fresh = _signed("iv_1", 2, keys["iv_1"], send_ns=1_000_000_000)
    inbox.accept(fresh, 1_000_000_000, RECEIVER_XY, received_ns=1_300_000_000, estimated_now_ns=1_300_000_000)
    assert inbox.received == 1 and verify.call_count == 1
    assert [p.sequence for p in inbox.drain(1_300_000_000, estimated_now_ns=1_300_000_000)] == [2]
    # a shed packet arrived: it is not counted among the packets that never did (sequence gaps)
    inbox.accept(_signed("iv_1", 6, keys["iv_1"], send_ns=1_500_000_000), 1_500_000_000, RECEIVER_XY, estimated_now_ns=1_500_000_000)
    assert inbox.sequence_gaps == 3 - 1  # 3, 4, 5 skipped after 2; 4 was shed
    # without a receiver's estimate (lockstep) freshness is judged at drain only, as before
    late = _signed("iv_1", 7, keys["iv_1"], send_ns=1_000_000_000)
    inbox.accept(late, 1_000_000_000, RECEIVER_XY, received_ns=1_400_000_000)
    assert inbox.received == 3 and inbox.rejected == {"stale": 2}


# --- property: the receive path accepts exactly the fresh, authentic, new packets -------------

NOW_NS = 10_000_000_000
_EVENTS = st.lists(
    st.tuples(
        st.sampled_from(["iv_1", "iv_2", "intruder"]),  # sender; the intruder has a key nobody was given
        st.integers(0, 12),  # sequence number
        st.integers(-1_500, 500),  # stamp relative to the receiver's time, ms (negative: older)
        st.booleans(),  # a bit flipped in the signature on the way
    ),
    max_size=16,
)


@settings(deadline=None, max_examples=40, suppress_health_check=[HealthCheck.too_slow])
@given(_EVENTS)
def test_inbox_accepts_exactly_the_fresh_authentic_new_packets(events: list[tuple[str, int, int, bool]]) -> None:
    inbox, keys = _signed_inbox(max_age_ns=1_000_000_000, tolerance_ns=200_000_000)
    expected: collections.Counter[str] = collections.Counter()
    accepted: list[tuple[str, int]] = []
    highest = {"iv_1": -1, "iv_2": -1}
    for sender, sequence, stamp_ms, tampered in events:
        stamp_ns = NOW_NS + stamp_ms * 1_000_000
        payload = bytearray(_signed(sender, sequence, keys[sender], send_ns=stamp_ns))
        if tampered:
            payload[-1] ^= 0x01  # the signature is the last 64 bytes
        inbox.accept(bytes(payload), NOW_NS - 50_000_000, RECEIVER_XY)
        # The reference: who may send, then order (cheap, before the signature), then
        # authenticity, then freshness at drain.
        if sender == "intruder":
            expected["unknown_sender"] += 1
        elif sequence <= highest[sender]:
            expected["replayed"] += 1
        elif tampered:
            expected["bad_signature"] += 1
        else:
            highest[sender] = sequence
            if -stamp_ms * 1_000_000 > 1_000_000_000:
                expected["stale"] += 1
            elif stamp_ms * 1_000_000 > 200_000_000:
                expected["future"] += 1
            else:
                accepted.append((sender, sequence))
    drained = inbox.drain(NOW_NS)
    assert sorted((p.sender_id, p.sequence) for p in drained) == sorted(accepted)
    assert {reason: n for reason, n in inbox.rejected_by_reason().items() if n} == dict(expected)


def test_a_closed_inbox_counts_late_packets_and_changes_nothing_else() -> None:
    inbox = _inbox()
    inbox.accept(_payload("iv_1", 0, send_ns=5), 5, RECEIVER_XY)
    inbox.close()
    inbox.accept(_payload("iv_1", 1, send_ns=6), 6, RECEIVER_XY)
    inbox.accept(b"junk", 6, RECEIVER_XY)
    assert inbox.after_close == 2 and inbox.received == 1 and not inbox.rejected
    assert len(inbox.channel_log.sender) == 1


def test_a_peer_is_taken_only_once_it_is_known() -> None:
    """The agent's hook (vehicle_agent/runtime.py: a vehicle of the run whose alive token appeared)
    decides; a peer that became known stays taken."""
    known: set[str] = set()
    inbox = Inbox("iv_0", ("iv_1", "iv_2"), IdealChannel(), admission=NO_RATE_LIMIT, known_sender=known.__contains__)
    inbox.accept(_payload("iv_1", 0), send_ns=1_000_000_000, receiver_xy=RECEIVER_XY)
    assert inbox.rejected == {"unknown_sender": 1} and inbox.received == 0
    known.add("iv_1")
    inbox.accept(_payload("iv_1", 1), send_ns=1_000_000_000, receiver_xy=RECEIVER_XY)
    inbox.accept(_payload("iv_9", 0), send_ns=1_000_000_000, receiver_xy=RECEIVER_XY)  # known is not enough: a vehicle of the run
    known.add("iv_9")
    inbox.accept(_payload("iv_9", 1), send_ns=1_000_000_000, receiver_xy=RECEIVER_XY)
    assert inbox.received_by_sender == {"iv_1": 1} and inbox.rejected == {"unknown_sender": 3}


def test_packets_sent_before_the_receiver_could_hear_them_are_not_taken() -> None:
    inbox = _inbox()
    inbox.heard_from_ns = 3_000_000_000
    inbox.accept(_payload("iv_1", 0, send_ns=2_999_999_999), send_ns=2_999_999_999, receiver_xy=RECEIVER_XY)
    inbox.accept(_payload("iv_1", 1, send_ns=3_000_000_000), send_ns=3_000_000_000, receiver_xy=RECEIVER_XY)
    assert inbox.rejected == {"before_join": 1} and inbox.received_by_sender == {"iv_1": 1}
    assert inbox.rejected_by_reason()["before_join"] == 1
