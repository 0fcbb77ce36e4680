"""Vehicle certificates (the IEEE 1609.2 idea, simply): the run's authority signs each vehicle's
Ed25519 public key; packets name the certificate by its digest; receivers verify a certificate
once against the authority's public key and cache it.

Certificate wire format (version 1), big-endian, every field fixed-size but the id:

    version          u8      1
    serial           u32     the vehicle's incarnation (a restarted process gets a new certificate)
    valid_from_ns    i64     GPS ns, inclusive
    valid_until_ns   i64     GPS ns, inclusive
    public_key       32 B    the vehicle's Ed25519 public key
    id_length        u8      1 .. 255
    vehicle_id       UTF-8   id_length bytes
    signature        64 B    the authority's Ed25519 signature of CERTIFICATE_DOMAIN || every byte above

Digest: the first 8 bytes of SHA-256 of the whole encoded certificate, as a big-endian uint64
(the packet header's certificate_digest; 0 stands for "no certificate").

A receiver's CertificateStore answers, per packet, the sender's key or a rejection reason of
CERTIFICATE_REASONS: `unknown_certificate` (not cached), `expired_certificate` (outside its
window on the receiver's GPS time), `revoked_certificate` (its digest or its vehicle is on the
revocation list), `bad_certificate` (wrongly signed, malformed, or another vehicle's).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import struct
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from vehicle_agent.codec.signing import KEY_BYTES, SIGNATURE_BYTES, PacketKey, key_from_hex
from vehicle_agent.config import DIGEST_HEX_DIGITS

CERTIFICATE_VERSION = 1
CERTIFICATE_DOMAIN = b"collab-late-fusion/v2v-certificate/v1"
_AUTHORITY_DERIVATION_DOMAIN = b"collab-late-fusion/v2v-authority/v1"
_FIXED = struct.Struct(">BIqq")  # version, serial, valid_from_ns, valid_until_ns
MAX_VEHICLE_ID_BYTES = 255
MAX_SERIAL = 2**32 - 1
MIN_CERTIFICATE_BYTES = _FIXED.size + KEY_BYTES + 1 + 1 + SIGNATURE_BYTES
MAX_CERTIFICATE_BYTES = MIN_CERTIFICATE_BYTES - 1 + MAX_VEHICLE_ID_BYTES
DIGEST_BYTES = DIGEST_HEX_DIGITS // 2  # 8: the config checks revocation lists by the same length
NO_CERTIFICATE = 0  # the header's digest of a packet without a certificate (unsigned)
CERTIFICATE_REASONS = ("unknown_certificate", "expired_certificate", "revoked_certificate", "bad_certificate")


class CertificateError(ValueError):
    """Certificate bytes that cannot be decoded, or a certificate that cannot be issued."""


@dataclasses.dataclass(frozen=True)
class Certificate:
    vehicle_id: str
    serial: int
    public_key: bytes  # 32 raw Ed25519 bytes
    valid_from_ns: int
    valid_until_ns: int
    signature: bytes  # the authority's, over to_be_signed()
    version: int = CERTIFICATE_VERSION

    def to_be_signed(self) -> bytes:
        vehicle = self.vehicle_id.encode("utf-8")
        fixed = _FIXED.pack(self.version, self.serial, self.valid_from_ns, self.valid_until_ns)
        return fixed + self.public_key + bytes([len(vehicle)]) + vehicle

    def encode(self) -> bytes:
        return self.to_be_signed() + self.signature

    @functools.cached_property
    def digest(self) -> int:  # cached: every packet carries it (frozen, so it never changes)
        return certificate_digest(self.encode())

    def valid_at(self, gps_ns: int) -> bool:
        return self.valid_from_ns <= gps_ns <= self.valid_until_ns


def certificate_digest(encoded: bytes) -> int:
    """The digest packets carry: the first 8 bytes of SHA-256 of the encoded certificate."""
    return int.from_bytes(hashlib.sha256(encoded).digest()[:DIGEST_BYTES], "big")


def digest_to_hex(digest: int) -> str:
    return f"{digest:016x}"


def digest_from_hex(text: str) -> int:
    """A digest from its 16 hex digits; CertificateError otherwise."""
    value = str(text).strip().lower()
    if len(value) != 2 * DIGEST_BYTES or any(ch not in "0123456789abcdef" for ch in value):
        raise CertificateError(f"a certificate digest is {2 * DIGEST_BYTES} hex digits, got {text!r}")
    return int(value, 16)


def decode_certificate(encoded: bytes) -> Certificate:
    """Parse certificate bytes (the signature is not checked here: CertificateStore does that);
    CertificateError naming what is wrong on malformed input."""
    data = bytes(encoded)
    if not MIN_CERTIFICATE_BYTES <= len(data) <= MAX_CERTIFICATE_BYTES:
        raise CertificateError(f"a certificate is {MIN_CERTIFICATE_BYTES} to {MAX_CERTIFICATE_BYTES} bytes, got {len(data)}")
    version, serial, valid_from_ns, valid_until_ns = _FIXED.unpack_from(data, 0)
    if version != CERTIFICATE_VERSION:
        raise CertificateError(f"certificate version {version}, expected {CERTIFICATE_VERSION}")
    at = _FIXED.size
    public_key = data[at : at + KEY_BYTES]
    id_length = data[at + KEY_BYTES]
    id_start = at + KEY_BYTES + 1
    if id_length == 0 or len(data) != id_start + id_length + SIGNATURE_BYTES:
        raise CertificateError(f"certificate of {len(data)} bytes does not hold a vehicle id of {id_length} bytes and a signature")
    try:
        vehicle_id = data[id_start : id_start + id_length].decode("utf-8")
    except UnicodeDecodeError as error:
        raise CertificateError(f"certificate vehicle id is not UTF-8: {error}") from None
    if valid_until_ns < valid_from_ns:
        raise CertificateError(f"certificate of {vehicle_id!r} is valid until {valid_until_ns} ns, before its start {valid_from_ns} ns")
    return Certificate(vehicle_id, serial, public_key, valid_from_ns, valid_until_ns, data[id_start + id_length :], version)


def certificate_from_hex(text: str) -> Certificate:
    try:
        encoded = bytes.fromhex(str(text).strip())
    except ValueError:
        raise CertificateError("a certificate in hex must be hex digits only") from None
    return decode_certificate(encoded)


class Authority:
    """The run's certificate authority: issues vehicle certificates with its Ed25519 key
    (`private_key_bytes`: the 32-byte raw seed)."""

    def __init__(self, private_key_bytes: bytes) -> None:
        if len(private_key_bytes) != KEY_BYTES:
            raise CertificateError(f"an authority key is {KEY_BYTES} bytes, got {len(private_key_bytes)}")
        self._key = Ed25519PrivateKey.from_private_bytes(bytes(private_key_bytes))
        self.public_key_bytes = self._key.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)

    @classmethod
    def from_seed(cls, run_seed: int | bytes | str) -> Authority:
        """The test fleet's authority, derived from the run seed (reproducible; anyone who knows
        the seed can issue certificates: for test fleets only)."""
        seed = run_seed if isinstance(run_seed, bytes) else str(run_seed).encode()
        digest = hashlib.sha256()
        for part in (_AUTHORITY_DERIVATION_DOMAIN, seed):
            digest.update(len(part).to_bytes(4, "big") + part)
        return cls(digest.digest())

    @classmethod
    def from_key_file(cls, path: Path | str) -> Authority:
        """The authority whose key a user supplies: a file holding the 32-byte raw Ed25519 seed
        as 64 hex digits (surrounding whitespace ignored)."""
        path = Path(path)
        try:
            text = path.read_text(encoding="ascii")
        except FileNotFoundError:
            raise CertificateError(f"authority key file {path} does not exist") from None
        except (OSError, UnicodeDecodeError) as error:
            raise CertificateError(f"authority key file {path} cannot be read as text: {error}") from None
        try:
            key = key_from_hex(text)
        except ValueError:
            raise CertificateError(
                f"authority key file {path} must hold 64 hex digits (a 32-byte Ed25519 seed), got {len(text.strip())} characters"
            ) from None
        return cls(key)

    def issue(self, vehicle_id: str, public_key: bytes, valid_from_ns: int, valid_until_ns: int, serial: int = 0) -> Certificate:
        vehicle = vehicle_id.encode("utf-8")
        if not 1 <= len(vehicle) <= MAX_VEHICLE_ID_BYTES:
            raise CertificateError(f"a certificate's vehicle id is 1 to {MAX_VEHICLE_ID_BYTES} UTF-8 bytes, got {len(vehicle)}")
        if len(public_key) != KEY_BYTES:
            raise CertificateError(f"a certified public key is {KEY_BYTES} bytes, got {len(public_key)}")
        if not 0 <= serial <= MAX_SERIAL:
            raise CertificateError(f"a certificate serial is in [0, {MAX_SERIAL}], got {serial}")
        if not -(2**63) <= valid_from_ns <= valid_until_ns < 2**63:
            raise CertificateError(f"validity window [{valid_from_ns}, {valid_until_ns}] ns is empty or outside int64")
        unsigned = Certificate(vehicle_id, serial, bytes(public_key), int(valid_from_ns), int(valid_until_ns), b"")
        return dataclasses.replace(unsigned, signature=self._key.sign(CERTIFICATE_DOMAIN + unsigned.to_be_signed()))


@dataclasses.dataclass(frozen=True)
class _Cached:
    vehicle_id: str
    key: PacketKey
    valid_from_ns: int
    valid_until_ns: int


class CertificateStore:
    """A receiver's certificates: the authority's public key, the revocation list (vehicle ids:
    all their certificates; digests: one each) and the cache digest -> verified key + validity.

    Not thread-safe by itself: the inbox calls it under its lock.
    """

    def __init__(self, authority_public_key: bytes, revoked_vehicles: Iterable[str] = (), revoked_digests: Iterable[int] = ()) -> None:
        if len(authority_public_key) != KEY_BYTES:
            raise CertificateError(f"the authority's public key is {KEY_BYTES} bytes, got {len(authority_public_key)}")
        self._authority = Ed25519PublicKey.from_public_bytes(bytes(authority_public_key))
        self.revoked_vehicles = frozenset(revoked_vehicles)
        self.revoked_digests = frozenset(revoked_digests)
        self._cache: dict[int, _Cached] = {}
        self._refused: dict[int, str] = {}  # certificates already found bad: answered without verifying again
        self._vehicles: set[str] = set()  # the vehicles with a certificate in the cache
        self.added = 0  # certificates verified and cached
        self.refused: Counter[str] = Counter()  # certificates offered to add() and refused, by reason

    def lookup(self, sender_id: str, digest: int, now_ns: int) -> PacketKey | str:
        """The key of `sender_id`'s certificate `digest` at receiver GPS time `now_ns`, or why not
        (a reason of CERTIFICATE_REASONS). Dict lookups only: no signature is verified here."""
        if sender_id in self.revoked_vehicles or digest in self.revoked_digests:
            return "revoked_certificate"
        cached = self._cache.get(digest)
        if cached is None:
            return self._refused.get(digest, "unknown_certificate")
        if cached.vehicle_id != sender_id:
            return "bad_certificate"
        if not cached.valid_from_ns <= now_ns <= cached.valid_until_ns:
            return "expired_certificate"
        return cached.key

    def knows(self, digest: int) -> bool:
        return digest in self._cache or digest in self._refused

    def has_vehicle(self, vehicle_id: str) -> bool:
        """Whether a certificate of `vehicle_id` is cached (whatever its validity)."""
        return vehicle_id in self._vehicles

    def add(self, sender_id: str, encoded: bytes) -> tuple[int | None, str | None]:
        """Verify `sender_id`'s certificate `encoded` against the authority and cache it.

        Returns (its digest, None) when cached, else (its digest or None if it does not even
        decode, the reason): bad_certificate (malformed, wrongly signed, another vehicle's) or
        revoked_certificate. Expiry is judged per packet (lookup), not here.
        """
        if len(encoded) > MAX_CERTIFICATE_BYTES:  # no hashing of an arbitrarily long buffer
            self.refused["bad_certificate"] += 1
            return None, "bad_certificate"
        digest = certificate_digest(encoded)
        if digest in self._cache:
            return digest, None
        if digest in self._refused:
            return digest, self._refused[digest]
        reason = self._check(sender_id, encoded, digest)
        if reason is not None:
            self._refused[digest] = reason
            self.refused[reason] += 1
            return digest, reason
        certificate = decode_certificate(encoded)
        key = PacketKey(certificate.public_key)
        self._cache[digest] = _Cached(certificate.vehicle_id, key, certificate.valid_from_ns, certificate.valid_until_ns)
        self._vehicles.add(certificate.vehicle_id)
        self.added += 1
        return digest, None

    def _check(self, sender_id: str, encoded: bytes, digest: int) -> str | None:
        try:
            certificate = decode_certificate(encoded)
        except CertificateError:
            return "bad_certificate"
        if certificate.vehicle_id != sender_id:
            return "bad_certificate"
        try:
            self._authority.verify(certificate.signature, CERTIFICATE_DOMAIN + certificate.to_be_signed())
        except InvalidSignature:
            return "bad_certificate"
        if sender_id in self.revoked_vehicles or digest in self.revoked_digests:
            return "revoked_certificate"
        return None

    def counters(self) -> dict[str, int]:
        return {"cached": self.added, **{f"refused_{reason}": int(self.refused.get(reason, 0)) for reason in CERTIFICATE_REASONS[1:]}}
