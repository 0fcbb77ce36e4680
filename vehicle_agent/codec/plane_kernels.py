"""Compiled (numba) loops of the target planes: `pack_into` and `unpack_from`.

The plane layout and the quantization are those of vehicle_agent/codec/planes.py (documented
in schemas/v2v_packet.fbs); these loops do the same arithmetic in one pass over the targets
instead of a few dozen numpy calls, whose per-call overhead dominated a 50-target packet. Both
ends evaluate the kinematic curve with the same compiled expression, so the residual's rounding
stays the whole reconstruction error. Kernels return a status code instead of raising (the
caller turns it into its error) and are cached on disk (`cache=True`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

OK = 0
# pack
NOT_FINITE = 1
RESIDUAL_TOO_LARGE = 2
VARIANCE_NAN = 3
# unpack
BAD_CLASS_OR_SIZE = 11
STATE_TOO_FAR = 12
FORECAST_TOO_FAR = 13
BAD_VARIANCE_CODE = 14
BAD_YAW_CODE = 15
ID_TOO_LARGE = 16

_INT16_MAX = 32767.0
_INT32_MAX = 2147483647.0


@njit(cache=True, nogil=True)
def _zigzag32(value: int) -> int:
    return ((value << 1) ^ (value >> 63)) & 0xFFFFFFFF


@njit(cache=True, nogil=True)
def _unzigzag(code: int) -> int:
    return (code >> 1) ^ -(code & 1)


@njit(cache=True, nogil=True)
def pack_into(
    out,
    rows,
    ids,
    classes,
    state_xy,
    velocity,
    yaw,
    size,
    mean,
    var,
    origin_x,
    origin_y,
    basis,
    half_t2,
    t_dot_half_t2,
    half_t2_sq,
    quantum_m,
    consts,
):  # pragma: no cover - compiled
    """Fill `out` (uint8, planes_size(n, h)) with the planes of the given targets; returns a status code.

    consts: state quantum, velocity quantum, yaw codes per radian, size quantum, acceleration
    quantum, variance min (m^2), log variance step, max variance code, max abs position (m),
    yaw codes per turn. Packs the targets `rows` of the arrays, in that order; their ids must be
    ascending (the caller checks): they travel as differences.
    """
    n, h = rows.shape[0], mean.shape[1]
    state_q, velocity_q, yaw_per_rad, size_q, accel_q = consts[0], consts[1], consts[2], consts[3], consts[4]
    var_min, var_step, var_code_max = consts[5], consts[6], consts[7]
    yaw_codes = np.int64(consts[9])
    yaw_half = yaw_codes // 2
    log_var_min = math.log(var_min)
    inv_q = 1.0 / quantum_m
    m16 = n * (5 + 2 * h)
    base16 = 12 * n
    base8 = base16 + 2 * m16
    var_base = base8 + 4 * n
    accel_scale = 1.0 / (half_t2_sq * accel_q)
    for i in range(n):
        row = rows[i]
        target = ids[row] - ids[rows[i - 1]] if i > 0 else ids[row]
        for b in range(4):
            out[b * 3 * n + i] = (target >> (8 * b)) & 0xFF
        # Current state: position from the sender (1 cm), velocity (2 cm/s), yaw, size.
        codes = np.empty(2, np.int64)
        vcodes = np.empty(2, np.int64)
        for axis in range(2):
            origin = origin_x if axis == 0 else origin_y
            s = np.rint((state_xy[row, axis] - origin) * (1.0 / state_q))
            v = np.rint(velocity[row, axis] * (1.0 / velocity_q))
            if not (math.isfinite(s) and math.isfinite(v)):
                return NOT_FINITE
            s = min(max(s, -_INT32_MAX), _INT32_MAX)
            v = min(max(v, -_INT16_MAX), _INT16_MAX)
            codes[axis] = np.int64(s)
            vcodes[axis] = np.int64(v)
            z = _zigzag32(codes[axis])
            for b in range(4):
                out[b * 3 * n + n + 2 * i + axis] = (z >> (8 * b)) & 0xFF
            z = _zigzag32(vcodes[axis])
            out[base16 + 2 * i + axis] = z & 0xFF
            out[base16 + m16 + 2 * i + axis] = (z >> 8) & 0xFF
        y = np.rint(yaw[row] * yaw_per_rad)
        if not math.isfinite(y):
            return NOT_FINITE
        y = min(max(y, -1e15), 1e15)
        yaw_code = ((np.int64(y) + yaw_half) % yaw_codes + yaw_codes) % yaw_codes - yaw_half  # the angle mod 2 pi
        z = _zigzag32(yaw_code)
        out[base16 + 2 * n + i] = z & 0xFF
        out[base16 + m16 + 2 * n + i] = (z >> 8) & 0xFF
        out[base8 + i] = classes[row]
        for d in range(3):
            sz = np.rint(size[row, d] * (1.0 / size_q))
            if not math.isfinite(sz):
                return NOT_FINITE
            out[base8 + n + 3 * i + d] = np.int64(min(max(sz, 1.0), 255.0))
        # Forecast: least-squares acceleration of the offsets beyond v t, then quantized residuals.
        for axis in range(2):
            origin = origin_x if axis == 0 else origin_y
            state_m = codes[axis] * state_q + origin
            proj = 0.0
            for k in range(h):
                proj += (mean[row, k, axis] - state_m) * half_t2[k]
            a = np.rint((proj - vcodes[axis] * (velocity_q * t_dot_half_t2)) * accel_scale)
            if not math.isfinite(a):  # a NaN or infinite forecast
                return RESIDUAL_TOO_LARGE
            a = min(max(a, -_INT16_MAX), _INT16_MAX)
            acode = np.int64(a)
            z = _zigzag32(acode)
            out[base16 + 3 * n + 2 * i + axis] = z & 0xFF
            out[base16 + m16 + 3 * n + 2 * i + axis] = (z >> 8) & 0xFF
            for k in range(h):
                curve = vcodes[axis] * basis[0, k] + acode * basis[1, k]
                r = np.rint(((mean[row, k, axis] - state_m) - curve) * inv_q)
                if not abs(r) <= _INT16_MAX:  # NaN fails too
                    return RESIDUAL_TOO_LARGE
                z = _zigzag32(np.int64(r))
                slot = base16 + 5 * n + i * 2 * h + axis * h + k
                out[slot] = z & 0xFF
                out[slot + m16] = (z >> 8) & 0xFF
        # Variances: log codes of x and of y, each as first differences along time (field-major).
        previous_x = 0
        previous_y = 0
        for k in range(h):
            cx = (math.log(max(var[row, k, 0], var_min)) - log_var_min) * (1.0 / var_step)
            cy = (math.log(max(var[row, k, 1], var_min)) - log_var_min) * (1.0 / var_step)
            if math.isnan(cx) or math.isnan(cy):
                return VARIANCE_NAN
            code_x = np.int64(min(np.rint(cx), var_code_max))
            code_y = np.int64(min(np.rint(cy), var_code_max))
            out[var_base + i * h + k] = _zigzag32(code_x - previous_x) & 0xFF
            out[var_base + n * h + i * h + k] = _zigzag32(code_y - previous_y) & 0xFF
            previous_x = code_x
            previous_y = code_y
    return OK


@njit(cache=True, nogil=True)
def unpack_from(
    data,
    n,
    h,
    origin_x,
    origin_y,
    basis,
    quantum_m,
    consts,
    n_classes,
    target_id,
    target_class,
    size_m,
    state_xy,
    velocity,
    yaw,
    mean,
    var,
):  # pragma: no cover - compiled
    """Inverse of `pack_into` into the given output arrays; returns a status code."""
    state_q, velocity_q, yaw_per_rad, size_q = consts[0], consts[1], consts[2], consts[3]
    var_min, var_step, var_code_max, max_abs_m = consts[5], consts[6], consts[7], consts[8]
    yaw_half = np.int64(consts[9]) // 2
    log_var_min = math.log(var_min)
    m16 = n * (5 + 2 * h)
    base16 = 12 * n
    base8 = base16 + 2 * m16
    var_base = base8 + 4 * n
    previous_id = np.int64(0)
    for i in range(n):
        target = np.int64(0)
        for b in range(4):
            target |= np.int64(data[b * 3 * n + i]) << (8 * b)
        previous_id += target  # the first id, then differences
        if previous_id > 0xFFFFFFFF:
            return ID_TOO_LARGE
        target_id[i] = previous_id
        cls = data[base8 + i]
        if cls >= n_classes:
            return BAD_CLASS_OR_SIZE
        target_class[i] = cls
        for d in range(3):
            code = data[base8 + n + 3 * i + d]
            if code == 0:
                return BAD_CLASS_OR_SIZE
            size_m[i, d] = code * size_q
        z = np.int64(data[base16 + 2 * n + i]) | (np.int64(data[base16 + m16 + 2 * n + i]) << 8)
        yaw_code = _unzigzag(z)
        if yaw_code < -yaw_half or yaw_code >= yaw_half:
            return BAD_YAW_CODE
        yaw[i] = yaw_code * (1.0 / yaw_per_rad)
        for axis in range(2):
            origin = origin_x if axis == 0 else origin_y
            z = np.int64(0)
            for b in range(4):
                z |= np.int64(data[b * 3 * n + n + 2 * i + axis]) << (8 * b)
            state_m = _unzigzag(z) * state_q + origin
            if not abs(state_m) <= max_abs_m:
                return STATE_TOO_FAR
            state_xy[i, axis] = state_m
            z = np.int64(data[base16 + 2 * i + axis]) | (np.int64(data[base16 + m16 + 2 * i + axis]) << 8)
            vcode = _unzigzag(z)
            velocity[i, axis] = vcode * velocity_q
            z = np.int64(data[base16 + 3 * n + 2 * i + axis]) | (np.int64(data[base16 + m16 + 3 * n + 2 * i + axis]) << 8)
            acode = _unzigzag(z)
            for k in range(h):
                slot = base16 + 5 * n + i * 2 * h + axis * h + k
                r = _unzigzag(np.int64(data[slot]) | (np.int64(data[slot + m16]) << 8))
                curve = vcode * basis[0, k] + acode * basis[1, k]
                position = (r * quantum_m + curve) + state_m
                if not abs(position) <= max_abs_m:  # a huge acceleration code
                    return FORECAST_TOO_FAR
                mean[i, k, axis] = position
        code_x = np.int64(0)
        code_y = np.int64(0)
        for k in range(h):
            code_x += _unzigzag(np.int64(data[var_base + i * h + k]))
            code_y += _unzigzag(np.int64(data[var_base + n * h + i * h + k]))
            if code_x < 0 or code_x > var_code_max or code_y < 0 or code_y > var_code_max:
                return BAD_VARIANCE_CODE
            var[i, k, 0] = math.exp(code_x * var_step + log_var_min)
            var[i, k, 1] = math.exp(code_y * var_step + log_var_min)
    return OK
