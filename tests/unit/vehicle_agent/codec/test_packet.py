"""V2V packet codec: stated reconstruction bounds, rejection of malformed buffers with a reason, the budget."""

from __future__ import annotations

import dataclasses
import threading
import warnings

import numpy as np
import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas.v2v.Packet import Packet
from tests.unit.vehicle_agent.codec.support import SENDER_POSE, make_packet, random_forecasts
from vehicle_agent.codec import compression, planes
from vehicle_agent.codec import packet as packet_module
from vehicle_agent.codec.packet import (
    DEFAULT_MAX_BYTES,
    HEADER_STRUCT,
    REASONS,
    SCHEMA_VERSION,
    SIZE_QUANTUM_M,
    STATE_QUANTUM_M,
    VARIANCE_MAX_M2,
    VARIANCE_MIN_M2,
    VARIANCE_REL_ERROR,
    ForecastPacket,
    PacketError,
    decode_packet,
    encode_packet,
    encode_within_budget,
    in_id_order,
)
from vehicle_agent.codec.priority import priority_order
from vehicle_agent.codec.signing import PacketSigner, PacketVerifier, derive_keypair
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.scenario.model import ObjectClass

F32_REL = 2.0**-23
POSITION_BOUND_M = 0.05  # the requirement; the stated bound is quantum / 2 <= this
EPS_M = 1e-8  # float rounding on coordinates of ~1e3 m
PRIVATE, PUBLIC = derive_keypair(0, "iv_0")
SIGNER = PacketSigner(PRIVATE)
VERIFIER = PacketVerifier({"iv_0": PUBLIC})
FAST = settings(deadline=None, max_examples=200, database=None, suppress_health_check=[HealthCheck.too_slow])


def _with(forecasts: ForecastSet, **fields: object) -> ForecastSet:
    return dataclasses.replace(forecasts, **fields)


def _reason(buffer: bytes, verifier: PacketVerifier | None = None) -> str:
    with pytest.raises(PacketError) as info:
        decode_packet(buffer, verifier)
    assert info.value.reason in REASONS
    return info.value.reason


def _patch_header(buffer: bytes, **fields: object) -> bytes:
    """`buffer` with header struct fields replaced (by schema name, e.g. n_targets=3)."""
    names = [
        "gps_send_time_ns",
        "prediction_time_ns",
        "clock_offset_ns",
        "certificate_digest",
        "sender_x_cm",
        "sender_y_cm",
        "sequence",
        "step_s",
        "position_quantum_m",
        "dictionary_id",
        "sender_yaw",
        "n_targets",
        "n_steps",
        "signature",
        "clock_std_100us",
    ]
    position = Packet.GetRootAs(buffer, 0).Header()._tab.Pos
    values = list(HEADER_STRUCT.unpack_from(buffer, position))
    for name, value in fields.items():
        values[names.index(name)] = value
    patched = bytearray(buffer)
    HEADER_STRUCT.pack_into(patched, position, *values)
    return bytes(patched)


def _decodes_or_packet_error(buffer: bytes, verifier: PacketVerifier | None = None) -> ForecastPacket | None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a decoder that warns on garbage is computing on garbage
        try:
            return decode_packet(buffer, verifier)
        except PacketError as error:
            assert error.reason in REASONS
            return None


def assert_round_trip(sent: ForecastPacket, got: ForecastPacket, rows: np.ndarray | None = None) -> None:
    """Every field within its stated bound (see vehicle_agent/codec/packet.py); targets come in
    ascending id order (`rows`: which sent row each decoded target is)."""
    if rows is None:
        rows = in_id_order(sent.forecasts.target_id, np.arange(sent.forecasts.n_targets))
    f = _take(sent.forecasts, rows)
    out = got.forecasts
    quantum = got.position_quantum_m
    assert quantum <= sent.position_quantum_m
    assert quantum / 2 <= POSITION_BOUND_M
    assert (got.sender_id, got.sequence, got.gps_send_time_ns, got.clock_offset_ns) == (
        sent.sender_id,
        sent.sequence,
        sent.gps_send_time_ns,
        sent.clock_offset_ns,
    )
    assert got.schema_version == SCHEMA_VERSION
    assert np.abs(np.subtract(got.sender_pose[:2], sent.sender_pose[:2])).max() <= packet_module.SENDER_POSITION_QUANTUM_M / 2 + EPS_M
    assert abs(np.angle(np.exp(1j * (got.sender_pose[2] - sent.sender_pose[2])))) <= np.pi / packet_module.SENDER_YAW_CODES + 1e-9
    assert got.position_quantum_m == quantum
    assert out.prediction_time_ns == f.prediction_time_ns
    assert out.step_s == pytest.approx(f.step_s, rel=F32_REL)
    assert (out.n_targets, out.n_steps) == (f.n_targets, f.n_steps)
    assert out.mean_xy_m.shape == f.mean_xy_m.shape and out.var_xy_m2.shape == f.var_xy_m2.shape
    np.testing.assert_array_equal(out.target_id, f.target_id)
    np.testing.assert_array_equal(out.target_class, f.target_class)
    if f.n_targets == 0:
        return
    assert np.abs(out.mean_xy_m - f.mean_xy_m).max() <= quantum / 2 + EPS_M
    assert np.abs(out.state_xy_m - f.state_xy_m).max() <= STATE_QUANTUM_M / 2 + EPS_M
    velocity_limit = 32767 * planes.VELOCITY_QUANTUM_MPS
    velocity_error = np.abs(out.velocity_mps - np.clip(f.velocity_mps, -velocity_limit, velocity_limit)).max()
    assert velocity_error <= planes.VELOCITY_QUANTUM_MPS / 2 + 1e-9 <= 0.01 + 1e-9
    yaw_error = np.abs(np.angle(np.exp(1j * (out.yaw_rad - f.yaw_rad))))
    assert yaw_error.max() <= np.pi / planes.YAW_CODES + 1e-9
    assert np.all((-np.pi <= out.yaw_rad) & (out.yaw_rad < np.pi))
    assert np.abs(out.size_m - np.clip(f.size_m, 0.1, 25.5)).max() <= SIZE_QUANTUM_M / 2 + 1e-9
    clamped = np.clip(f.var_xy_m2, VARIANCE_MIN_M2, VARIANCE_MAX_M2)
    assert np.abs(out.var_xy_m2 / clamped - 1.0).max() <= VARIANCE_REL_ERROR + 1e-9
    assert VARIANCE_REL_ERROR <= 0.10


def _take(forecasts: ForecastSet, rows: np.ndarray) -> ForecastSet:
    fields = {f.name: getattr(forecasts, f.name) for f in dataclasses.fields(forecasts)}
    return ForecastSet(**{name: value[rows] if isinstance(value, np.ndarray) else value for name, value in fields.items()})


packets = st.builds(
    lambda seed, n, h, step_s, quantum, signed: (
        make_packet(
            random_forecasts(np.random.default_rng(seed), n, h, step_s),
            position_quantum_m=quantum,
            sequence=seed % 2**32,
            clock_offset_ns=seed - 2**40,
        ),
        signed,
    ),
    seed=st.integers(0, 2**48),
    n=st.integers(0, 60),
    h=st.integers(1, 30),
    step_s=st.sampled_from([0.1, 0.2, 0.4, 0.05, 1.0]),
    quantum=st.sampled_from([0.08, 0.1, 0.05, 0.01]),
    signed=st.booleans(),
)


@FAST
@given(packets)
def test_random_packets_round_trip_within_stated_bounds(case: tuple[ForecastPacket, bool]) -> None:
    sent, signed = case
    payload = encode_packet(sent, SIGNER if signed else None, max_bytes=None)
    got = decode_packet(payload, VERIFIER if signed else None)
    assert got.authenticated == signed
    assert_round_trip(sent, got)


def _on_kinematic_curve(forecasts: ForecastSet, acceleration_mps2: np.ndarray) -> ForecastSet:
    """The forecasts replaced by exact constant-acceleration rollouts from their state (a Kalman forecast)."""
    times_s = np.arange(1, forecasts.n_steps + 1) * forecasts.step_s
    mean = (
        forecasts.state_xy_m[:, None, :]
        + forecasts.velocity_mps[:, None, :] * times_s[None, :, None]
        + 0.5 * acceleration_mps2[:, None, :] * times_s[None, :, None] ** 2
    )
    return _with(forecasts, mean_xy_m=mean)


def test_a_constant_acceleration_forecast_costs_almost_nothing() -> None:
    rng = np.random.default_rng(8)
    forecasts = random_forecasts(rng, 30, 20, origin_xy_m=SENDER_POSE[:2])
    smooth = _on_kinematic_curve(forecasts, rng.normal(scale=2.0, size=(30, 2)))
    smooth_payload = encode_packet(make_packet(smooth), max_bytes=None)
    assert_round_trip(make_packet(smooth), decode_packet(smooth_payload))
    noisy_payload = encode_packet(make_packet(forecasts), max_bytes=None)
    # Only the curve's two acceleration codes per target travel: the residuals are all zero.
    assert len(smooth_payload) < len(noisy_payload) - 30 * 20


@pytest.mark.parametrize("quantum", [0.01, 0.08])
def test_far_forecasts_on_a_smooth_curve_fit_at_any_quantum(quantum: float) -> None:
    # 600 m ahead of the state at 2 s: far beyond 32767 quanta of 1 cm, but on its kinematic curve.
    forecasts = random_forecasts(np.random.default_rng(3), 4, 20)
    smooth = _on_kinematic_curve(forecasts, np.full((4, 2), 300.0))
    sent = make_packet(smooth, position_quantum_m=quantum)
    assert_round_trip(sent, decode_packet(encode_packet(sent)))


@pytest.mark.parametrize("quantum", [0.11, 0.0, -0.05, 0.0005])
def test_quantum_outside_the_stated_bound_is_refused(quantum: float) -> None:
    with pytest.raises(ValueError, match="position_quantum_m"):
        encode_packet(make_packet(random_forecasts(np.random.default_rng(1), 1, 2), position_quantum_m=quantum))


def test_non_finite_values_are_refused_on_encode() -> None:
    forecasts = random_forecasts(np.random.default_rng(4), 3, 5)
    for name in ("state_xy_m", "velocity_mps", "mean_xy_m", "var_xy_m2", "size_m"):
        values = getattr(forecasts, name).copy()
        values.flat[1] = np.nan
        with pytest.raises(ValueError):
            encode_packet(make_packet(_with(forecasts, **{name: values})))


def test_sizes_quantized_to_decimetres_and_clamped() -> None:
    forecasts = random_forecasts(np.random.default_rng(5), 3, 3)
    sizes = np.array([[4.53, 1.86, 1.5049], [0.004, 2.0, 30.0], [12.346, 2.55, 3.9951]])
    out = decode_packet(encode_packet(make_packet(_with(forecasts, size_m=sizes, target_id=np.array([3, 8, 9]))))).forecasts
    np.testing.assert_allclose(out.size_m, [[4.5, 1.9, 1.5], [0.1, 2.0, 25.5], [12.3, 2.6, 4.0]], atol=1e-9)


def test_variance_clamped_to_representable_range() -> None:
    forecasts = random_forecasts(np.random.default_rng(6), 1, 2)
    var = np.array([[[1e-8, 0.0], [1e9, np.inf]]])
    out = decode_packet(encode_packet(make_packet(_with(forecasts, var_xy_m2=var)))).forecasts
    np.testing.assert_allclose(out.var_xy_m2, [[[VARIANCE_MIN_M2, VARIANCE_MIN_M2], [VARIANCE_MAX_M2, VARIANCE_MAX_M2]]], rtol=1e-9)


def test_empty_forecast_set_round_trip_and_fits() -> None:
    sent = make_packet(ForecastSet.empty(prediction_time_ns=5_000_000_000, step_s=0.1, n_steps=20))
    encoded = encode_within_budget(sent, SIGNER)
    assert len(encoded.payload) <= DEFAULT_MAX_BYTES and encoded.left_out == 0 and encoded.included.shape == (0,)
    got = decode_packet(encoded.payload, VERIFIER)
    assert_round_trip(sent, got)
    assert got.forecasts.mean_xy_m.shape == (0, 20, 2)


def test_decoding_is_thread_safe() -> None:
    payloads = [encode_packet(make_packet(random_forecasts(np.random.default_rng(seed), 30, 20), sequence=seed)) for seed in range(8)]
    expected = [decode_packet(p).forecasts.mean_xy_m for p in payloads]
    failures: list[str] = []

    def work(offset: int) -> None:
        for i in range(40):
            k = (i + offset) % len(payloads)
            if not np.array_equal(decode_packet(payloads[k]).forecasts.mean_xy_m, expected[k]):
                failures.append(f"thread {offset}, packet {k}")

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not failures


def test_packets_use_the_shipped_dictionary() -> None:
    payload = encode_packet(make_packet(random_forecasts(np.random.default_rng(2), 5, 20)))
    assert compression.shipped_dictionary() is not None
    assert HEADER_STRUCT.unpack_from(payload, Packet.GetRootAs(payload, 0).Header()._tab.Pos)[9] == compression.shipped_dictionary_id() != 0


# --- rejection, with a reason --------------------------------------------------------------


@pytest.fixture(scope="module")
def valid_buffer() -> bytes:
    return encode_packet(make_packet(random_forecasts(np.random.default_rng(0), 3, 5)))


@pytest.fixture(scope="module")
def signed_buffer() -> bytes:
    return encode_packet(make_packet(random_forecasts(np.random.default_rng(0), 3, 5)), SIGNER)


def test_empty_buffer_is_undecodable() -> None:
    assert _reason(b"") == "undecodable"


@FAST
@given(st.binary(max_size=1600), st.booleans())
def test_random_bytes_are_rejected(buffer: bytes, with_identifier: bool) -> None:
    if with_identifier and len(buffer) >= 8:
        buffer = buffer[:4] + b"V2VP" + buffer[8:]
    assert _decodes_or_packet_error(buffer) is None
    assert _decodes_or_packet_error(buffer, VERIFIER) is None


def test_every_truncation_is_rejected(valid_buffer: bytes, signed_buffer: bytes) -> None:
    for length in range(len(valid_buffer)):
        _decodes_or_packet_error(valid_buffer[:length])  # unsigned: any outcome but a crash
    for length in range(len(signed_buffer)):
        assert _decodes_or_packet_error(signed_buffer[:length], VERIFIER) is None


@settings(deadline=None, max_examples=400, database=None)
@given(st.data())
def test_mutated_buffers_raise_packet_error_only(data: st.DataObject) -> None:
    signed = data.draw(st.booleans())
    original = encode_packet(
        make_packet(random_forecasts(np.random.default_rng(data.draw(st.integers(0, 3))), 4, 6)), SIGNER if signed else None
    )
    buffer = bytearray(original)
    for _ in range(data.draw(st.integers(1, 3))):
        index = data.draw(st.integers(0, len(buffer) - 1))
        if data.draw(st.booleans()):
            buffer[index] ^= 1 << data.draw(st.integers(0, 7))
        else:
            buffer[index] = data.draw(st.integers(0, 255))
    _decodes_or_packet_error(bytes(buffer))
    if signed and bytes(buffer) != original:  # every byte is signed: no mutation gets through a verifier
        assert _decodes_or_packet_error(bytes(buffer), VERIFIER) is None


def test_single_byte_mutations_everywhere_raise_packet_error_only(valid_buffer: bytes) -> None:
    for index in range(len(valid_buffer)):
        for value in {valid_buffer[index] ^ 0x01, valid_buffer[index] ^ 0x80, 0x00, 0xFF}:
            mutated = bytearray(valid_buffer)
            mutated[index] = value
            _decodes_or_packet_error(bytes(mutated))


def test_wrong_schema_version_rejected() -> None:
    buffer = encode_packet(make_packet(random_forecasts(np.random.default_rng(1), 2, 3), schema_version=1))
    assert _reason(buffer) == "unknown_schema_version"


def test_unknown_dictionary_rejected(valid_buffer: bytes) -> None:
    assert _reason(_patch_header(valid_buffer, dictionary_id=12345)) == "unknown_dictionary"


def test_unknown_object_class_rejected() -> None:
    forecasts = random_forecasts(np.random.default_rng(4), 2, 3)
    assert _reason(encode_packet(make_packet(_with(forecasts, target_class=np.array([0, len(ObjectClass)]))))) == "out_of_range"


@pytest.mark.parametrize(
    "fields",
    [
        {"step_s": float("nan")},
        {"step_s": -0.1},
        {"step_s": 0.0},
        {"step_s": 1e9},
        {"n_steps": 0},
        {"position_quantum_m": 0.5},
        {"sender_x_cm": 2_000_000_000},
        {"sender_y_cm": -(2**31)},
    ],
    ids=["nan-step", "negative-step", "zero-step", "huge-step", "no-steps", "coarse-quantum", "far-pose-x", "far-pose-y"],
)
def test_absurd_header_values_are_out_of_range(valid_buffer: bytes, fields: dict[str, float]) -> None:
    assert _reason(_patch_header(valid_buffer, **fields)) == "out_of_range"


def test_absurd_target_position_is_out_of_range() -> None:
    pose = (9.99e6, 0.0, 0.0)
    forecasts = random_forecasts(np.random.default_rng(3), 2, 3, origin_xy_m=pose[:2])
    state = forecasts.state_xy_m.copy()
    state[0, 0] = 1.0001e7 + 300.0
    buffer = encode_packet(
        make_packet(
            _with(forecasts, state_xy_m=state, mean_xy_m=forecasts.mean_xy_m + (state - forecasts.state_xy_m)[:, None, :]), sender_pose=pose
        )
    )
    assert _reason(buffer) == "out_of_range"


@pytest.mark.parametrize("n_targets", [2, 4, 0, 1000], ids=["fewer", "more", "zero", "many"])
def test_announced_target_count_must_match_the_planes(valid_buffer: bytes, n_targets: int) -> None:
    assert _reason(_patch_header(valid_buffer, n_targets=n_targets)) == "inconsistent_lengths"


def test_targets_travel_and_decode_in_ascending_id_order() -> None:
    forecasts = _with(random_forecasts(np.random.default_rng(8), 3, 4), target_id=np.array([9, 3, 7]))
    sent = make_packet(forecasts)
    encoded = encode_within_budget(sent)
    np.testing.assert_array_equal(encoded.included, [1, 2, 0])
    got = decode_packet(encoded.payload)
    np.testing.assert_array_equal(got.forecasts.target_id, [3, 7, 9])
    assert_round_trip(sent, got, encoded.included)
    with pytest.raises(ValueError, match="ascending id order"):
        planes.pack(forecasts, np.arange(3), np.zeros(2), 0.1, float(np.float32(0.08)))


def _with_planes(packet: ForecastPacket, edit: object) -> bytes:
    """`packet` serialized with its raw target planes changed in place by edit(planes, n, h)."""
    raw = bytearray(packet_module.raw_target_planes(packet))
    n, h = packet.forecasts.n_targets, packet.forecasts.n_steps
    edit(raw, n, h)  # type: ignore[operator]
    pose_codes = packet_module._sender_pose_codes(*packet.sender_pose)
    step_s, quantum_m = float(np.float32(packet.forecasts.step_s)), packet_module._wire_quantum(packet.position_quantum_m)
    return packet_module._serialize(packet, packet.sender_id.encode(), pose_codes, bytes(raw), n, step_s, quantum_m, False)


def test_yaw_code_beyond_half_a_turn_is_out_of_range() -> None:
    packet = make_packet(random_forecasts(np.random.default_rng(9), 1, 3))

    def set_yaw_code(raw: bytearray, n: int, h: int) -> None:
        yaw_low = 12 * n + 2 * n  # 16-bit group after the velocities; high byte one plane later
        zigzag = 2 * (planes.YAW_CODES // 2)  # the code +YAW_CODES / 2: pi, outside [-pi, pi)
        raw[yaw_low], raw[yaw_low + n * (5 + 2 * h)] = zigzag & 0xFF, zigzag >> 8

    assert decode_packet(_with_planes(packet, lambda raw, n, h: None)).forecasts.n_targets == 1
    assert _reason(_with_planes(packet, set_yaw_code)) == "out_of_range"


def test_target_ids_summing_beyond_uint32_are_out_of_range() -> None:
    packet = make_packet(_with(random_forecasts(np.random.default_rng(10), 2, 3), target_id=np.array([2**32 - 2, 2**32 - 1])))
    assert decode_packet(encode_packet(packet)).forecasts.target_id.tolist() == [2**32 - 2, 2**32 - 1]

    def overflow(raw: bytearray, n: int, h: int) -> None:
        raw[2 * 3 * n + 1] = 1  # the second id difference gains 2^16

    assert _reason(_with_planes(packet, overflow)) == "out_of_range"


def test_decompression_bombs_rejected(valid_buffer: bytes) -> None:
    # A frame declaring a huge content size, and one that simply expands far beyond the planes.
    declared = zstandard.ZstdCompressor(
        compression_params=zstandard.ZstdCompressionParameters.from_level(3, format=compression.FRAME_FORMAT, write_content_size=1)
    ).compress(b"\0" * (64 << 20))
    undeclared = compression.compress(b"\0" * (64 << 20))[0]
    for frame in (declared, undeclared):
        assert len(frame) < 1 << 16
        with pytest.raises(zstandard.ZstdError):
            compression.decompress(frame, compression.shipped_dictionary_id(), planes.planes_size(3, 5) + 1)
    # Through the packet: planes announced for 3 targets x 5 steps, a frame of 64 MiB of zeros.
    packet = make_packet(random_forecasts(np.random.default_rng(0), 3, 5))
    bomb = packet_module._serialize(packet, b"iv_0", (0, 0, 0), b"\0" * (64 << 20), 3, 0.1, float(np.float32(0.08)), False)
    assert len(bomb) < 1 << 16
    assert _reason(bomb) == "undecodable"


def test_signed_packet_round_trip_and_flags(signed_buffer: bytes) -> None:
    assert decode_packet(signed_buffer, VERIFIER).authenticated
    assert not decode_packet(signed_buffer).authenticated  # no verifier: signature not checked


def test_flipped_body_byte_and_rewrapped_is_bad_signature(signed_buffer: bytes) -> None:
    body, signature = signed_buffer[:-64], signed_buffer[-64:]
    sequence_field = Packet.GetRootAs(body, 0).Header()._tab.Pos + 40  # Header.sequence
    tampered = bytearray(body)
    tampered[sequence_field] ^= 0x01
    assert _reason(bytes(tampered) + signature, VERIFIER) == "bad_signature"
    assert decode_packet(bytes(tampered) + signature).sequence != decode_packet(signed_buffer).sequence  # it did change a used field


def test_wrong_key_is_bad_signature() -> None:
    other = PacketSigner(derive_keypair(1, "iv_0")[0])
    buffer = encode_packet(make_packet(random_forecasts(np.random.default_rng(1), 2, 3)), other)
    assert _reason(buffer, VERIFIER) == "bad_signature"


def test_unsigned_packet_with_verifier_is_bad_signature(valid_buffer: bytes) -> None:
    assert _reason(valid_buffer, VERIFIER) == "bad_signature"


def test_unknown_sender_rejected(signed_buffer: bytes) -> None:
    assert _reason(signed_buffer, PacketVerifier({"iv_9": PUBLIC})) == "unknown_sender"


# --- the budget ----------------------------------------------------------------------------


@settings(deadline=None, max_examples=100, database=None)
@given(seed=st.integers(0, 2**32), n=st.integers(0, 60), h=st.integers(1, 30), max_bytes=st.integers(260, 3000), signed=st.booleans())
def test_budget_keeps_the_highest_priority_targets(seed: int, n: int, h: int, max_bytes: int, signed: bool) -> None:
    rng = np.random.default_rng(seed)
    sent = make_packet(random_forecasts(rng, n, h))
    peers = rng.uniform(-500, 500, size=(int(rng.integers(0, 4)), 2)) + np.array(SENDER_POSE[:2])
    order = priority_order(sent.forecasts, peers, rng.integers(0, 5, size=n))
    encoded = encode_within_budget(sent, SIGNER if signed else None, max_bytes, order)
    assert len(encoded.payload) <= max_bytes
    k = encoded.included.shape[0]
    np.testing.assert_array_equal(encoded.included, in_id_order(sent.forecasts.target_id, order[:k]))  # a prefix of the order
    assert encoded.left_out == n - k
    got = decode_packet(encoded.payload, VERIFIER if signed else None)
    assert_round_trip(sent, got, encoded.included)


def test_budget_fills_the_packet_tightly() -> None:
    sent = make_packet(random_forecasts(np.random.default_rng(3), 60, 20))
    for max_bytes in (400, 700, 1000, 1500):
        encoded = encode_within_budget(sent, SIGNER, max_bytes)
        k = encoded.included.shape[0]
        assert len(encoded.payload) <= max_bytes and 0 < k < 60
        order = priority_order(sent.forecasts, np.zeros((0, 2)), sender_xy_m=np.array(SENDER_POSE[:2]))
        assert len(encode_within_budget(sent, SIGNER, None, order[: k + 1]).payload) > max_bytes
        np.testing.assert_array_equal(encoded.included, in_id_order(sent.forecasts.target_id, order[:k]))  # default: nearest the sender


def test_zero_target_packet_fits_a_tight_budget_and_smaller_is_refused() -> None:
    sent = make_packet(random_forecasts(np.random.default_rng(3), 20, 20))
    header_bytes = len(encode_packet(make_packet(ForecastSet.empty(0, 0.1, 20)), SIGNER))
    encoded = encode_within_budget(sent, SIGNER, header_bytes)
    assert len(encoded.payload) <= header_bytes and encoded.left_out == 20 and encoded.included.shape == (0,)
    assert decode_packet(encoded.payload, VERIFIER).forecasts.n_targets == 0
    with pytest.raises(ValueError, match="max_bytes"):
        encode_within_budget(sent, SIGNER, header_bytes - 1)


def test_legacy_encode_packet_returns_bytes_within_the_default_budget() -> None:
    sent = make_packet(random_forecasts(np.random.default_rng(4), 120, 20))
    payload = encode_packet(sent)
    assert isinstance(payload, bytes) and len(payload) <= DEFAULT_MAX_BYTES
    assert 0 < decode_packet(payload).forecasts.n_targets < 120


def test_bad_priority_order_is_refused() -> None:
    sent = make_packet(random_forecasts(np.random.default_rng(4), 5, 3))
    for order in ([0, 0, 1], [5], [-1]):
        with pytest.raises(ValueError, match="priority_order"):
            encode_within_budget(sent, None, 1500, np.array(order))


@pytest.mark.parametrize(
    ("stated_ns", "decoded_ns"),
    [(0, 0), (1_000, 0), (12_340_000, 12_300_000), (-1, -1), (10**12, 65534 * 100_000)],
    ids=["exact", "gnss-1us", "ntp-12ms", "unknown", "capped"],
)
def test_the_stated_clock_accuracy_travels_in_0_1_ms(stated_ns: int, decoded_ns: int) -> None:
    from vehicle_agent.codec.packet import CLOCK_STD_UNKNOWN, decode_packet, encode_packet

    packet = make_packet(random_forecasts(np.random.default_rng(1), 2, 5), clock_std_ns=stated_ns)
    decoded = decode_packet(encode_packet(packet))
    assert decoded.clock_std_ns == decoded_ns
    assert (decoded.clock_std_ns == CLOCK_STD_UNKNOWN) == (stated_ns < 0)


def _admission_fields_of_the_full_decode(buffer: bytes) -> tuple[str, int] | None:
    """(sender, sequence) that decode_packet hands its admission check, None if it rejects the
    buffer before that check."""
    seen: list[tuple[str, int]] = []

    def admit(sender: str, sequence: int) -> str:
        seen.append((sender, sequence))
        return "replayed"  # stop there

    with pytest.raises(PacketError):
        decode_packet(buffer, None, admit)
    return seen[0] if seen else None


def _mutants(original: bytes, rng: np.random.Generator, n: int) -> list[bytes]:
    out = []
    for k in range(n):
        buffer = bytearray(original)
        if k % 3 == 0:  # bytes changed anywhere, the vtable and offsets included
            for index in rng.integers(0, len(buffer), int(rng.integers(1, 4))):
                buffer[int(index)] = int(rng.integers(256))
        elif k % 3 == 1:  # a byte of the first 64 (root offset, vtable, table, header) changed
            buffer[int(rng.integers(0, 64))] = int(rng.integers(256))
        else:  # cut short or lengthened
            cut = int(rng.integers(0, 2 * len(buffer)))
            buffer = buffer[:cut] if cut < len(buffer) else buffer + bytearray(rng.bytes(cut - len(buffer)))
        out.append(bytes(buffer))
    return out


def test_peek_admission_reads_what_the_full_decode_admits_on() -> None:
    rng = np.random.default_rng(7)
    genuine = [
        encode_packet(
            make_packet(
                random_forecasts(np.random.default_rng(seed), n, 6),
                sequence=seed * 1000 + n,
                certificate_digest=0x0123456789ABCDEF + seed,
                clock_offset_ns=(seed - 2) * 3_000_017,  # the stated GPS time is the stamp less it
            ),
            SIGNER,
        )
        for seed in range(4)
        for n in (0, 1, 5)
    ]
    for buffer in genuine:  # a genuine signed packet always takes the cheap path
        decoded = decode_packet(buffer, VERIFIER)
        gps_ns = decoded.gps_send_time_ns - decoded.clock_offset_ns
        assert packet_module.peek_admission(buffer) == (decoded.sender_id, decoded.sequence, decoded.certificate_digest, gps_ns)
    answered = 0
    for original in genuine:
        for buffer in _mutants(original, rng, 300):
            peeked = packet_module.peek_admission(buffer)
            if peeked is None:
                continue  # the full decode decides
            answered += 1
            assert _admission_fields_of_the_full_decode(buffer) == peeked[:2], buffer.hex()
            header = Packet.GetRootAs(buffer[:-64], 0).Header()  # the digest: in the header the full decode reads
            assert header is not None
            fields = HEADER_STRUCT.unpack_from(header._tab.Bytes, header._tab.Pos)
            assert fields[packet_module._DIGEST_FIELD] == peeked[2]
            assert fields[0] - fields[2] == peeked.gps_ns  # gps_send_time_ns less clock_offset_ns
    assert answered > 1000  # most mutants keep a readable header: the comparison is not vacuous
    for buffer in (b"", bytes(200), encode_packet(make_packet(random_forecasts(rng, 2, 3)))):  # nothing, zeros, unsigned
        assert packet_module.peek_admission(buffer) is None
