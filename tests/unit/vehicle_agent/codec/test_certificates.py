"""Vehicle certificates: encoding, the authority, the receiver's store and its rejection reasons,
and packets that name their sender's certificate."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest

from tests.unit.vehicle_agent.codec.support import make_packet, random_forecasts
from vehicle_agent.codec.certificates import (
    CERTIFICATE_REASONS,
    MIN_CERTIFICATE_BYTES,
    Authority,
    Certificate,
    CertificateError,
    CertificateStore,
    certificate_digest,
    certificate_from_hex,
    decode_certificate,
    digest_from_hex,
    digest_to_hex,
)
from vehicle_agent.codec.packet import REASONS, CertificateUnknown, PacketError, decode_packet, encode_packet
from vehicle_agent.codec.signing import PacketSigner, derive_keypair

AUTHORITY = Authority.from_seed(5)
PRIVATE, PUBLIC = derive_keypair(5, "iv_1")
WINDOW = (1_000, 9_000)


def _issue(vehicle: str = "iv_1", public: bytes = PUBLIC, serial: int = 0, authority: Authority = AUTHORITY) -> Certificate:
    return authority.issue(vehicle, public, *WINDOW, serial=serial)


def test_round_trip_and_digest() -> None:
    certificate = _issue(serial=3)
    encoded = certificate.encode()
    assert len(encoded) == MIN_CERTIFICATE_BYTES - 1 + len("iv_1")
    assert decode_certificate(encoded) == certificate == certificate_from_hex(encoded.hex())
    assert certificate.digest == certificate_digest(encoded) == int.from_bytes(hashlib.sha256(encoded).digest()[:8], "big")
    assert digest_from_hex(digest_to_hex(certificate.digest)) == certificate.digest
    # the same inputs give the same certificate (Ed25519 is deterministic); another serial another digest
    assert _issue(serial=3).encode() == encoded and _issue(serial=4).digest != certificate.digest
    assert certificate.valid_at(1_000) and certificate.valid_at(9_000) and not certificate.valid_at(9_001) and not certificate.valid_at(999)


@pytest.mark.parametrize(
    ("mangle", "message"),
    [
        (lambda b: b[:10], "bytes"),
        (lambda b: b + b"\x00" * 300, "bytes"),
        (lambda b: b"\x02" + b[1:], "version 2"),
        (lambda b: b[:-1], "does not hold"),
        (lambda b: b[:53] + b"\x00" + b[54:], "does not hold"),  # id length 0
        (lambda b: b[:54] + b"\xff\xfe" + b[56:], "not UTF-8"),
    ],
    ids=["short", "long", "version", "truncated", "no-id", "not-utf8"],
)
def test_malformed_bytes_raise_a_clear_error(mangle, message: str) -> None:
    with pytest.raises(CertificateError, match=message):
        decode_certificate(mangle(_issue().encode()))


def test_inverted_window_and_bad_hex_are_refused() -> None:
    with pytest.raises(CertificateError, match="empty"):
        AUTHORITY.issue("iv_1", PUBLIC, 10, 5)
    with pytest.raises(CertificateError, match="hex digits"):
        certificate_from_hex("zz")
    with pytest.raises(CertificateError, match="16 hex digits"):
        digest_from_hex("abc")


def test_authority_from_seed_is_reproducible_and_from_a_key_file(tmp_path: Path) -> None:
    assert Authority.from_seed(5).public_key_bytes == AUTHORITY.public_key_bytes != Authority.from_seed(6).public_key_bytes
    path = tmp_path / "authority.key"
    path.write_text("ab" * 32 + "\n")
    assert Authority.from_key_file(path).public_key_bytes == Authority(bytes.fromhex("ab" * 32)).public_key_bytes
    path.write_text("ab" * 31)
    with pytest.raises(CertificateError, match=r"authority key file .* must hold 64 hex digits"):
        Authority.from_key_file(path)
    with pytest.raises(CertificateError, match="does not exist"):
        Authority.from_key_file(tmp_path / "missing.key")


def test_store_caches_a_verified_certificate_and_answers_its_key() -> None:
    store = CertificateStore(AUTHORITY.public_key_bytes)
    certificate = _issue()
    assert store.lookup("iv_1", certificate.digest, 5_000) == "unknown_certificate"
    assert store.add("iv_1", certificate.encode()) == (certificate.digest, None)
    key = store.lookup("iv_1", certificate.digest, 5_000)
    assert not isinstance(key, str)
    assert key.verifies(PacketSigner(PRIVATE).sign(b"body"), b"body")  # the certified key
    assert not key.verifies(PacketSigner(PRIVATE).sign(b"body"), b"other")
    assert store.added == 1 and store.add("iv_1", certificate.encode()) == (certificate.digest, None) and store.added == 1


def test_store_rejection_reasons() -> None:
    good = _issue()
    revoked_one = _issue(serial=9)
    store = CertificateStore(AUTHORITY.public_key_bytes, revoked_vehicles=["iv_3"], revoked_digests=[revoked_one.digest])
    assert store.add("iv_1", good.encode())[1] is None
    # outside the window, judged on the receiver's time
    assert store.lookup("iv_1", good.digest, 999) == store.lookup("iv_1", good.digest, 9_001) == "expired_certificate"
    # another vehicle's certificate under this sender's name
    assert store.lookup("iv_2", good.digest, 5_000) == "bad_certificate"
    # revoked by digest (even before it was ever fetched) and by vehicle
    assert store.lookup("iv_1", revoked_one.digest, 5_000) == "revoked_certificate"
    assert store.add("iv_1", revoked_one.encode())[1] == "revoked_certificate"
    iv_3 = _issue("iv_3", derive_keypair(5, "iv_3")[1])
    assert store.add("iv_3", iv_3.encode())[1] == "revoked_certificate"
    assert store.lookup("iv_3", iv_3.digest, 5_000) == "revoked_certificate"
    # wrongly signed: another authority; malformed; fetched under another id: refused and remembered
    forged = _issue(authority=Authority.from_seed(6))
    assert store.add("iv_1", forged.encode()) == (forged.digest, "bad_certificate")
    assert store.lookup("iv_1", forged.digest, 5_000) == "bad_certificate"
    assert store.add("iv_1", b"\x01" * 40)[1] == "bad_certificate"
    assert store.add("iv_2", _issue(serial=1).encode())[1] == "bad_certificate"
    tampered = bytearray(good.encode())
    tampered[20] ^= 1  # inside the public key: the authority's signature no longer matches
    assert store.add("iv_1", bytes(tampered))[1] == "bad_certificate"
    refused = {"refused_expired_certificate": 0, "refused_revoked_certificate": 2, "refused_bad_certificate": 4}
    assert store.counters() == {"cached": 1, **refused}
    assert set(CERTIFICATE_REASONS) <= set(REASONS)


def _certified_lookup(store: CertificateStore, now_ns: int = 5_000):
    return lambda sender, digest: store.lookup(sender, digest, now_ns)


def _signed_packet(certificate: Certificate, private: bytes = PRIVATE, sender: str = "iv_1", sequence: int = 4) -> bytes:
    packet = make_packet(random_forecasts(np.random.default_rng(3), 3, 4), sender_id=sender, sequence=sequence)
    return encode_packet(dataclasses.replace(packet, certificate_digest=certificate.digest), PacketSigner(private))


def test_packet_carries_the_digest_and_passes_under_its_certificate() -> None:
    certificate = _issue()
    store = CertificateStore(AUTHORITY.public_key_bytes)
    store.add("iv_1", certificate.encode())
    packet = decode_packet(_signed_packet(certificate), certificate_key=_certified_lookup(store))
    assert packet.authenticated and packet.certificate_digest == certificate.digest and packet.sender_id == "iv_1"


def test_packet_rejections_under_certificates() -> None:
    certificate = _issue()
    store = CertificateStore(AUTHORITY.public_key_bytes)
    with pytest.raises(CertificateUnknown) as unknown:
        decode_packet(_signed_packet(certificate), certificate_key=_certified_lookup(store))
    assert (unknown.value.reason, unknown.value.sender_id, unknown.value.digest, unknown.value.sequence) == (
        "unknown_certificate",
        "iv_1",
        certificate.digest,
        4,
    )
    store.add("iv_1", certificate.encode())
    other_private = derive_keypair(5, "iv_9")[0]
    with pytest.raises(PacketError) as wrong_key:  # signed with a key its certificate does not certify
        decode_packet(_signed_packet(certificate, private=other_private), certificate_key=_certified_lookup(store))
    assert wrong_key.value.reason == "bad_signature"
    with pytest.raises(PacketError) as expired:
        decode_packet(_signed_packet(certificate), certificate_key=_certified_lookup(store, now_ns=10_000))
    assert expired.value.reason == "expired_certificate"
    unsigned = encode_packet(make_packet(random_forecasts(np.random.default_rng(3), 1, 4)))
    with pytest.raises(PacketError) as unsigned_error:
        decode_packet(unsigned, certificate_key=_certified_lookup(store))
    assert unsigned_error.value.reason == "bad_signature"
    # admission comes first: a refused packet never reaches the certificate lookup
    asked: list[tuple[str, int]] = []
    with pytest.raises(PacketError) as replayed:
        decode_packet(
            _signed_packet(certificate),
            admit=lambda sender, sequence: "replayed",
            certificate_key=lambda sender, digest: asked.append((sender, digest)) or "unknown_certificate",  # type: ignore[func-returns-value]
        )
    assert replayed.value.reason == "replayed" and not asked
