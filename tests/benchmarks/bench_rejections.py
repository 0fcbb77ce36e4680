"""Benchmark: CPU time per packet of the receive path (Inbox.accept) by how it ends, in process.

Packets claim a peer's name and pass the header parse; each kind then stops at its check:
replayed and rate_limited (admission), revoked_certificate and unknown_certificate (the
certificate lookup; unknown: the sender's fetch budget spent and its hold full, so refused at
once), bad_signature (a cached certificate, a wrong signature: one Ed25519 verification), and
accepted packets for reference (verification and the whole decode). Prints microseconds per
packet (thread CPU time, the best of 3 rounds).
Usage: python tests/benchmarks/bench_rejections.py [--packets 5000]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # run from anywhere in the checkout

from netem.channel import IdealChannel
from tests.integration.support import resigned
from tests.unit.vehicle_agent.codec.support import make_packet, random_forecasts
from vehicle_agent.codec.certificates import Authority, CertificateStore
from vehicle_agent.codec.packet import encode_packet
from vehicle_agent.codec.signing import PacketSigner, derive_keypair
from vehicle_agent.inbox import Admission, Inbox

AUTHORITY = Authority.from_seed(0)
NOW_NS = 1_700_000_000_000_000_000


def _inbox(admission: Admission, store: CertificateStore) -> Inbox:
    inbox = Inbox("iv_0", ("iv_1",), IdealChannel(), admission=admission, certificates=store)
    inbox.fetch_certificate = lambda sender: None
    return inbox


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--packets", type=int, default=5000, help="packets of each kind per round")
    n = parser.parse_args().packets
    private, public = derive_keypair(0, "iv_1")
    signer = PacketSigner(private)
    certificate = AUTHORITY.issue("iv_1", public, 0, 2**63 - 1)
    revoked = AUTHORITY.issue("iv_1", public, 0, 2**63 - 1, serial=9)
    forecasts = random_forecasts(np.random.default_rng(0), 22, 30)  # a default-scenario-sized packet
    genuine = encode_packet(
        dataclasses.replace(make_packet(forecasts, sender_id="iv_1", sequence=0), certificate_digest=certificate.digest), signer
    )
    rogue = PacketSigner(bytes(range(1, 33)))
    unlimited = Admission(max_rate_hz=1e12, burst=1e12, fetch_rate_hz=1e-9, fetch_burst=1)

    def store() -> CertificateStore:
        cache = CertificateStore(AUTHORITY.public_key_bytes, revoked_digests=[revoked.digest])
        cache.add("iv_1", certificate.encode())
        return cache

    def kind(admission: Admission, payload_of: Callable[[int], bytes], prepare: Callable[[Inbox], None] = lambda inbox: None):
        def run() -> tuple[float, dict[str, int]]:
            inbox = _inbox(admission, store())
            prepare(inbox)
            payloads = [payload_of(k) for k in range(n)]
            started = time.thread_time()
            for payload in payloads:
                inbox.accept(payload, NOW_NS, (0.0, 0.0), now_ns=NOW_NS)
            return time.thread_time() - started, {r: c for r, c in inbox.rejected.items() if c}

        return run

    def fill_hold(inbox: Inbox) -> None:  # one fetch under way, its hold full: every other unknown digest is refused at once
        for k in range(40):
            inbox.accept(resigned(genuine, rogue, 10**6 + k, 10**7 + k), NOW_NS, (0.0, 0.0), now_ns=NOW_NS)
        inbox.rejected.clear()

    kinds = {
        "replayed": kind(unlimited, lambda k: genuine, lambda inbox: inbox.accept(genuine, NOW_NS, (0.0, 0.0), now_ns=NOW_NS)),
        "rate_limited": kind(Admission(max_rate_hz=1e-9, burst=1), lambda k: resigned(genuine, signer, certificate.digest, k + 1)),
        "revoked_certificate": kind(unlimited, lambda k: resigned(genuine, rogue, revoked.digest, k + 1)),
        "unknown_certificate": kind(unlimited, lambda k: resigned(genuine, rogue, 2**40 + k, k + 1), fill_hold),
        "bad_signature": kind(unlimited, lambda k: resigned(genuine, rogue, certificate.digest, k + 1)),
        "accepted": kind(unlimited, lambda k: resigned(genuine, signer, certificate.digest, k + 1)),
    }
    for name, run in kinds.items():
        rounds = [run() for _ in range(3)]
        best = min(seconds for seconds, _ in rounds)
        print(f"{name:>20}: {best / n * 1e6:7.1f} us/packet  (counted {rounds[0][1] or {'received': n}})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
