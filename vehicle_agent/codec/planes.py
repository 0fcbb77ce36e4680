"""Target planes: the quantized, pre-transformed struct-of-arrays bytes that go into the zstd frame.

The layout is documented in schemas/v2v_packet.fbs. Everything here is vectorised numpy: a
packet of 50 targets x 20 steps is a few dozen array operations each way, no per-target loop.

The pre-transform is chosen for smooth trajectories: each forecast is predicted by a kinematic
curve, the sent velocity plus one least-squares acceleration per axis (itself sent, in 1 cm/s^2),
and only the residuals travel, quantized: a constant-acceleration rollout (the Kalman
predictor's) leaves residuals of zero, a learned forecast small ones. Variance log codes become
first differences along time and y relative to x; signed values are zigzagged so small
magnitudes of either sign are small bytes, and multi-byte values are split into byte planes so
the (mostly zero) high bytes form long runs that zstd codes for almost nothing.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.scenario.model import ObjectClass

STATE_QUANTUM_M = 0.01  # current position, relative to the sender pose
VELOCITY_QUANTUM_MPS = 0.01
ACCELERATION_QUANTUM_MPS2 = 0.01  # of the kinematic curve; its error only moves the residuals
YAW_CODES = 65536  # heading in units of 2 pi / 65536
SIZE_QUANTUM_M = 0.1
SIZE_CODE_MAX = 255  # 25.5 m
VARIANCE_MIN_M2 = 1e-4
VARIANCE_LOG_STEP = 0.19  # relative error <= exp(0.19 / 2) - 1 = 9.97 %
VARIANCE_CODE_MAX = 121  # 1e-4 * exp(121 * 0.19) ~ 9.6e5 m^2, i.e. sigma ~ 1 km
VARIANCE_MAX_M2 = VARIANCE_MIN_M2 * math.exp(VARIANCE_CODE_MAX * VARIANCE_LOG_STEP)
MAX_ABS_POSITION_M = 1e7  # anything farther from the map origin is a corrupt packet

BYTES_PER_TARGET = 4 + 8 + 4 + 2 + 4 + 1 + 3  # id, state, velocity, yaw, acceleration, class, size
BYTES_PER_STEP = 4 + 2  # residual x, y (2 planes each), variance codes x, y

_N_CLASSES = len(ObjectClass)
_INT16_MAX = 32767
_STATE_CODE_MAX = 2**31 - 1
_VELOCITY_CODE_MAX = 32767
_ACCELERATION_CODE_MAX = 32767
_TWO_PI = 2.0 * math.pi


class PlaneError(ValueError):
    """Decoded planes that are inconsistent or out of range; `reason` is a PacketError reason."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def planes_size(n_targets: int, n_steps: int) -> int:
    """Exact decompressed size of the planes of `n_targets` targets over `n_steps` steps."""
    return n_targets * (BYTES_PER_TARGET + BYTES_PER_STEP * n_steps)


MAX_STEPS = 100  # the time transforms are (2h x 2h) matrices, cached per h

# Per-target scalars, as one (n, 8) matrix: state x, y (from the sender), velocity x, y, yaw, size l, w, h.
_SCALAR_SCALE = np.array([1 / STATE_QUANTUM_M] * 2 + [1 / VELOCITY_QUANTUM_MPS] * 2 + [YAW_CODES / _TWO_PI] + [1 / SIZE_QUANTUM_M] * 3)
_SCALAR_LOW = np.array([-_STATE_CODE_MAX] * 2 + [-_VELOCITY_CODE_MAX] * 2 + [-1e15] + [1] * 3)
_SCALAR_HIGH = np.array([_STATE_CODE_MAX] * 2 + [_VELOCITY_CODE_MAX] * 2 + [1e15] + [SIZE_CODE_MAX] * 3)
_LOG_VARIANCE_MIN = math.log(VARIANCE_MIN_M2)


@functools.lru_cache(maxsize=8)
def _time_transforms(h: int) -> tuple[np.ndarray, np.ndarray]:
    """Matrices on a target's interleaved (h, 2) variance codes, viewed as a row of 2h values.

    first: codes -> [x first differences (h), y - x (h)]; `accumulate` inverts it. Products of
    these integer matrices with integer rows are exact in float64.
    """
    k = np.arange(h)
    first = np.zeros((2 * h, 2 * h))
    first[2 * k, k] = 1.0
    first[2 * k[:-1], k[1:]] = -1.0
    first[2 * k + 1, h + k] = 1.0
    first[2 * k, h + k] -= 1.0
    accumulate = np.rint(np.linalg.inv(first))
    return first, accumulate


@functools.lru_cache(maxsize=8)
def _curve_basis(h: int, step_s: float) -> tuple[np.ndarray, np.ndarray, float]:
    """basis: (2, h) rows t_k * velocity quantum and t_k^2 / 2 * acceleration quantum, t_k = (k + 1) step,
    so that [velocity code, acceleration code] @ basis is the curve; and the least-squares terms."""
    times_s = np.arange(1, h + 1) * step_s
    half_t2 = 0.5 * times_s * times_s
    basis = np.stack([times_s * VELOCITY_QUANTUM_MPS, half_t2 * ACCELERATION_QUANTUM_MPS2])
    return basis, half_t2, float(times_s @ half_t2)


def _kinematic_offsets_m(velocity_code: np.ndarray, acceleration_code: np.ndarray, h: int, step_s: float) -> np.ndarray:
    """(n, 2, h) offsets of the curve v t + a t^2 / 2 from wire codes only: both ends compute the
    same floats, so the residual's rounding is the whole reconstruction error."""
    n = velocity_code.shape[0]
    coefficients = np.empty((2 * n, 2))
    coefficients[:, 0] = velocity_code.ravel()
    coefficients[:, 1] = acceleration_code.ravel()
    return (coefficients @ _curve_basis(h, step_s)[0]).reshape(n, 2, h)


def pack(forecasts: ForecastSet, rows: np.ndarray | None, origin_xy_m: np.ndarray, step_s: float, quantum_m: float) -> bytes:
    """Quantize and pre-transform the targets `rows` (all when None) of `forecasts`.

    `step_s` and `quantum_m` must be the values the decoder will read (float32-rounded), so the
    reconstruction bound holds exactly. Raises ValueError for values that cannot be represented
    (non-finite, id outside uint32, offsets beyond int16 quanta, states 21 km from the sender).
    """
    f = forecasts
    take = (lambda a: a) if rows is None else (lambda a: a[rows])
    ids, classes, mean_m, var_m2 = take(f.target_id), take(f.target_class), take(f.mean_xy_m), take(f.var_xy_m2)
    n, h = mean_m.shape[0], mean_m.shape[1]
    if n == 0:
        return b""
    if h > MAX_STEPS:
        raise ValueError(f"at most {MAX_STEPS} forecast steps per packet, got {h}")
    if ids.min() < 0 or ids.max() > 0xFFFFFFFF:
        raise ValueError("target ids must fit in uint32")
    scalars = np.empty((n, 8))
    np.subtract(take(f.state_xy_m), origin_xy_m, out=scalars[:, 0:2])
    scalars[:, 2:4] = take(f.velocity_mps)
    scalars[:, 4] = take(f.yaw_rad)
    scalars[:, 5:8] = take(f.size_m)
    scalars *= _SCALAR_SCALE
    np.rint(scalars, out=scalars)
    if not np.isfinite(scalars.sum()):
        raise ValueError("target states must be finite")
    # A state clamped here (over 21 km from the sender) fails the offset check below.
    np.maximum(scalars, _SCALAR_LOW, out=scalars)
    np.minimum(scalars, _SCALAR_HIGH, out=scalars)
    codes = scalars.astype(np.int64)

    # Offsets from the state exactly as the decoder rebuilds it: its rounding adds no error.
    state_m = codes[:, 0:2] * STATE_QUANTUM_M
    state_m += origin_xy_m
    first_m, _ = _time_transforms(h)
    offset_m = mean_m.transpose(0, 2, 1) - state_m[:, :, None]  # (n, 2, h): x series, then y series
    _, half_t2, t_dot_half_t2 = _curve_basis(h, step_s)
    # Least squares of (offset - v t) on t^2 / 2, in acceleration codes; minimum/maximum clamp
    # faster than clip on small arrays (NaN stays NaN and fails the residual check).
    acceleration_code = offset_m @ half_t2
    acceleration_code -= codes[:, 2:4] * (VELOCITY_QUANTUM_MPS * t_dot_half_t2)
    acceleration_code *= 1.0 / (float(half_t2 @ half_t2) * ACCELERATION_QUANTUM_MPS2)
    np.rint(acceleration_code, out=acceleration_code)
    np.minimum(acceleration_code, _ACCELERATION_CODE_MAX, out=acceleration_code)
    np.maximum(acceleration_code, -_ACCELERATION_CODE_MAX, out=acceleration_code)
    residual = offset_m - _kinematic_offsets_m(codes[:, 2:4], acceleration_code, h, step_s)
    residual *= 1.0 / quantum_m
    np.rint(residual, out=residual)
    if not np.abs(residual).max() <= _INT16_MAX:  # NaN fails too
        raise ValueError(
            f"forecast positions must be finite, within {_INT16_MAX * quantum_m:.1f} m of their kinematic curve "
            "(raise position_quantum_m) and states within 21 km of the sender"
        )
    log_code = np.log(np.maximum(var_m2, VARIANCE_MIN_M2))
    log_code -= _LOG_VARIANCE_MIN
    log_code *= 1.0 / VARIANCE_LOG_STEP
    np.rint(log_code, out=log_code)
    if not log_code.max() <= np.inf:  # only NaN fails: +inf variances clamp like any other huge one
        raise ValueError("forecast variances must not be NaN")
    np.minimum(log_code, VARIANCE_CODE_MAX, out=log_code)
    first = log_code.reshape(n, 2 * h) @ first_m  # (n, [x first differences (h), y - x (h)])
    # Every signed value in one int32 buffer, zigzagged at once: state (2n), velocity (2n),
    # yaw (n), acceleration (2n), residuals (2nh), variance code differences (2nh).
    m16 = n * (5 + 2 * h)
    signed = np.empty(2 * n + m16 + 2 * n * h, dtype=np.int32)
    signed[: 2 * n] = codes[:, 0:2].ravel()
    signed[2 * n : 4 * n] = codes[:, 2:4].ravel()
    signed[4 * n : 5 * n] = ((codes[:, 4] + 32768) & 0xFFFF) - 32768  # the angle mod 2 pi, as int16
    signed[5 * n : 7 * n] = acceleration_code.ravel()
    signed[7 * n : 2 * n + m16] = residual.ravel()
    signed[2 * n + m16 :].reshape(2, n, h)[:] = first.reshape(n, 2, h).transpose(1, 0, 2)  # field-major: x, then y
    zigzag = ((signed << 1) ^ (signed >> 31)).view(np.uint8).reshape(-1, 4)

    out = np.empty(planes_size(n, h), dtype=np.uint8)
    wide = out[: 12 * n].reshape(4, 3 * n)
    wide[:, :n] = ids.astype("<u4").view(np.uint8).reshape(n, 4).T
    wide[:, n:] = zigzag[: 2 * n].T
    mid_end = 12 * n + 2 * m16
    for plane in range(2):  # 1-d strided copies: much faster than a transposed uint8 copy
        out[12 * n + plane * m16 : 12 * n + (plane + 1) * m16] = zigzag[2 * n : 2 * n + m16, plane]
    out[mid_end : mid_end + n] = classes  # ObjectClass values (< 256); the decoder rejects unknown ones
    out[mid_end + n : mid_end + 4 * n] = codes[:, 5:8].ravel()
    out[mid_end + 4 * n :] = zigzag[2 * n + m16 :, 0]  # |difference| <= 121: the zigzag fits a byte
    return out.tobytes()


def unpack(raw: bytes, n: int, h: int, origin_xy_m: np.ndarray, step_s: float, quantum_m: float, prediction_time_ns: int) -> ForecastSet:
    """Inverse of `pack`; raises PlaneError (reason inconsistent_lengths or out_of_range)."""
    if len(raw) != planes_size(n, h):
        raise PlaneError("inconsistent_lengths", f"target planes hold {len(raw)} bytes, {n} targets x {h} steps need {planes_size(n, h)}")
    if n == 0:
        return ForecastSet.empty(prediction_time_ns, step_s, h)
    if h > MAX_STEPS:
        raise PlaneError("out_of_range", f"{h} forecast steps, at most {MAX_STEPS}")
    data = np.frombuffer(raw, dtype=np.uint8)
    m16 = n * (5 + 2 * h)
    mid_end = 12 * n + 2 * m16
    wide = data[: 12 * n].reshape(4, 3 * n)
    ids = np.empty((n, 4), dtype=np.uint8)
    ids[:] = wide[:, :n].T
    target_id = ids.view("<u4").reshape(n).astype(np.int64)
    zigzag = np.zeros((2 * n + m16 + 2 * n * h, 4), dtype=np.uint8)  # the encoder's int32 buffer
    for plane in range(4):
        zigzag[: 2 * n, plane] = wide[plane, n:]
    for plane in range(2):
        zigzag[2 * n : 2 * n + m16, plane] = data[12 * n + plane * m16 : 12 * n + (plane + 1) * m16]
    zigzag[2 * n + m16 :, 0] = data[mid_end + 4 * n :]
    codes_u = zigzag.view("<u4").reshape(-1)
    values = ((codes_u >> 1) ^ -(codes_u & 1)).view(np.int32)  # un-zigzag in uint32 arithmetic
    classes = data[mid_end : mid_end + n]
    size_code = data[mid_end + n : mid_end + 4 * n]
    if classes.max() >= _N_CLASSES or size_code.min() == 0:
        raise PlaneError("out_of_range", f"unknown object class {int(classes.max())} or zero box size")
    state_m = values[: 2 * n].reshape(n, 2) * STATE_QUANTUM_M
    state_m += origin_xy_m
    if not np.abs(state_m).max() <= MAX_ABS_POSITION_M:
        raise PlaneError("out_of_range", f"a target position is beyond {MAX_ABS_POSITION_M:.0e} m")
    velocity_code = values[2 * n : 4 * n].reshape(n, 2)
    yaw_rad = values[4 * n : 5 * n] * (_TWO_PI / YAW_CODES)

    _, accumulate = _time_transforms(h)
    acceleration_code = values[5 * n : 7 * n].reshape(n, 2)
    offset_m = values[7 * n : 2 * n + m16].reshape(n, 2, h) * quantum_m
    offset_m += _kinematic_offsets_m(velocity_code, acceleration_code, h, step_s)
    offset_m += state_m[:, :, None]
    if not np.abs(offset_m).max() <= MAX_ABS_POSITION_M:  # a huge acceleration code
        raise PlaneError("out_of_range", f"a forecast position is beyond {MAX_ABS_POSITION_M:.0e} m")
    mean_m = offset_m.transpose(0, 2, 1)

    signed = values[2 * n + m16 :].reshape(2, n, h).transpose(1, 0, 2)
    codes = signed.reshape(n, 2 * h) @ accumulate  # interleaved (h, 2) codes
    if codes.min() < 0 or codes.max() > VARIANCE_CODE_MAX:
        raise PlaneError("out_of_range", "variance code outside 1e-4 .. 9.6e5 m^2")
    codes *= VARIANCE_LOG_STEP
    codes += _LOG_VARIANCE_MIN
    return ForecastSet(
        prediction_time_ns=prediction_time_ns,
        step_s=step_s,
        target_id=target_id,
        target_class=classes.astype(np.int64),
        size_m=size_code.reshape(n, 3) * SIZE_QUANTUM_M,
        state_xy_m=state_m,
        velocity_mps=velocity_code * VELOCITY_QUANTUM_MPS,
        yaw_rad=yaw_rad,
        mean_xy_m=np.ascontiguousarray(mean_m),
        var_xy_m2=np.exp(codes).reshape(n, h, 2),
    )
