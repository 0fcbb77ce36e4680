"""Encode and decode V2V forecast packets (schemas/v2v_packet.fbs) with numpy vector copies.

Quantization: forecast positions travel as int16 offsets from the target's current position in
units of `position_quantum_m` (max reconstruction error = quantum / 2); variances travel as
uint8 log-quantized codes (max relative error = exp(step / 2) - 1). Decoding never raises
anything but `PacketError`, whose `reason` the receiver counts.
"""

from __future__ import annotations

import dataclasses

import flatbuffers
import numpy as np

from schemas.v2v import Packet as fb_packet
from schemas.v2v.Packet import Packet
from schemas.v2v.Pose import CreatePose
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.scenario.model import ObjectClass

SCHEMA_VERSION = 1
FILE_IDENTIFIER = b"V2VP"
VARIANCE_MIN_M2 = 1e-4
VARIANCE_LOG_STEP = 0.08  # 255 codes span 1e-4 .. ~7e4 m^2 with <= 4.1% relative error
_INT16_MAX = np.iinfo(np.int16).max
_N_CLASSES = len(ObjectClass)


class PacketError(ValueError):
    """A received buffer that cannot be used; `reason` is a short counter key."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclasses.dataclass(frozen=True, eq=False)
class ForecastPacket:
    """A decoded (or to-be-encoded) broadcast: who sent it, when, from where, and its forecasts."""

    sender_id: str
    sequence: int
    gps_send_time_ns: int
    sender_pose: tuple[float, float, float]  # x_m, y_m, yaw_rad
    forecasts: ForecastSet
    position_quantum_m: float = 0.01
    clock_offset_ns: int = 0  # sender's stated (local - GPS) offset: GPS time = stamp - offset
    schema_version: int = SCHEMA_VERSION


def encode_packet(packet: ForecastPacket) -> bytes:
    """Serialize `packet`; raises ValueError when a forecast offset does not fit in int16 quanta."""
    forecasts = packet.forecasts
    # The quantum travels as float32: quantize with that very value so the error bound is exact.
    quantum = float(np.float32(packet.position_quantum_m))
    offsets = (forecasts.mean_xy_m - forecasts.state_xy_m[:, None, :]) / quantum
    if not (np.all(np.isfinite(offsets)) and np.all(np.isfinite(forecasts.var_xy_m2))):
        raise ValueError("forecast positions and variances must be finite to be encoded")
    if offsets.size and np.max(np.abs(offsets)) > _INT16_MAX:
        raise ValueError(f"a forecast offset exceeds {_INT16_MAX * quantum:.1f} m; raise position_quantum_m")
    offset_q = np.round(offsets).astype(np.int16)
    variance = np.maximum(forecasts.var_xy_m2, VARIANCE_MIN_M2)
    variance_q = np.clip(np.round(np.log(variance / VARIANCE_MIN_M2) / VARIANCE_LOG_STEP), 0, 255).astype(np.uint8)
    size_cm = np.clip(np.round(forecasts.size_m * 100.0), 1, np.iinfo(np.uint16).max).astype(np.uint16)

    builder = flatbuffers.Builder(256 + 120 * forecasts.n_targets * max(forecasts.n_steps, 1) // 10)
    sender = builder.CreateString(packet.sender_id)
    vectors = {
        "TargetId": builder.CreateNumpyVector(forecasts.target_id.astype(np.uint32)),
        "TargetClass": builder.CreateNumpyVector(forecasts.target_class.astype(np.uint8)),
        "SizeCm": builder.CreateNumpyVector(size_cm.ravel()),
        "StateXyM": builder.CreateNumpyVector(forecasts.state_xy_m.astype(np.float64).ravel()),
        "VelocityMps": builder.CreateNumpyVector(forecasts.velocity_mps.astype(np.float32).ravel()),
        "YawRad": builder.CreateNumpyVector(forecasts.yaw_rad.astype(np.float32)),
        "OffsetQ": builder.CreateNumpyVector(offset_q.ravel()),
        "VarianceQ": builder.CreateNumpyVector(variance_q.ravel()),
    }
    fb_packet.Start(builder)
    fb_packet.AddSchemaVersion(builder, packet.schema_version)
    fb_packet.AddSenderId(builder, sender)
    fb_packet.AddSequence(builder, packet.sequence)
    fb_packet.AddGpsSendTimeNs(builder, packet.gps_send_time_ns)
    fb_packet.AddPredictionTimeNs(builder, forecasts.prediction_time_ns)
    fb_packet.AddClockOffsetNs(builder, packet.clock_offset_ns)
    x_m, y_m, yaw_rad = packet.sender_pose
    fb_packet.AddSenderPose(builder, CreatePose(builder, x_m, y_m, yaw_rad))
    fb_packet.AddStepS(builder, forecasts.step_s)
    fb_packet.AddNSteps(builder, forecasts.n_steps)
    fb_packet.AddPositionQuantumM(builder, quantum)
    fb_packet.AddVarianceMinM2(builder, VARIANCE_MIN_M2)
    fb_packet.AddVarianceLogStep(builder, VARIANCE_LOG_STEP)
    for name, vector in vectors.items():
        getattr(fb_packet, f"Add{name}")(builder, vector)
    builder.Finish(fb_packet.End(builder), file_identifier=FILE_IDENTIFIER)
    return bytes(builder.Output())


def decode_packet(buffer: bytes) -> ForecastPacket:
    """Parse and validate a packet; any defect raises PacketError with a counted reason."""
    if len(buffer) < 8 or not Packet.PacketBufferHasIdentifier(buffer, 0):
        raise PacketError("undecodable", f"{len(buffer)} bytes without the {FILE_IDENTIFIER!r} identifier")
    try:
        root = Packet.GetRootAs(buffer, 0)
        version = root.SchemaVersion()
        if version != SCHEMA_VERSION:
            raise PacketError("unknown_schema_version", f"schema version {version}, expected {SCHEMA_VERSION}")
        sender = root.SenderId()
        pose_table = root.SenderPose()
        # Struct fields are read lazily: read them here so a corrupt offset is caught below.
        pose = None if pose_table is None else (float(pose_table.XM()), float(pose_table.YM()), float(pose_table.YawRad()))
        n_steps = root.NSteps()
        ids = _vector(root.TargetIdAsNumpy(), root.TargetIdIsNone())
        n = ids.shape[0]
        classes = _vector(root.TargetClassAsNumpy(), root.TargetClassIsNone())
        size_cm = _vector(root.SizeCmAsNumpy(), root.SizeCmIsNone())
        state = _vector(root.StateXyMAsNumpy(), root.StateXyMIsNone())
        velocity = _vector(root.VelocityMpsAsNumpy(), root.VelocityMpsIsNone())
        yaw = _vector(root.YawRadAsNumpy(), root.YawRadIsNone())
        offset_q = _vector(root.OffsetQAsNumpy(), root.OffsetQIsNone())
        variance_q = _vector(root.VarianceQAsNumpy(), root.VarianceQIsNone())
        expected = {"target_class": (classes, n), "size_cm": (size_cm, 3 * n), "state_xy_m": (state, 2 * n), "velocity_mps": (velocity, 2 * n), "yaw_rad": (yaw, n), "offset_q": (offset_q, 2 * n * n_steps), "variance_q": (variance_q, 2 * n * n_steps)}
        for name, (vector, length) in expected.items():
            if vector.shape[0] != length:
                raise PacketError("inconsistent_lengths", f"{name} has {vector.shape[0]} values, expected {length}")
        quantum = root.PositionQuantumM()
        step_s = root.StepS()
        header = (root.Sequence(), root.GpsSendTimeNs(), root.PredictionTimeNs(), root.VarianceMinM2(), root.VarianceLogStep(), root.ClockOffsetNs())
    except PacketError:
        raise
    except Exception as error:  # flatbuffers raises assorted errors on corrupt offsets
        raise PacketError("undecodable", f"{type(error).__name__}: {error}") from error

    sequence, gps_send_time_ns, prediction_time_ns, variance_min, variance_step, clock_offset_ns = header
    if sender is None or not sender:
        raise PacketError("undecodable", "empty sender id")
    if pose is None:
        raise PacketError("undecodable", "missing sender pose")
    scales = np.array([quantum, step_s, variance_min, variance_step])
    if not (np.all(np.isfinite(scales)) and np.all(scales > 0)) or n_steps == 0:
        raise PacketError("out_of_range", "non-positive or non-finite quantum, step, variance scale or step count")
    if quantum > 1.0 or step_s > 10.0 or variance_step > 1.0 or not np.all(np.isfinite(pose)):
        raise PacketError("out_of_range", f"implausible quantum {quantum} m, step {step_s} s, variance step {variance_step} or pose {pose}")
    if n and np.any(classes >= _N_CLASSES):
        raise PacketError("out_of_range", "unknown object class")
    state_xy = state.reshape(n, 2)
    if not (np.all(np.isfinite(state_xy)) and np.all(np.isfinite(velocity)) and np.all(np.isfinite(yaw))):
        raise PacketError("out_of_range", "non-finite target state")
    mean = state_xy[:, None, :] + offset_q.reshape(n, n_steps, 2).astype(np.float64) * quantum
    variance = variance_min * np.exp(variance_q.reshape(n, n_steps, 2).astype(np.float64) * variance_step)
    forecasts = ForecastSet(
        prediction_time_ns=int(prediction_time_ns),
        step_s=float(step_s),
        target_id=ids.astype(np.int64),
        target_class=classes.astype(np.int64),
        size_m=size_cm.reshape(n, 3).astype(np.float64) / 100.0,
        state_xy_m=state_xy.astype(np.float64),
        velocity_mps=velocity.reshape(n, 2).astype(np.float64),
        yaw_rad=yaw.astype(np.float64),
        mean_xy_m=mean,
        var_xy_m2=variance,
    )
    return ForecastPacket(
        sender_id=sender.decode("utf-8", errors="replace"),
        sequence=int(sequence),
        gps_send_time_ns=int(gps_send_time_ns),
        sender_pose=pose,
        forecasts=forecasts,
        position_quantum_m=float(quantum),
        clock_offset_ns=int(clock_offset_ns),
        schema_version=int(version),
    )


def _vector(values: object, is_none: bool) -> np.ndarray:
    # An absent vector reads as the int 0 from the generated accessors; treat it as empty.
    return np.zeros(0) if is_none or not isinstance(values, np.ndarray) else values
