"""The inbox with certificates: packets held while their sender's certificate is fetched, released
or counted by reason once it is in, and the fetch budget per sender."""

from __future__ import annotations

import dataclasses

import numpy as np

from netem.channel import IdealChannel
from tests.unit.vehicle_agent.test_inbox import one_target_forecasts
from vehicle_agent.codec.certificates import Authority, Certificate, CertificateStore
from vehicle_agent.codec.packet import ForecastPacket, encode_packet
from vehicle_agent.codec.signing import PacketSigner, derive_keypair
from vehicle_agent.inbox import MAX_HELD_PER_SENDER, REJECTION_REASONS, Admission, Inbox

AUTHORITY = Authority.from_seed(11)
RECEIVER_XY = (0.0, 0.0)
NOW_NS = 1_000_000_000
KEYS = {vehicle: derive_keypair(11, vehicle) for vehicle in ("iv_1", "iv_2", "iv_3")}


def _certificate(vehicle: str = "iv_1", serial: int = 0, valid_until_ns: int = 10**12, authority: Authority = AUTHORITY) -> Certificate:
    return authority.issue(vehicle, KEYS[vehicle][1], 0, valid_until_ns, serial)


def _payload(sender: str, sequence: int, digest: int, private: bytes | None = None) -> bytes:
    forecasts = one_target_forecasts(NOW_NS)
    packet = ForecastPacket(sender, sequence, NOW_NS, (30.0, 40.0, 0.0), forecasts, certificate_digest=digest)
    return encode_packet(packet, PacketSigner(private if private is not None else KEYS[sender][0]))


def _inbox(
    revoked_vehicles: tuple[str, ...] = (), revoked_digests: tuple[int, ...] = (), admission: Admission = Admission()
) -> tuple[Inbox, list[str]]:
    store = CertificateStore(AUTHORITY.public_key_bytes, revoked_vehicles, revoked_digests)
    inbox = Inbox("iv_0", ("iv_1", "iv_2", "iv_3"), IdealChannel(), admission=admission, certificates=store)
    asked: list[str] = []
    inbox.fetch_certificate = asked.append  # the agent's fetcher only enqueues; the test answers
    return inbox, asked


def _accept(inbox: Inbox, payload: bytes, now_ns: int = NOW_NS) -> None:
    inbox.accept(payload, NOW_NS, RECEIVER_XY, now_ns=now_ns)


def test_a_packet_is_held_until_its_certificate_is_fetched_then_used() -> None:
    inbox, asked = _inbox()
    certificate = _certificate()
    for sequence in (1, 2, 3):
        _accept(inbox, _payload("iv_1", sequence, certificate.digest))
    assert asked == ["iv_1"]  # one fetch for the three packets
    assert inbox.received == 0 and inbox.wait_for({"iv_1": 3}, timeout_s=0.0) == {"iv_1": 3}  # held: not yet received
    inbox.certificate_fetched("iv_1", certificate.encode())
    assert inbox.received == 3 and inbox.wait_for({"iv_1": 3}, timeout_s=0.0) == {}
    assert [p.sequence for p in inbox.drain(NOW_NS + 1)] == [1, 2, 3]
    _accept(inbox, _payload("iv_1", 4, certificate.digest))  # cached now: no fetch, no hold
    assert asked == ["iv_1"] and inbox.received == 4 and sum(inbox.rejected.values()) == 0
    summary = inbox.certificate_summary()
    assert (summary["fetches"], summary["fetched"], summary["held"], summary["cached"]) == (1, 1, 3, 1)


def test_held_packets_are_counted_by_the_fetch_outcome() -> None:
    inbox, asked = _inbox(revoked_digests=(_certificate("iv_3", serial=5).digest,))
    genuine = _certificate()
    _accept(inbox, _payload("iv_1", 1, digest=0x1234))  # a digest the sender's certificate does not have
    _accept(inbox, _payload("iv_1", 2, genuine.digest))
    inbox.certificate_fetched("iv_1", genuine.encode())
    assert inbox.rejected["unknown_certificate"] == 1 and inbox.received == 1
    # a wrongly signed certificate (another authority): its packets are bad_certificate
    forged = _certificate("iv_2", authority=Authority.from_seed(12))
    _accept(inbox, _payload("iv_2", 1, forged.digest))
    inbox.certificate_fetched("iv_2", forged.encode())
    assert inbox.rejected["bad_certificate"] == 1
    _accept(inbox, _payload("iv_2", 2, forged.digest))  # remembered: no second fetch
    assert inbox.rejected["bad_certificate"] == 2 and asked == ["iv_1", "iv_2"]
    # no answer in time: unknown_certificate
    _accept(inbox, _payload("iv_3", 1, _certificate("iv_3").digest))
    inbox.certificate_fetched("iv_3", None)
    assert inbox.rejected["unknown_certificate"] == 2 and inbox.certificate_summary()["fetch_failed"] == 1
    # a revoked digest is refused at once, fetched or not
    _accept(inbox, _payload("iv_3", 2, _certificate("iv_3", serial=5).digest))
    assert inbox.rejected["revoked_certificate"] == 1 and asked == ["iv_1", "iv_2", "iv_3"]
    assert set(inbox.rejected_by_reason()) == set(REJECTION_REASONS)


def test_expired_certificate_is_judged_on_the_receiver_time() -> None:
    inbox, _ = _inbox()
    short = _certificate(valid_until_ns=NOW_NS + 5)
    _accept(inbox, _payload("iv_1", 1, short.digest))
    inbox.certificate_fetched("iv_1", short.encode())
    _accept(inbox, _payload("iv_1", 2, short.digest), now_ns=NOW_NS + 6)
    assert inbox.received == 1 and inbox.rejected["expired_certificate"] == 1


def test_a_revoked_vehicle_is_refused_without_a_fetch_and_not_waited_for() -> None:
    inbox, asked = _inbox(revoked_vehicles=("iv_3",))
    _accept(inbox, _payload("iv_3", 1, _certificate("iv_3").digest))
    assert inbox.rejected["revoked_certificate"] == 1 and not asked
    assert inbox.wait_for({"iv_3": 1}, timeout_s=0.0) == {}  # lockstep does not wait for what can never pass


def test_the_hold_is_bounded_and_fetches_are_rate_limited_per_sender() -> None:
    inbox, asked = _inbox(admission=Admission(max_rate_hz=1e6, burst=1e6, fetch_rate_hz=0.5, fetch_burst=2))
    certificate = _certificate()
    for sequence in range(1, MAX_HELD_PER_SENDER + 9):
        _accept(inbox, _payload("iv_1", sequence, certificate.digest))
    assert asked == ["iv_1"] and inbox.rejected["unknown_certificate"] == 8 and inbox.certificate_summary()["hold_full"] == 8
    inbox.certificate_fetched("iv_1", certificate.encode())
    assert inbox.received == MAX_HELD_PER_SENDER
    # a flood of random digests under the sender's name: one more fetch (the budget's second
    # token; its packets held meanwhile), then refused at once until the budget refills on the
    # receiver's clock
    rng = np.random.default_rng(0)
    base = MAX_HELD_PER_SENDER + 10
    for k in range(20):
        _accept(inbox, _payload("iv_1", base + k, int(rng.integers(1, 2**63))))
    assert asked == ["iv_1", "iv_1"]
    inbox.certificate_fetched("iv_1", certificate.encode())
    assert inbox.rejected["unknown_certificate"] == 8 + 20
    for k in range(5):
        _accept(inbox, _payload("iv_1", base + 20 + k, int(rng.integers(1, 2**63))))
    assert asked == ["iv_1", "iv_1"] and inbox.certificate_summary()["fetch_rate_limited"] == 5
    assert inbox.rejected["unknown_certificate"] == 8 + 20 + 5
    _accept(inbox, _payload("iv_1", base + 30, digest=77), now_ns=NOW_NS + 2_000_000_000)  # 2 s later: one token again
    assert asked == ["iv_1", "iv_1", "iv_1"]


def test_strangers_cost_no_state_and_close_counts_what_is_still_held() -> None:
    inbox, asked = _inbox()
    stranger = dataclasses.replace(_certificate(), vehicle_id="iv_9")
    _accept(inbox, _payload("iv_1", 1, stranger.digest, private=KEYS["iv_1"][0]).replace(b"iv_1", b"iv_9"))
    assert inbox.rejected["unknown_sender"] == 1 and not asked and "iv_9" not in inbox._tokens
    _accept(inbox, _payload("iv_2", 1, _certificate("iv_2").digest))
    assert asked == ["iv_2"]
    inbox.close()
    assert inbox.rejected["unknown_certificate"] == 1
    inbox.certificate_fetched("iv_2", _certificate("iv_2").encode())  # the answer after the stop changes nothing
    assert inbox.received == 0 and inbox.rejected["unknown_certificate"] == 1


def test_a_held_packet_overtaken_by_a_newer_one_is_still_delivered_once() -> None:
    """The fetch's answer is cached, then a newer packet of the sender passes (on another thread)
    before the held one is released: the held one is still delivered (not refused as replayed),
    lockstep waits for it meanwhile, and a copy of a held packet counts as replayed."""
    inbox, asked = _inbox()
    certificate = _certificate()
    _accept(inbox, _payload("iv_1", 1, certificate.digest))
    _accept(inbox, _payload("iv_1", 1, certificate.digest))  # a copy of the held packet
    assert inbox.rejected["replayed"] == 1
    assert inbox.certificates is not None and inbox.certificates.add("iv_1", certificate.encode())[1] is None  # cached ...
    _accept(inbox, _payload("iv_1", 2, certificate.digest))  # ... and a newer packet passes at once
    assert inbox.received == 1 and inbox.wait_for({"iv_1": 2}, timeout_s=0.0) == {"iv_1": 2}  # sequence 1 is still held
    inbox.certificate_fetched("iv_1", certificate.encode())
    assert inbox.received == 2 and inbox.rejected["replayed"] == 1 and asked == ["iv_1"]
    assert inbox.wait_for({"iv_1": 2}, timeout_s=0.0) == {}
    assert [p.sequence for p in inbox.drain(NOW_NS + 1)] == [1, 2]
    _accept(inbox, _payload("iv_1", 1, certificate.digest))  # delivered once: now a replay like any other
    assert inbox.received == 2 and inbox.rejected["replayed"] == 2
    # 1 came after 2, the first taken: no gap was counted before it, none is taken back
    assert inbox.sequence_gaps == 0


def test_a_held_packet_released_inside_a_counted_gap_fills_it() -> None:
    inbox, _ = _inbox()
    certificate = _certificate()
    _accept(inbox, _payload("iv_1", 3, certificate.digest))  # held for the certificate
    assert inbox.certificates is not None and inbox.certificates.add("iv_1", certificate.encode())[1] is None
    for sequence in (2, 4):  # 2 is the first taken; 4 leaves 3 as a gap
        _accept(inbox, _payload("iv_1", sequence, certificate.digest))
    assert inbox.sequence_gaps == 1
    inbox.certificate_fetched("iv_1", certificate.encode())  # 3 released: it arrived after all
    assert inbox.received == 3 and inbox.sequence_gaps == 0


def test_packets_under_a_revoked_or_unknown_certificate_or_on_another_key_take_none_of_the_senders_tokens() -> None:
    """Only packets under the sender's valid certificate, on its own key, spend its rate limit: a
    flood of the others leaves its genuine packets through."""
    inbox, asked = _inbox(revoked_digests=(0xBAD,), admission=Admission(max_rate_hz=10.0, burst=3))
    certificate = _certificate()
    inbox.certificate_fetched("iv_1", certificate.encode())
    for sequence in range(1, 41):
        inbox.accept(_payload("iv_1", sequence, 0xBAD), NOW_NS, RECEIVER_XY, now_ns=NOW_NS, key_sender="iv_1")  # revoked
        inbox.accept(_payload("iv_1", 100 + sequence, certificate.digest), NOW_NS, RECEIVER_XY, now_ns=NOW_NS, key_sender="rogue")
    for sequence in range(200, 203):  # the bucket's three tokens are all still there
        inbox.accept(_payload("iv_1", sequence, certificate.digest), NOW_NS, RECEIVER_XY, now_ns=NOW_NS, key_sender="iv_1")
    assert inbox.rejected["revoked_certificate"] == 40 and inbox.rejected["wrong_key"] == 40
    assert inbox.rejected["rate_limited"] == 0 and inbox.received_by_sender["iv_1"] == 3
    inbox.accept(_payload("iv_1", 203, certificate.digest), NOW_NS, RECEIVER_XY, now_ns=NOW_NS, key_sender="iv_1")
    assert inbox.rejected["rate_limited"] == 1 and not asked


def test_a_peer_s_certificate_is_prefetched_once_when_it_appears() -> None:
    """The agent asks for a peer's certificate on its alive token: one fetch, none for a stranger,
    a revoked vehicle or a peer already cached; a packet arriving while it is under way is held
    (no second fetch) and goes through with the answer."""
    inbox, asked = _inbox(revoked_vehicles=("iv_3",))
    certificate = _certificate()
    for name in ("iv_1", "iv_1", "intruder", "iv_3"):
        inbox.prefetch_certificate(name, NOW_NS)
    assert asked == ["iv_1"]
    _accept(inbox, _payload("iv_1", 1, certificate.digest))  # its first packet, before the answer
    assert asked == ["iv_1"] and inbox.received == 0
    inbox.certificate_fetched("iv_1", certificate.encode())
    assert inbox.received == 1 and inbox.wait_for({"iv_1": 1}, timeout_s=0.0) == {}
    inbox.prefetch_certificate("iv_1", NOW_NS)  # cached: nothing more to ask
    _accept(inbox, _payload("iv_1", 2, certificate.digest))
    assert asked == ["iv_1"] and inbox.received == 2
    summary = inbox.certificate_summary()
    assert (summary["fetches"], summary["fetched"], summary["held"], summary["cached"]) == (1, 1, 1, 1)


def test_a_prefetch_answered_before_any_packet_leaves_nothing_to_hold() -> None:
    inbox, asked = _inbox()
    certificate = _certificate()
    inbox.prefetch_certificate("iv_1", NOW_NS)
    inbox.certificate_fetched("iv_1", certificate.encode())
    _accept(inbox, _payload("iv_1", 1, certificate.digest))
    assert asked == ["iv_1"] and inbox.received == 1 and inbox.certificate_summary()["held"] == 0
    inbox.prefetch_certificate("iv_2", NOW_NS)
    inbox.certificate_fetched("iv_2", None)  # unanswered: its first packet asks again, within its budget
    _accept(inbox, _payload("iv_2", 1, _certificate("iv_2").digest))
    assert asked == ["iv_1", "iv_2", "iv_2"]
