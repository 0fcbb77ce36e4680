"""Target planes: the quantized, pre-transformed struct-of-arrays bytes that go into the zstd frame.

The layout is documented in schemas/v2v_packet.fbs. The arithmetic runs in compiled loops
(vehicle_agent/codec/plane_kernels.py, numba): one pass over the targets each way.

The pre-transform is chosen for smooth trajectories: each forecast is predicted by a kinematic
curve, the sent velocity plus one least-squares acceleration per axis (itself sent, in 2 cm/s^2),
and only the residuals travel, quantized: a constant-acceleration rollout (the Kalman
predictor's) leaves residuals of zero, a learned forecast small ones. Variance log codes become
first differences along time, per axis (a learned predictor's x and y variances differ); targets go in ascending id order, so ids
become small non-negative differences; signed values are zigzagged so small
magnitudes of either sign are small bytes, and multi-byte values are split into byte planes so
the (mostly zero) high bytes form long runs that zstd codes for almost nothing.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from vehicle_agent import compiled
from vehicle_agent.codec import plane_kernels
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.scenario.model import ObjectClass

STATE_QUANTUM_M = 0.01  # current position, relative to the sender pose
# Velocity and acceleration quanta: the curve they define is off by at most 0.01 t + 0.01 t^2 / 2 m
# (0.04 m at 2 s, below the forecast quantum), and any larger difference moves into the residuals.
VELOCITY_QUANTUM_MPS = 0.02
ACCELERATION_QUANTUM_MPS2 = 0.02  # of the kinematic curve; its error only moves the residuals
YAW_CODES = 4096  # heading in units of 2 pi / 4096 (0.09 deg): a 5 m box's corners move <= 4 mm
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


class PlaneError(ValueError):
    """Decoded planes that are inconsistent or out of range; `reason` is a PacketError reason."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def planes_size(n_targets: int, n_steps: int) -> int:
    """Exact decompressed size of the planes of `n_targets` targets over `n_steps` steps."""
    return n_targets * (BYTES_PER_TARGET + BYTES_PER_STEP * n_steps)


MAX_STEPS = 100


@functools.lru_cache(maxsize=8)
def _curve_basis(h: int, step_s: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """basis: (2, h) rows t_k * velocity quantum and t_k^2 / 2 * acceleration quantum, t_k = (k + 1) step,
    so that [velocity code, acceleration code] @ basis is the curve; and the least-squares terms
    t^2 / 2, t . t^2 / 2 and |t^2 / 2|^2."""
    times_s = np.arange(1, h + 1) * step_s
    half_t2 = 0.5 * times_s * times_s
    basis = np.stack([times_s * VELOCITY_QUANTUM_MPS, half_t2 * ACCELERATION_QUANTUM_MPS2])
    return basis, half_t2, float(times_s @ half_t2), float(half_t2 @ half_t2)


def pack(forecasts: ForecastSet, rows: np.ndarray, origin_xy_m: np.ndarray, step_s: float, quantum_m: float) -> bytes:
    """Quantize and pre-transform the targets `rows` (indices, in ascending target id order) of `forecasts`.

    `step_s` and `quantum_m` must be the values the decoder will read (float32-rounded), so the
    reconstruction bound holds exactly. Raises ValueError for values that cannot be represented
    (non-finite, id outside uint32, residuals beyond int16 quanta, states 21 km from the sender)
    and for rows out of id order.
    """
    f = forecasts
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    ids = f.target_id[rows]
    n, h = ids.shape[0], f.n_steps
    if n == 0:
        return b""
    if h > MAX_STEPS:
        raise ValueError(f"at most {MAX_STEPS} forecast steps per packet, got {h}")
    if ids.min() < 0 or ids.max() > 0xFFFFFFFF:
        raise ValueError("target ids must fit in uint32")
    if n > 1 and bool(np.any(ids[1:] < ids[:-1])):
        raise ValueError("targets must come in ascending id order (ids travel as differences)")
    basis, half_t2, t_dot_half_t2, half_t2_sq = _curve_basis(h, step_s)
    out = np.empty(planes_size(n, h), dtype=np.uint8)
    status = plane_kernels.pack_into(
        out, rows, _i64(f.target_id), _i64(f.target_class), _f64(f.state_xy_m), _f64(f.velocity_mps), _f64(f.yaw_rad),
        _f64(f.size_m), _f64(f.mean_xy_m), _f64(f.var_xy_m2), float(origin_xy_m[0]), float(origin_xy_m[1]),
        basis, half_t2, t_dot_half_t2, half_t2_sq, float(quantum_m), _CONSTS,
    )  # fmt: skip
    if status != plane_kernels.OK:
        raise ValueError(_PACK_ERRORS.get(status, f"planes kernel status {status}").format(limit_m=_INT16_MAX * quantum_m))
    return out.tobytes()


_PACK_ERRORS = {
    plane_kernels.NOT_FINITE: "target states must be finite",
    plane_kernels.RESIDUAL_TOO_LARGE: (
        "forecast positions must be finite, within {limit_m:.1f} m of their kinematic curve "
        "(raise position_quantum_m) and states within 21 km of the sender"
    ),
    plane_kernels.VARIANCE_NAN: "forecast variances must not be NaN",
}
_UNPACK_ERRORS = {
    plane_kernels.BAD_CLASS_OR_SIZE: "unknown object class or zero box size",
    plane_kernels.STATE_TOO_FAR: f"a target position is beyond {MAX_ABS_POSITION_M:.0e} m",
    plane_kernels.FORECAST_TOO_FAR: f"a forecast position is beyond {MAX_ABS_POSITION_M:.0e} m",
    plane_kernels.BAD_VARIANCE_CODE: "variance code outside 1e-4 .. 9.6e5 m^2",
    plane_kernels.BAD_YAW_CODE: f"yaw code outside [-{YAW_CODES // 2}, {YAW_CODES // 2})",
    plane_kernels.ID_TOO_LARGE: "target ids beyond uint32",
}
# The kernels' constants, in their order (see plane_kernels.pack_into).
_CONSTS = np.array(
    [STATE_QUANTUM_M, VELOCITY_QUANTUM_MPS, YAW_CODES / (2.0 * math.pi), SIZE_QUANTUM_M, ACCELERATION_QUANTUM_MPS2,
     VARIANCE_MIN_M2, VARIANCE_LOG_STEP, float(VARIANCE_CODE_MAX), MAX_ABS_POSITION_M, float(YAW_CODES)]
)  # fmt: skip


def _f64(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.float64)


def _i64(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.int64)


def unpack(raw: bytes, n: int, h: int, origin_xy_m: np.ndarray, step_s: float, quantum_m: float, prediction_time_ns: int) -> ForecastSet:
    """Inverse of `pack`; raises PlaneError (reason inconsistent_lengths or out_of_range)."""
    if len(raw) != planes_size(n, h):
        raise PlaneError("inconsistent_lengths", f"target planes hold {len(raw)} bytes, {n} targets x {h} steps need {planes_size(n, h)}")
    if n == 0:
        return ForecastSet.empty(prediction_time_ns, step_s, h)
    if h > MAX_STEPS:
        raise PlaneError("out_of_range", f"{h} forecast steps, at most {MAX_STEPS}")
    data = np.frombuffer(raw, dtype=np.uint8)
    target_id = np.empty(n, dtype=np.int64)
    target_class = np.empty(n, dtype=np.int64)
    size_m, state_m, velocity = np.empty((n, 3)), np.empty((n, 2)), np.empty((n, 2))
    yaw_rad = np.empty(n)
    mean_m, var_m2 = np.empty((n, h, 2)), np.empty((n, h, 2))
    status = plane_kernels.unpack_from(
        data, n, h, float(origin_xy_m[0]), float(origin_xy_m[1]), _curve_basis(h, step_s)[0], float(quantum_m), _CONSTS, _N_CLASSES,
        target_id, target_class, size_m, state_m, velocity, yaw_rad, mean_m, var_m2,
    )  # fmt: skip
    if status != plane_kernels.OK:
        raise PlaneError("out_of_range", _UNPACK_ERRORS.get(status, f"planes kernel status {status}"))
    return ForecastSet(
        prediction_time_ns=prediction_time_ns,
        step_s=step_s,
        target_id=target_id,
        target_class=target_class,
        size_m=size_m,
        state_xy_m=state_m,
        velocity_mps=velocity,
        yaw_rad=yaw_rad,
        mean_xy_m=mean_m,
        var_xy_m2=var_m2,
    )


@compiled.warm_up_step("codec")
def warm_up() -> None:
    """Compile (or load from the on-disk cache) the plane kernels now, not on the first packet:
    the first decode runs on a Zenoh callback thread in the middle of a tick."""
    one = ForecastSet(
        prediction_time_ns=0, step_s=0.1, target_id=np.array([1]), target_class=np.array([int(ObjectClass.CAR)]),
        size_m=np.array([[4.5, 1.8, 1.5]]), state_xy_m=np.array([[1.0, 2.0]]), velocity_mps=np.array([[1.0, 0.0]]),
        yaw_rad=np.array([0.0]), mean_xy_m=np.array([[[1.1, 2.0], [1.2, 2.0]]]), var_xy_m2=np.array([[[0.1, 0.1], [0.2, 0.2]]]),
    )  # fmt: skip
    origin = np.zeros(2)
    unpack(pack(one, np.zeros(1, dtype=np.int64), origin, 0.1, 0.08), 1, 2, origin, 0.1, 0.08, 0)
