"""Ed25519 packet authenticity: a signer per vehicle, a verifier holding the fleet's public keys.

The signature covers the whole serialized packet body (every byte the receiver uses); the wire
form is body || 64-byte signature (see schemas/v2v_packet.fbs). Test fleets derive each
vehicle's key deterministically from (run seed, vehicle id), so every process of a run can
compute its peers' public keys without a key exchange; real deployments load provisioned keys.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Mapping

import nacl.exceptions
import nacl.signing
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

SIGNATURE_BYTES = 64
KEY_BYTES = 32
_DERIVATION_DOMAIN = b"collab-late-fusion/v2v-ed25519/v1"


class PacketSigner:
    """Signs packet bodies with one vehicle's Ed25519 key (`private_key_bytes`: the 32-byte raw seed)."""

    def __init__(self, private_key_bytes: bytes) -> None:
        if len(private_key_bytes) != KEY_BYTES:
            raise ValueError(f"an Ed25519 private key is {KEY_BYTES} bytes, got {len(private_key_bytes)}")
        self._key = Ed25519PrivateKey.from_private_bytes(bytes(private_key_bytes))
        self.public_key_bytes = self._key.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)

    def sign(self, body: bytes) -> bytes:
        return self._key.sign(body)


class PacketKey:
    """One sender's Ed25519 public key (32 raw bytes), checking packet signatures with libsodium
    (PyNaCl). A receiver verifies every packet of every peer, and that is its receive path's
    largest cost: 76 us per 1.2 kB packet here, against 132 us with OpenSSL's Ed25519
    (`cryptography`, which still signs and checks certificates). libsodium is the stricter of the
    two: it also refuses small-order keys and non-canonical signatures, which no honest signer makes."""

    def __init__(self, public_key_bytes: bytes) -> None:
        if len(public_key_bytes) != KEY_BYTES:
            raise ValueError(f"an Ed25519 public key is {KEY_BYTES} bytes, got {len(public_key_bytes)}")
        self._key = nacl.signing.VerifyKey(bytes(public_key_bytes))

    def verifies(self, signature: bytes, body: bytes) -> bool:
        """True when `signature` (64 bytes) is this key's signature of `body`."""
        if len(signature) != SIGNATURE_BYTES:
            return False
        try:
            self._key.verify(body, signature)
        except nacl.exceptions.BadSignatureError:
            return False
        return True


class PacketVerifier:
    """Checks signatures against the public key of each known sender (`public_keys`: id -> 32 raw bytes)."""

    def __init__(self, public_keys: Mapping[str, bytes]) -> None:
        self._keys: dict[str, PacketKey] = {}
        for sender, key in public_keys.items():
            if len(key) != KEY_BYTES:
                raise ValueError(f"the Ed25519 public key of {sender!r} is {len(key)} bytes, expected {KEY_BYTES}")
            self._keys[sender] = PacketKey(key)

    def knows(self, sender_id: str) -> bool:
        return sender_id in self._keys

    def verify(self, sender_id: str, body: bytes, signature: bytes) -> bool:
        """True when `signature` is `sender_id`'s signature of `body` (False for unknown senders)."""
        key = self._keys.get(sender_id)
        return key is not None and key.verifies(signature, body)


def derive_private_key(run_seed: int | bytes | str, vehicle_id: str) -> bytes:
    """Deterministic 32-byte Ed25519 seed of `vehicle_id` in a test fleet seeded by `run_seed`.

    Anyone who knows the run seed can forge packets: this is for reproducible test fleets only.
    """
    seed = run_seed if isinstance(run_seed, bytes) else str(run_seed).encode()
    digest = hashlib.sha256()
    for part in (_DERIVATION_DOMAIN, seed, vehicle_id.encode()):
        digest.update(len(part).to_bytes(4, "big") + part)  # length-prefixed: no ambiguous concatenation
    return digest.digest()


def public_key_of(private_key_bytes: bytes) -> bytes:
    return PacketSigner(private_key_bytes).public_key_bytes


def derive_keypair(run_seed: int | bytes | str, vehicle_id: str) -> tuple[bytes, bytes]:
    """(private seed, public key), both 32 raw bytes, of `vehicle_id` in a test fleet."""
    private = derive_private_key(run_seed, vehicle_id)
    return private, public_key_of(private)


def fleet_public_keys(run_seed: int | bytes | str, vehicle_ids: Iterable[str]) -> dict[str, bytes]:
    """Public keys of a whole test fleet, ready for PacketVerifier."""
    return {vehicle: derive_keypair(run_seed, vehicle)[1] for vehicle in vehicle_ids}


def key_to_hex(key: bytes) -> str:
    return bytes(key).hex()


def key_from_hex(text: str) -> bytes:
    """32 raw key bytes from 64 hex digits; raises ValueError otherwise."""
    key = bytes.fromhex(text.strip())
    if len(key) != KEY_BYTES:
        raise ValueError(f"an Ed25519 key is {KEY_BYTES} bytes ({2 * KEY_BYTES} hex digits), got {len(key)} bytes")
    return key
