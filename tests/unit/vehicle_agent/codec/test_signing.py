"""Ed25519 signer/verifier and the deterministic test-fleet keys."""

from __future__ import annotations

import pytest
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from hypothesis import given, settings
from hypothesis import strategies as st

from vehicle_agent.codec.signing import (
    SIGNATURE_BYTES,
    PacketKey,
    PacketSigner,
    PacketVerifier,
    derive_keypair,
    derive_private_key,
    fleet_public_keys,
    key_from_hex,
    key_to_hex,
    public_key_of,
)


def test_derived_keys_are_deterministic_and_distinct() -> None:
    assert derive_private_key(0, "iv_0") == derive_private_key(0, "iv_0")
    keys = {derive_private_key(seed, vehicle) for seed in (0, 1, "0x") for vehicle in ("iv_0", "iv_1", "iv_10")}
    assert len(keys) == 9 and all(len(key) == 32 for key in keys)
    # Length-prefixed parts: ("1", "iv_0") and ("1i", "v_0") must not collide.
    assert derive_private_key("1", "iv_0") != derive_private_key("1i", "v_0")


def test_sign_and_verify() -> None:
    private, public = derive_keypair(7, "iv_2")
    assert public == public_key_of(private) == PacketSigner(private).public_key_bytes
    signature = PacketSigner(private).sign(b"body bytes")
    assert len(signature) == SIGNATURE_BYTES
    verifier = PacketVerifier(fleet_public_keys(7, ["iv_1", "iv_2"]))
    assert verifier.knows("iv_2") and not verifier.knows("iv_3")
    assert verifier.verify("iv_2", b"body bytes", signature)
    assert not verifier.verify("iv_2", b"body bytez", signature)
    assert not verifier.verify("iv_1", b"body bytes", signature)  # another vehicle's key
    assert not verifier.verify("iv_3", b"body bytes", signature)  # unknown sender
    assert not verifier.verify("iv_2", b"body bytes", signature[:-1])
    tampered = bytes([signature[0] ^ 1]) + signature[1:]
    assert not verifier.verify("iv_2", b"body bytes", tampered)


def test_hex_round_trip_and_bad_keys() -> None:
    private, public = derive_keypair(3, "iv_0")
    assert key_from_hex(key_to_hex(public)) == public
    assert key_from_hex(" " + key_to_hex(private).upper() + "\n") == private
    with pytest.raises(ValueError):
        key_from_hex("abcd")
    with pytest.raises(ValueError):
        key_from_hex("zz" * 32)
    with pytest.raises(ValueError):
        PacketSigner(b"short")
    with pytest.raises(ValueError):
        PacketVerifier({"iv_0": b"short"})


def _openssl_verifies(public_key: bytes, signature: bytes, body: bytes) -> bool:
    try:
        Ed25519PublicKey.from_public_bytes(public_key).verify(signature, body)
    except InvalidSignature:
        return False
    return True


@settings(max_examples=300, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    body=st.binary(min_size=0, max_size=1500),
    flip=st.one_of(st.none(), st.tuples(st.sampled_from(["signature", "body"]), st.integers(0, 2**16), st.integers(1, 255))),
    cut=st.integers(0, 3),
)
def test_packet_keys_verify_exactly_as_openssls_ed25519(seed: int, body: bytes, flip: tuple[str, int, int] | None, cut: int) -> None:
    """libsodium (PacketKey) against OpenSSL (cryptography) on genuine signatures, signatures and
    bodies with a byte changed, and signatures cut short: the same verdict every time."""
    private, public = derive_keypair(seed, "iv_1")
    signature = PacketSigner(private).sign(body)
    if flip is not None:
        part, position, xor = flip
        target = bytearray(signature if part == "signature" else body)
        if target:
            target[position % len(target)] ^= xor
        signature, body = (bytes(target), body) if part == "signature" else (signature, bytes(target))
    signature = signature[: SIGNATURE_BYTES - cut]
    expected = len(signature) == SIGNATURE_BYTES and _openssl_verifies(public, signature, body)
    assert PacketKey(public).verifies(signature, body) is expected
    assert PacketVerifier({"iv_1": public}).verify("iv_1", body, signature) is expected


def test_a_packet_key_is_32_bytes() -> None:
    with pytest.raises(ValueError, match="32 bytes"):
        PacketKey(b"\x01" * 31)
