"""V2V packet codec: quantization bounds of the round trip, and rejection of malformed buffers."""

from __future__ import annotations

import struct
import warnings

import numpy as np
import pytest

from vehicle_agent.codec.packet import (
    SCHEMA_VERSION,
    VARIANCE_LOG_STEP,
    VARIANCE_MIN_M2,
    ForecastPacket,
    PacketError,
    decode_packet,
    encode_packet,
)
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.scenario.model import ObjectClass

# Documented bound of the log-quantized variances, plus float32 storage of the scale fields.
VARIANCE_REL_ERROR = np.exp(VARIANCE_LOG_STEP / 2) - 1 + 1e-6
F32_REL = 1e-6


def _random_forecasts(rng: np.random.Generator, n_targets: int, n_steps: int, step_s: float = 0.1, spread_m: float = 40.0) -> ForecastSet:
    state = rng.uniform(-500.0, 500.0, size=(n_targets, 2))
    return ForecastSet(
        prediction_time_ns=int(rng.integers(0, 2**62)),
        step_s=step_s,
        target_id=rng.integers(0, 2**32, size=n_targets, dtype=np.int64),
        target_class=rng.integers(0, len(ObjectClass), size=n_targets, dtype=np.int64),
        size_m=np.round(rng.uniform(0.3, 15.0, size=(n_targets, 3)), 2),  # on the 1 cm wire grid
        state_xy_m=state,
        velocity_mps=rng.normal(scale=10.0, size=(n_targets, 2)),
        yaw_rad=rng.uniform(-np.pi, np.pi, size=n_targets),
        mean_xy_m=state[:, None, :] + rng.uniform(-spread_m, spread_m, size=(n_targets, n_steps, 2)),
        # Log-uniform over the representable range 1e-4 .. 1e-4 * exp(255 * 0.08) ~ 7e4 m^2.
        var_xy_m2=VARIANCE_MIN_M2 * np.exp(rng.uniform(0.0, 255 * VARIANCE_LOG_STEP, size=(n_targets, n_steps, 2))),
    )


def _packet(forecasts: ForecastSet, **overrides: object) -> ForecastPacket:
    fields: dict[str, object] = dict(
        sender_id="iv_0", sequence=17, gps_send_time_ns=1_700_000_000_123_456_789, sender_pose=(123.25, -45.5, 0.75), forecasts=forecasts
    )
    fields.update(overrides)
    return ForecastPacket(**fields)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def valid_buffer() -> bytes:
    return encode_packet(_packet(_random_forecasts(np.random.default_rng(0), n_targets=3, n_steps=5)))


@pytest.mark.parametrize(
    ("seed", "n_targets", "n_steps", "quantum"),
    [(0, 1, 1, 0.01), (1, 5, 20, 0.01), (2, 12, 30, 0.02), (3, 3, 50, 0.005)],
    ids=["one-target-one-step", "five-targets-2s", "twelve-targets-coarse", "fine-quantum"],
)
def test_round_trip_within_quantization_bounds(seed: int, n_targets: int, n_steps: int, quantum: float) -> None:
    rng = np.random.default_rng(seed)
    forecasts = _random_forecasts(rng, n_targets, n_steps, spread_m=0.9 * 32767 * quantum)
    sent = _packet(forecasts, position_quantum_m=quantum, sequence=int(rng.integers(0, 2**32)))
    got = decode_packet(encode_packet(sent))
    out = got.forecasts

    assert got.sender_id == sent.sender_id
    assert got.sequence == sent.sequence
    assert got.gps_send_time_ns == sent.gps_send_time_ns
    assert got.schema_version == SCHEMA_VERSION
    assert got.sender_pose[:2] == sent.sender_pose[:2]  # doubles on the wire
    assert got.sender_pose[2] == pytest.approx(sent.sender_pose[2], rel=F32_REL)
    assert got.position_quantum_m == pytest.approx(quantum, rel=F32_REL)
    assert out.prediction_time_ns == forecasts.prediction_time_ns
    assert out.step_s == pytest.approx(forecasts.step_s, rel=F32_REL)
    assert out.n_targets == n_targets and out.n_steps == n_steps

    np.testing.assert_array_equal(out.target_id, forecasts.target_id)
    np.testing.assert_array_equal(out.target_class, forecasts.target_class)
    np.testing.assert_allclose(out.size_m, forecasts.size_m, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(out.state_xy_m, forecasts.state_xy_m)
    np.testing.assert_allclose(out.velocity_mps, forecasts.velocity_mps, rtol=F32_REL)
    np.testing.assert_allclose(out.yaw_rad, forecasts.yaw_rad, rtol=F32_REL)
    # Offsets are rounded to the quantum; the quantum travels as float32, which adds up to one
    # float32 rounding (2^-24 relative) of the offset on top of quantum / 2.
    position_error = np.abs(out.mean_xy_m - forecasts.mean_xy_m)
    offset_m = np.abs(forecasts.mean_xy_m - forecasts.state_xy_m[:, None, :])
    assert np.all(position_error <= quantum / 2 + 2.0**-24 * offset_m + 1e-9)
    relative = np.abs(out.var_xy_m2 / forecasts.var_xy_m2 - 1.0)
    assert relative.max() <= VARIANCE_REL_ERROR


def test_sizes_are_rounded_to_centimetres() -> None:
    forecasts = _random_forecasts(np.random.default_rng(5), 4, 3)
    sizes = np.array([[4.123, 1.806, 1.5049], [0.004, 2.0, 3.0], [12.346, 2.556, 3.9951], [1.0, 1.0, 1.0]])
    forecasts = ForecastSet(**{**forecasts.__dict__, "size_m": sizes})
    out = decode_packet(encode_packet(_packet(forecasts))).forecasts
    # 0.004 m clamps to the 1 cm minimum: a box is never sent with a zero dimension.
    expected = np.array([[4.12, 1.81, 1.50], [0.01, 2.0, 3.0], [12.35, 2.56, 4.00], [1.0, 1.0, 1.0]])
    np.testing.assert_allclose(out.size_m, expected, rtol=0, atol=1e-9)


def test_variance_clamped_to_representable_range() -> None:
    forecasts = _random_forecasts(np.random.default_rng(6), 1, 2)
    var = np.array([[[1e-8, 0.0], [1e9, VARIANCE_MIN_M2]]])
    forecasts = ForecastSet(**{**forecasts.__dict__, "var_xy_m2": var})
    out = decode_packet(encode_packet(_packet(forecasts))).forecasts
    top = VARIANCE_MIN_M2 * np.exp(255 * VARIANCE_LOG_STEP)
    np.testing.assert_allclose(out.var_xy_m2, [[[VARIANCE_MIN_M2, VARIANCE_MIN_M2], [top, VARIANCE_MIN_M2]]], rtol=1e-5)


def test_empty_forecast_set_round_trip() -> None:
    sent = _packet(ForecastSet.empty(prediction_time_ns=5_000_000_000, step_s=0.1, n_steps=20))
    got = decode_packet(encode_packet(sent))
    assert got.sender_id == "iv_0" and got.sequence == 17
    assert got.forecasts.n_targets == 0 and got.forecasts.n_steps == 20
    assert got.forecasts.mean_xy_m.shape == (0, 20, 2)
    assert got.forecasts.var_xy_m2.shape == (0, 20, 2)
    assert got.forecasts.prediction_time_ns == 5_000_000_000


# Just under the int16 limit (exactly 32767 quanta may land a float rounding above it).
@pytest.mark.parametrize("quanta", [32766.9, -32766.9], ids=["max-positive", "max-negative"])
def test_largest_offset_fits(quanta: float) -> None:
    forecasts = _random_forecasts(np.random.default_rng(8), 1, 1)
    mean = forecasts.state_xy_m[:, None, :] + quanta * 0.01
    out = decode_packet(encode_packet(_packet(ForecastSet(**{**forecasts.__dict__, "mean_xy_m": mean})))).forecasts
    np.testing.assert_allclose(out.mean_xy_m, mean, atol=0.005 + 1e-5)


@pytest.mark.parametrize(("offset_m", "quantum"), [(327.7, 0.01), (-400.0, 0.01), (700.0, 0.02)], ids=["just-over", "negative", "coarse"])
def test_offset_too_large_raises_on_encode(offset_m: float, quantum: float) -> None:
    forecasts = _random_forecasts(np.random.default_rng(9), 2, 4)
    mean = forecasts.mean_xy_m.copy()
    mean[1, 3, 0] = forecasts.state_xy_m[1, 0] + offset_m
    with pytest.raises(ValueError, match="position_quantum_m"):
        encode_packet(_packet(ForecastSet(**{**forecasts.__dict__, "mean_xy_m": mean}), position_quantum_m=quantum))


def _reason(buffer: bytes) -> str:
    with pytest.raises(PacketError) as info:
        decode_packet(buffer)
    return info.value.reason


def test_empty_buffer_is_undecodable() -> None:
    assert _reason(b"") == "undecodable"


@pytest.mark.parametrize("length", [1, 7, 8, 64, 1500], ids=["1B", "7B", "8B", "64B", "1500B"])
def test_random_bytes_are_undecodable(length: int) -> None:
    buffer = np.random.default_rng(length).integers(0, 256, size=length, dtype=np.uint8).tobytes()
    assert _reason(buffer) == "undecodable"


def test_random_bytes_with_identifier_raise_packet_error_only() -> None:
    rng = np.random.default_rng(99)
    for _ in range(300):
        body = bytearray(rng.integers(0, 256, size=int(rng.integers(8, 200)), dtype=np.uint8).tobytes())
        body[4:8] = b"V2VP"
        with pytest.raises(PacketError):
            decode_packet(bytes(body))


def test_wrong_schema_version_rejected() -> None:
    buffer = encode_packet(_packet(_random_forecasts(np.random.default_rng(1), 2, 3), schema_version=2))
    assert _reason(buffer) == "unknown_schema_version"


def test_unknown_object_class_rejected() -> None:
    forecasts = _random_forecasts(np.random.default_rng(4), 2, 3)
    forecasts = ForecastSet(**{**forecasts.__dict__, "target_class": np.array([0, len(ObjectClass)])})
    assert _reason(encode_packet(_packet(forecasts))) == "out_of_range"


def test_non_finite_state_rejected() -> None:
    forecasts = _random_forecasts(np.random.default_rng(4), 2, 3)
    velocity = forecasts.velocity_mps.copy()
    velocity[0, 1] = np.inf
    forecasts = ForecastSet(**{**forecasts.__dict__, "velocity_mps": velocity})
    assert _reason(encode_packet(_packet(forecasts))) == "out_of_range"


def test_every_truncation_raises_packet_error_or_decodes(valid_buffer: bytes) -> None:
    for length in range(len(valid_buffer)):
        try:
            decode_packet(valid_buffer[:length])
        except PacketError:
            pass  # any other exception type fails the test


def _mutations(buffer: bytes, skip: range = range(0)) -> list[bytes]:
    """Each byte set to a few values: single-bit flips, all-bits flip and the extremes."""
    out = []
    for index, byte in enumerate(buffer):
        if index in skip:
            continue
        for value in {byte ^ 0x01, byte ^ 0x10, byte ^ 0x80, byte ^ 0xFF, 0x00, 0x7F, 0xFF} - {byte}:
            mutated = bytearray(buffer)
            mutated[index] = value
            out.append(bytes(mutated))
    return out


def _decode_all(buffers: list[bytes]) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nonsense scale fields may overflow exp()
        for buffer in buffers:
            try:
                decode_packet(buffer)
            except PacketError:
                pass


def _vtable_span(buffer: bytes) -> range:
    """Bytes of the root table's vtable (FlatBuffers layout: root uoffset, table soffset to vtable)."""
    (table,) = struct.unpack_from("<I", buffer, 0)
    (soffset,) = struct.unpack_from("<i", buffer, table)
    vtable = table - soffset
    (vtable_size,) = struct.unpack_from("<H", buffer, vtable)
    return range(vtable, vtable + vtable_size)


def test_single_byte_mutations_outside_vtable_raise_packet_error_only(valid_buffer: bytes) -> None:
    _decode_all(_mutations(valid_buffer, skip=_vtable_span(valid_buffer)))


def test_single_byte_mutations_anywhere_raise_packet_error_only(valid_buffer: bytes) -> None:
    _decode_all(_mutations(valid_buffer))


def test_sender_pose_offset_past_buffer_end_is_packet_error(valid_buffer: bytes) -> None:
    # sender_pose is field 5 of Packet: its uint16 offset sits at vtable + 4 + 2 * 5.
    mutated = bytearray(valid_buffer)
    struct.pack_into("<H", mutated, _vtable_span(valid_buffer).start + 14, 0xFFF0)
    with pytest.raises(PacketError):
        decode_packet(bytes(mutated))
