"""Encode and decode V2V forecast packets (schemas/v2v_packet.fbs, schema version 5).

A packet is a FlatBuffers `Packet` (the body: header fields plus the targets as one zstd frame
of quantized struct-of-arrays planes, see vehicle_agent/codec/planes.py), optionally followed by
the Ed25519 signature of the body; a signed packet names its sender's certificate by digest
(vehicle_agent/codec/certificates.py). Every packet fits `max_bytes` (default 1500, signature
included): when the targets do not fit, a priority order (vehicle_agent/codec/priority.py)
chooses which go out, and the rest are counted as left out; no buffer is ever truncated.

Stated reconstruction bounds: forecast positions within position_quantum_m / 2 (default
0.08 m quantum: 0.04 m; the quantum may not exceed 0.1 m, so the bound is at most 0.05 m);
variances within 9.97 % relative error (clamped to 1e-4 .. 9.6e5 m^2); current position within
0.005 m, velocity within 0.01 m/s, yaw within pi / 4096, box size within 0.05 m (0.1 .. 25.5 m);
sender position within 0.005 m and yaw within pi / 65536; ids, classes and the rest of the header
exact (step_s and position_quantum_m as float32). Targets travel, and decode, in ascending id
order: `EncodedPacket.included` says which input row each decoded target is.

Decoding raises only PacketError, whose `reason` is one of REASONS. Freshness (replay, stale,
future packets) is the receiver inbox's business, not the codec's.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Callable
from typing import NamedTuple

import flatbuffers
import numpy as np

from schemas.v2v import Packet as fb_packet
from schemas.v2v.Header import Header
from schemas.v2v.Packet import Packet
from schemas.v2v.SignatureScheme import SignatureScheme
from vehicle_agent.codec import compression, planes
from vehicle_agent.codec.certificates import CERTIFICATE_REASONS, NO_CERTIFICATE
from vehicle_agent.codec.priority import priority_order as default_priority_order
from vehicle_agent.codec.signing import SIGNATURE_BYTES, PacketKey, PacketSigner, PacketVerifier
from vehicle_agent.config import MAX_PACKET_BYTES
from vehicle_agent.prediction.forecast import ForecastSet

SCHEMA_VERSION = 5
DEFAULT_MAX_BYTES = MAX_PACKET_BYTES
DEFAULT_POSITION_QUANTUM_M = 0.08  # forecast positions within 0.04 m
MAX_POSITION_QUANTUM_M = 0.1  # keeps the stated bound quantum / 2 <= 0.05 m
MAX_STEP_S = 60.0
MAX_PLANES_BYTES = 1 << 20  # decompression bound: no packet may expand beyond 1 MiB
MAX_TARGETS = 0xFFFF
MAX_SENDER_ID_BYTES = 255
SENDER_POSITION_QUANTUM_M = 0.01
SENDER_YAW_CODES = 65536
# Re-exported quantization constants (the schema states them too).
VARIANCE_MIN_M2 = planes.VARIANCE_MIN_M2
VARIANCE_LOG_STEP = planes.VARIANCE_LOG_STEP
VARIANCE_MAX_M2 = planes.VARIANCE_MAX_M2
VARIANCE_REL_ERROR = float(np.expm1(VARIANCE_LOG_STEP / 2))
SIZE_QUANTUM_M = planes.SIZE_QUANTUM_M
STATE_QUANTUM_M = planes.STATE_QUANTUM_M
REASONS = (  # why a received buffer is rejected while decoding (the inbox counts these and its own)
    "undecodable",
    "unknown_schema_version",
    "unknown_dictionary",
    "inconsistent_lengths",
    "unknown_sender",
    "bad_signature",
    "out_of_range",
    *CERTIFICATE_REASONS,  # the sender's certificate (decode_packet's `certificate_key`)
)
# What a receiver's admission check (decode_packet's `admit`) may answer, before any signature is verified.
# wrong_key: the header names another sender than the Zenoh key the packet came on
ADMISSION_REASONS = ("replayed", "rate_limited", "wrong_key")
MIN_POSITION_QUANTUM_M = 0.001  # keeps the velocity lead prediction (in quanta) small
# schemas.v2v.Header in one struct call: the same bytes as the generated CreateHeader and
# accessors (tests/unit/schemas checks both ways) at a fraction of their 13 calls each.
HEADER_STRUCT = struct.Struct("<qqqQiiIffIhHBBH")
if HEADER_STRUCT.size != Header.SizeOf():
    raise ImportError(
        f"HEADER_STRUCT packs {HEADER_STRUCT.size} bytes, the generated Header {Header.SizeOf()}: regenerate schemas/v2v or mend the struct"
    )
_STAMP_FIELD, _OFFSET_FIELD, _DIGEST_FIELD, _SEQUENCE_FIELD, _SCHEME_FIELD = 0, 2, 3, 6, 13  # HEADER_STRUCT's fields
_MIN_BODY_BYTES = 12  # root offset, vtable, table offset: anything shorter is noise
_PROPORTIONAL_STEPS = 3  # budget fitting: encodes guided by the size per target, then bisection
_MAX_FIT_ENCODES = 8


class PacketError(ValueError):
    """A received buffer that cannot be used; `reason` (one of REASONS) is a short counter key."""

    def __init__(self, reason: str, detail: str) -> None:
        if reason not in REASONS and reason not in ADMISSION_REASONS:
            raise ValueError(f"unknown rejection reason {reason!r} (one of {', '.join(REASONS + ADMISSION_REASONS)})")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class CertificateUnknown(PacketError):
    """A packet whose certificate the receiver has not (yet) got: `sender_id` and `digest` say
    which one to fetch; the packet may be decoded again once it is cached."""

    def __init__(self, sender_id: str, digest: int, sequence: int) -> None:
        super().__init__("unknown_certificate", f"certificate {digest:016x} of {sender_id!r} is not cached")
        self.sender_id = sender_id
        self.digest = digest
        self.sequence = sequence


# decode_packet's certificate_key(sender_id, digest): the sender's public key, or a rejection reason
CertificateKey = Callable[[str, int], PacketKey | str]


@dataclasses.dataclass(frozen=True, eq=False)
class ForecastPacket:
    """A decoded (or to-be-encoded) broadcast: who sent it, when, from where, and its forecasts."""

    sender_id: str
    sequence: int
    gps_send_time_ns: int
    sender_pose: tuple[float, float, float]  # x_m, y_m, yaw_rad
    forecasts: ForecastSet
    position_quantum_m: float = DEFAULT_POSITION_QUANTUM_M
    clock_offset_ns: int = 0  # sender's stated (local - GPS) offset: GPS time = stamp - offset
    # std of the stated offset's error (the sender's sync accuracy), on the wire in 0.1 ms;
    # CLOCK_STD_UNKNOWN: an unsynchronised sender that states no offset
    clock_std_ns: int = 0
    schema_version: int = SCHEMA_VERSION
    certificate_digest: int = NO_CERTIFICATE  # the sender's certificate (0: none; unsigned packets)
    authenticated: bool = False  # decoded: the signature was checked by a PacketVerifier


@dataclasses.dataclass(frozen=True, eq=False)
class EncodedPacket:
    """The wire bytes and which targets they carry: `included` are indices into the forecasts in
    ascending target id order, the order of the decoded targets; `left_out` counts the others."""

    payload: bytes
    included: np.ndarray
    left_out: int


def encode_packet(
    packet: ForecastPacket,
    signer: PacketSigner | None = None,
    *,
    max_bytes: int | None = DEFAULT_MAX_BYTES,
    priority_order: np.ndarray | None = None,
) -> bytes:
    """The wire bytes of `packet` within `max_bytes` (see encode_within_budget); None: no budget."""
    return encode_within_budget(packet, signer, max_bytes, priority_order).payload


def encode_within_budget(
    packet: ForecastPacket,
    signer: PacketSigner | None = None,
    max_bytes: int | None = DEFAULT_MAX_BYTES,
    priority_order: np.ndarray | None = None,
) -> EncodedPacket:
    """Serialize (and sign) `packet` in at most `max_bytes`, signature included.

    All targets go out when they fit. Otherwise the first targets of `priority_order` (indices,
    highest priority first; by default the nearest to the sender first, see
    vehicle_agent/codec/priority.py) that fit: the size of a first encode gives a proportional
    estimate, refined by a step or two, since compressed sizes are not additive.
    Raises ValueError when the packet cannot be represented, or when `max_bytes` cannot hold
    even a packet without targets.
    """
    forecasts = packet.forecasts
    n = forecasts.n_targets
    quantum_m = _wire_quantum(packet.position_quantum_m)
    if not MIN_POSITION_QUANTUM_M <= quantum_m <= MAX_POSITION_QUANTUM_M:
        raise ValueError(
            f"position_quantum_m must be in [{MIN_POSITION_QUANTUM_M}, {MAX_POSITION_QUANTUM_M}] m, got {packet.position_quantum_m}"
        )
    if not 0.0 < forecasts.step_s <= MAX_STEP_S or not 1 <= forecasts.n_steps <= planes.MAX_STEPS:
        raise ValueError(f"cannot encode {forecasts.n_steps} steps of {forecasts.step_s} s")
    if n > MAX_TARGETS or planes.planes_size(n, forecasts.n_steps) > MAX_PLANES_BYTES:
        raise ValueError(f"{n} targets x {forecasts.n_steps} steps exceed the packet format's limits")
    x_m, y_m, yaw_rad = packet.sender_pose
    if not (abs(x_m) <= planes.MAX_ABS_POSITION_M and abs(y_m) <= planes.MAX_ABS_POSITION_M and math.isfinite(yaw_rad)):  # NaN fails too
        raise ValueError(f"sender pose {packet.sender_pose} is not finite or beyond {planes.MAX_ABS_POSITION_M:.0e} m")
    pose_codes = _sender_pose_codes(x_m, y_m, yaw_rad)
    sender = packet.sender_id.encode("utf-8")
    if not 1 <= len(sender) <= MAX_SENDER_ID_BYTES:
        raise ValueError(f"sender id must be 1 to {MAX_SENDER_ID_BYTES} UTF-8 bytes")
    step_s = float(np.float32(forecasts.step_s))
    origin_xy_m = _planes_origin(pose_codes)
    signature_bytes = 0 if signer is None else SIGNATURE_BYTES

    def by_id(rows: np.ndarray) -> np.ndarray:
        return in_id_order(forecasts.target_id, rows)

    def body_of(rows: np.ndarray) -> bytes:
        return _serialize(
            packet,
            sender,
            pose_codes,
            planes.pack(forecasts, rows, origin_xy_m, step_s, quantum_m),
            rows.shape[0],
            step_s,
            quantum_m,
            signer is not None,
        )

    all_rows = np.arange(n, dtype=np.int64)
    order = None if priority_order is None else _checked_order(priority_order, n)
    first_rows = by_id(all_rows if order is None else order)
    body = body_of(first_rows)
    if max_bytes is None or len(body) + signature_bytes <= max_bytes:
        return _finish(body, signer, first_rows, n)

    limit = max_bytes - signature_bytes
    empty_body = body_of(all_rows[:0])
    header = len(empty_body)
    if header > limit:
        raise ValueError(f"max_bytes={max_bytes} cannot hold even a packet without targets ({header + signature_bytes} bytes)")
    if order is None:
        order = default_priority_order(forecasts, np.zeros((0, 2)), sender_xy_m=origin_xy_m)
    # The first `fit` targets of `order` fit, the first `misfit` do not; proportional estimates
    # from the last size first, then bisection, so the number of encodes stays bounded.
    fit, fit_body, misfit = 0, empty_body, order.shape[0]
    k = _estimate(misfit, len(body), header, limit)
    for attempt in range(_MAX_FIT_ENCODES):
        if misfit - fit <= 1:
            break
        if attempt >= _PROPORTIONAL_STEPS:
            k = (fit + misfit) // 2
        k = min(max(k, fit + 1), misfit - 1)
        candidate = body_of(by_id(order[:k]))
        if len(candidate) <= limit:
            fit, fit_body = k, candidate
        else:
            misfit = k
        k = _estimate(k, len(candidate), header, limit)
    return _finish(fit_body, signer, by_id(order[:fit]), n)


def in_id_order(target_id: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """`rows` (indices into `target_id`) in the order targets travel: ascending id, ties as given."""
    return rows[np.argsort(np.asarray(target_id)[rows], kind="stable")]


def raw_target_planes(packet: ForecastPacket) -> bytes:
    """The uncompressed target planes of all of `packet`'s targets, exactly as `encode_packet`
    packs them before zstd (the samples the shipped dictionary is trained on)."""
    forecasts = packet.forecasts
    rows = in_id_order(forecasts.target_id, np.arange(forecasts.n_targets))
    step_s = float(np.float32(forecasts.step_s))
    origin_xy_m = _planes_origin(_sender_pose_codes(*packet.sender_pose))
    return planes.pack(forecasts, rows, origin_xy_m, step_s, _wire_quantum(packet.position_quantum_m))


def _planes_origin(pose_codes: tuple[int, int, int]) -> np.ndarray:
    """The targets' states travel relative to the sender position as it is sent (in 1 cm)."""
    return np.array(pose_codes[:2], dtype=np.float64) * SENDER_POSITION_QUANTUM_M


def _sender_pose_codes(x_m: float, y_m: float, yaw_rad: float) -> tuple[int, int, int]:
    """The sender pose as it travels: position in 1 cm (int32), heading in 2 pi / 65536 (int16)."""
    # |x|, |y| <= MAX_ABS_POSITION_M (checked by the caller): 1e9 cm, within int32.
    x_cm, y_cm = round(x_m / SENDER_POSITION_QUANTUM_M), round(y_m / SENDER_POSITION_QUANTUM_M)
    half = SENDER_YAW_CODES // 2
    yaw_code = (round(yaw_rad * SENDER_YAW_CODES / (2.0 * math.pi)) + half) % SENDER_YAW_CODES - half
    return x_cm, y_cm, yaw_code


def _wire_quantum(quantum_m: float) -> float:
    """The float32 quantum that travels: the nearest one not above `quantum_m`, so the stated
    bound quantum / 2 holds for the requested value too (float32(0.1) is above 0.1)."""
    wire = np.float32(quantum_m)
    if float(wire) > quantum_m:  # compared in float64 (a float32 comparison would round 0.1 too)
        wire = np.nextafter(wire, np.float32(0.0))
    return float(wire)


def _estimate(k: int, size: int, header: int, limit: int) -> int:
    """Targets that fit `limit` if each costs what the k targets of a `size`-byte body cost."""
    if k <= 0 or size <= header:
        return k
    return int((limit - header) * k // (size - header))


def _checked_order(order: np.ndarray, n: int) -> np.ndarray:
    order = np.asarray(order, dtype=np.int64).reshape(-1)
    if order.size and (order.min() < 0 or order.max() >= n or np.count_nonzero(np.bincount(order, minlength=n)) != order.size):
        raise ValueError(f"priority_order must hold distinct target indices in [0, {n})")
    return order


def _finish(body: bytes, signer: PacketSigner | None, rows: np.ndarray, n: int) -> EncodedPacket:
    payload = body if signer is None else body + signer.sign(body)
    return EncodedPacket(payload=payload, included=rows, left_out=n - int(rows.shape[0]))


def _serialize(
    packet: ForecastPacket,
    sender: bytes,
    pose_codes: tuple[int, int, int],
    raw_planes: bytes,
    n: int,
    step_s: float,
    quantum_m: float,
    signed: bool,
) -> bytes:
    frame, dictionary_id = compression.compress(raw_planes) if n else (b"", 0)
    builder = flatbuffers.Builder(len(frame) + 160)
    frame_vector = builder.CreateNumpyVector(np.frombuffer(frame, dtype=np.uint8)) if n else None
    sender_offset = builder.CreateString(sender)
    forecasts = packet.forecasts
    x_cm, y_cm, yaw_code = pose_codes
    fb_packet.Start(builder)
    # The struct first: it is the widest-aligned field, so the builder pads the least.
    fb_packet.AddHeader(
        builder,
        create_header(
            builder,
            packet.gps_send_time_ns,
            forecasts.prediction_time_ns,
            packet.clock_offset_ns,
            packet.certificate_digest,
            x_cm,
            y_cm,
            packet.sequence,
            step_s,
            quantum_m,
            dictionary_id,
            yaw_code,
            n,
            forecasts.n_steps,
            SignatureScheme.Ed25519 if signed else SignatureScheme.None_,
            clock_std_code(packet.clock_std_ns),
        ),
    )
    fb_packet.AddSenderId(builder, sender_offset)
    if frame_vector is not None:
        fb_packet.AddTargetsZstd(builder, frame_vector)
    fb_packet.AddSchemaVersion(builder, packet.schema_version)
    builder.Finish(fb_packet.End(builder))
    return bytes(builder.Output())


CLOCK_STD_UNKNOWN = -1  # ForecastPacket.clock_std_ns of a sender that does not know its clock offset
_CLOCK_STD_UNIT_NS = 100_000
_CLOCK_STD_UNKNOWN_CODE = 0xFFFF


def clock_std_code(clock_std_ns: int) -> int:
    """The header's clock_std_100us of a stated sync accuracy: 0.1 ms units, capped at 6.5534 s;
    CLOCK_STD_UNKNOWN (or any negative value) is the code for unknown."""
    if clock_std_ns < 0:
        return _CLOCK_STD_UNKNOWN_CODE
    return min(int(round(clock_std_ns / _CLOCK_STD_UNIT_NS)), _CLOCK_STD_UNKNOWN_CODE - 1)


def create_header(builder: flatbuffers.Builder, *fields: object) -> int:
    """Write a schemas.v2v.Header struct inline, as the generated CreateHeader(builder, *fields) does."""
    builder.Prep(8, HEADER_STRUCT.size)
    builder.head -= HEADER_STRUCT.size
    try:
        HEADER_STRUCT.pack_into(builder.Bytes, builder.head, *fields)
    except struct.error as error:
        raise ValueError(f"a header field does not fit its type: {error}") from error
    return builder.Offset()


def decode_packet(
    buffer: bytes,
    verifier: PacketVerifier | None = None,
    admit: Callable[[str, int], str | None] | None = None,
    certificate_key: CertificateKey | None = None,
) -> ForecastPacket:
    """Parse, authenticate (when `verifier` or `certificate_key` is given) and validate one packet.

    With a verifier, only signed packets from its known senders pass. Any defect raises
    PacketError with a reason from REASONS; nothing else is ever raised.

    admit(sender_id, sequence): the receiver's cheap checks (replay, rate limit), asked once the
    header parsed and the sender is known, before the signature is verified (the costly step);
    a reason of ADMISSION_REASONS it returns rejects the packet.

    certificate_key(sender_id, digest): after admission, the public key of the certificate the
    packet names (a cache lookup), or a reason of CERTIFICATE_REASONS; "unknown_certificate"
    raises CertificateUnknown, which tells the receiver what to fetch. Only signed packets pass.
    """
    try:
        return _decode(bytes(buffer), verifier, admit, certificate_key)
    except PacketError:
        raise
    except planes.PlaneError as error:
        raise PacketError(error.reason, str(error)) from error
    except Exception as error:  # flatbuffers and zstd raise assorted errors on corrupt input
        raise PacketError("undecodable", f"{type(error).__name__}: {error}") from error


def _decode(
    buffer: bytes,
    verifier: PacketVerifier | None,
    admit: Callable[[str, int], str | None] | None,
    certificate_key: CertificateKey | None,
) -> ForecastPacket:
    if len(buffer) < _MIN_BODY_BYTES:
        raise PacketError("undecodable", f"{len(buffer)} bytes cannot hold a packet")
    root = Packet.GetRootAs(buffer, 0)
    version = root.SchemaVersion()
    if version != SCHEMA_VERSION:
        raise PacketError("unknown_schema_version", f"schema version {version}, expected {SCHEMA_VERSION}")
    fields = _header_fields(root)
    scheme = fields[_SCHEME_FIELD]
    body, signature = buffer, b""
    if scheme == SignatureScheme.Ed25519:
        if len(buffer) < _MIN_BODY_BYTES + SIGNATURE_BYTES:
            raise PacketError("undecodable", f"{len(buffer)} bytes cannot hold a body and a signature")
        body, signature = buffer[:-SIGNATURE_BYTES], buffer[-SIGNATURE_BYTES:]
        # Parse again from the body alone: no field may be read from outside the signed bytes.
        root = Packet.GetRootAs(body, 0)
        fields = _header_fields(root)
        if root.SchemaVersion() != version or fields[_SCHEME_FIELD] != SignatureScheme.Ed25519:
            raise PacketError("undecodable", "the header reads differently without the signature")
    elif scheme != SignatureScheme.None_:
        raise PacketError("undecodable", f"unknown signature scheme {scheme}")
    sender_bytes = root.SenderId()
    if not sender_bytes or len(sender_bytes) > MAX_SENDER_ID_BYTES:
        raise PacketError("undecodable", "missing or over-long sender id")
    sender_id = sender_bytes.decode("utf-8")
    if verifier is not None:
        if not verifier.knows(sender_id):
            raise PacketError("unknown_sender", f"no public key for sender {sender_id!r}")
        if scheme != SignatureScheme.Ed25519:
            raise PacketError("bad_signature", f"unsigned packet from {sender_id!r}; a signature is required")
    if admit is not None:
        refused = admit(sender_id, int(fields[_SEQUENCE_FIELD]))
        if refused is not None:
            raise PacketError(refused, f"packet {fields[_SEQUENCE_FIELD]} of {sender_id!r} not admitted")
    if verifier is not None and not verifier.verify(sender_id, body, signature):
        raise PacketError("bad_signature", f"the signature does not match {sender_id!r}'s key")
    if certificate_key is not None:
        _check_certified(certificate_key, sender_id, int(fields[_DIGEST_FIELD]), int(fields[_SEQUENCE_FIELD]), scheme, body, signature)

    (
        gps_send_time_ns,
        prediction_time_ns,
        clock_offset_ns,
        certificate_digest,
        x_cm,
        y_cm,
        sequence,
        step_s,
        quantum_m,
        dictionary_id,
        yaw_code,
        n,
        n_steps,
        _,
        clock_std_100us,
    ) = fields
    pose = (x_cm * SENDER_POSITION_QUANTUM_M, y_cm * SENDER_POSITION_QUANTUM_M, yaw_code * (2.0 * math.pi / SENDER_YAW_CODES))
    if not (abs(pose[0]) <= planes.MAX_ABS_POSITION_M and abs(pose[1]) <= planes.MAX_ABS_POSITION_M):
        raise PacketError("out_of_range", f"implausible sender pose {pose}")
    if not (
        0.0 < step_s <= MAX_STEP_S and MIN_POSITION_QUANTUM_M <= quantum_m <= MAX_POSITION_QUANTUM_M and 0 < n_steps <= planes.MAX_STEPS
    ):
        raise PacketError("out_of_range", f"step {step_s} s, quantum {quantum_m} m or {n_steps} steps outside the format's ranges")
    expected = planes.planes_size(n, n_steps)
    if expected > MAX_PLANES_BYTES:
        raise PacketError("out_of_range", f"{n} targets x {n_steps} steps exceed the decompression bound")
    if dictionary_id and not compression.known_dictionary(dictionary_id):
        raise PacketError("unknown_dictionary", f"targets compressed with unknown dictionary {dictionary_id}")
    frame = root.TargetsZstdAsNumpy()
    frame = frame.tobytes() if isinstance(frame, np.ndarray) else b""
    if n == 0:
        if frame:
            raise PacketError("inconsistent_lengths", "target planes in a packet of zero targets")
        raw = b""
    elif not frame:
        raise PacketError("inconsistent_lengths", f"{n} targets announced, no target planes")
    else:
        # Room beyond the announced size, so a moderately longer frame shows as a length mismatch;
        # still bounded, so no frame can make the decoder allocate or inflate much.
        raw = compression.decompress(frame, dictionary_id, 2 * expected + 1024)
    forecasts = planes.unpack(raw, n, n_steps, np.array(pose[:2]), step_s, quantum_m, prediction_time_ns)
    return ForecastPacket(
        sender_id=sender_id,
        sequence=sequence,
        gps_send_time_ns=gps_send_time_ns,
        sender_pose=pose,
        forecasts=forecasts,
        position_quantum_m=quantum_m,
        clock_offset_ns=clock_offset_ns,
        clock_std_ns=CLOCK_STD_UNKNOWN if clock_std_100us == _CLOCK_STD_UNKNOWN_CODE else clock_std_100us * _CLOCK_STD_UNIT_NS,
        schema_version=version,
        certificate_digest=certificate_digest,
        authenticated=verifier is not None or certificate_key is not None,
    )


def _check_certified(
    certificate_key: CertificateKey, sender_id: str, digest: int, sequence: int, scheme: int, body: bytes, signature: bytes
) -> None:
    """The certificate the packet names (a cache lookup), then its signature under that key."""
    if scheme != SignatureScheme.Ed25519:
        raise PacketError("bad_signature", f"unsigned packet from {sender_id!r}; a signature is required")
    key = certificate_key(sender_id, digest)
    if isinstance(key, str):
        if key == "unknown_certificate":
            raise CertificateUnknown(sender_id, digest, sequence)
        raise PacketError(key, f"certificate {digest:016x} of {sender_id!r}")
    if not key.verifies(signature, body):
        raise PacketError("bad_signature", f"the signature does not match {sender_id!r}'s certified key")


# peek_admission: the table's layout read with a few struct calls (the generated accessors cost
# ~15 Python calls per field). Vtable slots of Packet's fields, in schema order:
_SLOT_VERSION, _SLOT_HEADER, _SLOT_SENDER = 4, 6, 8
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_I32 = struct.Struct("<i")
_THREE_SLOTS = struct.Struct("<HHH")


class PeekedHeader(NamedTuple):
    """What peek_admission reads of a packet before any decode or verification (unverified)."""

    sender_id: str
    sequence: int
    certificate_digest: int
    gps_ns: int  # its GPS time as its sender states it: the stamp less the stated clock offset


def peek_admission(buffer: bytes) -> PeekedHeader | None:
    """The sender id, sequence, certificate digest and stated GPS time of a signed packet of this
    schema version whose table, header and sender id all lie inside its body, read without the
    generated accessors: what a receiver's cheap checks (replay, rate limit, a realtime receiver's
    staleness) need, at a fraction of a decode's cost.

    None for anything else (unsigned, another version, a field outside the body, an odd vtable):
    only the full decode (decode_packet) says why such a buffer is rejected. Where this answers,
    decode_packet reads the same three values and passes its checks up to the admission (tests
    check both on mutated packets), so a receiver may run its admission on them and then decode
    with admit=None."""
    limit = len(buffer) - SIGNATURE_BYTES  # every read must lie in the signed body
    if limit < _MIN_BODY_BYTES:
        return None
    table = _U32.unpack_from(buffer, 0)[0]
    if table + 4 > limit:
        return None
    vtable = table - _I32.unpack_from(buffer, table)[0]
    if vtable < 0 or vtable + 10 > limit or _U16.unpack_from(buffer, vtable)[0] < 10:  # 10: room for the first three slots
        return None
    version_at, header_at, sender_at = _THREE_SLOTS.unpack_from(buffer, vtable + 4)
    if not (version_at and header_at and sender_at):
        return None
    if table + version_at + 2 > limit or _U16.unpack_from(buffer, table + version_at)[0] != SCHEMA_VERSION:
        return None
    header = table + header_at
    if header + HEADER_STRUCT.size > limit:
        return None
    fields = HEADER_STRUCT.unpack_from(buffer, header)
    if fields[_SCHEME_FIELD] != SignatureScheme.Ed25519:
        return None
    sender_ref = table + sender_at
    if sender_ref + 4 > limit:
        return None
    string = sender_ref + _U32.unpack_from(buffer, sender_ref)[0]
    if string + 4 > limit:
        return None
    length = _U32.unpack_from(buffer, string)[0]
    if not 0 < length <= MAX_SENDER_ID_BYTES or string + 4 + length > limit:
        return None
    try:
        sender_id = buffer[string + 4 : string + 4 + length].decode("utf-8")
    except UnicodeDecodeError:
        return None
    gps_ns = int(fields[_STAMP_FIELD]) - int(fields[_OFFSET_FIELD])
    return PeekedHeader(sender_id, int(fields[_SEQUENCE_FIELD]), int(fields[_DIGEST_FIELD]), gps_ns)


def _header_fields(root: Packet) -> tuple:
    """The header's fields in schema order, as the generated Header accessors read them."""
    header = root.Header()
    if header is None:
        raise PacketError("undecodable", "missing header")
    return HEADER_STRUCT.unpack_from(header._tab.Bytes, header._tab.Pos)
