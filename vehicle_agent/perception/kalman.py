"""A bank of 6-state constant-acceleration Kalman filters, one per track, batched with numpy.

State x = [x, y, vx, vy, ax, ay], measurement z = [x, y] (paper section 4.1). The process
noise is filterpy's discrete white-noise model of the jerk; the predict and update equations
are filterpy's, applied to all tracks at once with per-track time steps (tests check the bank
against `filterpy.kalman.KalmanFilter` step for step).
"""

from __future__ import annotations

import numpy as np

from vehicle_agent.typing import NDArrayFloat

STATE_DIM = 6
MEAS_DIM = 2
H_MATRIX = np.hstack([np.eye(2), np.zeros((2, 4))])  # (2, 6): measures x, y


def transition_matrices(dt_s: NDArrayFloat) -> NDArrayFloat:
    """(K, 6, 6) constant-acceleration transition for (K,) time steps."""
    dt = np.asarray(dt_s, dtype=np.float64)
    f = np.broadcast_to(np.eye(STATE_DIM), dt.shape + (STATE_DIM, STATE_DIM)).copy()
    for axis in range(2):
        f[..., axis, 2 + axis] = dt
        f[..., axis, 4 + axis] = 0.5 * dt * dt
        f[..., 2 + axis, 4 + axis] = dt
    return f


def _per_axis(block: NDArrayFloat) -> NDArrayFloat:
    """A (3, 3) per-axis block placed for both axes of the (x, y, vx, vy, ax, ay) state."""
    full = np.zeros((STATE_DIM, STATE_DIM))
    for axis in range(2):
        full[axis::2, axis::2] = block
    return full


# The discrete white-noise acceleration model, Q = var * c * dt^p entry by entry (per axis
# c = [[1/4, 1/2, 1/2], [1/2, 1, 1], [1/2, 1, 1]], p = [[4, 3, 2], [3, 2, 1], [2, 1, 0]]): filterpy's
# Q_discrete_white_noise(dim=3, block_size=2, order_by_dim=False), which the tests compare it with.
# Written out so that an agent does not import filterpy, and scipy.stats with it, for one constant.
_Q_COEFFICIENTS = _per_axis(np.array([[0.25, 0.5, 0.5], [0.5, 1.0, 1.0], [0.5, 1.0, 1.0]]))
_Q_POWERS = _per_axis(np.array([[4, 3, 2], [3, 2, 1], [2, 1, 0]], dtype=np.float64))


def process_noise(dt_s: NDArrayFloat, accel_noise_std_mps2: float) -> NDArrayFloat:
    """(K, 6, 6) process noise for (K,) time steps: every track's dt at once."""
    base = _Q_COEFFICIENTS * accel_noise_std_mps2**2
    dt = np.asarray(dt_s, dtype=np.float64)
    return base[None, :, :] * dt[:, None, None] ** _Q_POWERS[None, :, :]


def predict(x: NDArrayFloat, p: NDArrayFloat, dt_s: NDArrayFloat, accel_noise_std_mps2: float) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Propagate (K, 6) states and (K, 6, 6) covariances by (K,) time steps."""
    f = transition_matrices(dt_s)
    q = process_noise(dt_s, accel_noise_std_mps2)
    x_new = (f @ x[:, :, None])[:, :, 0]
    p_new = f @ p @ np.swapaxes(f, 1, 2) + q
    return x_new, p_new


def update(x: NDArrayFloat, p: NDArrayFloat, z: NDArrayFloat, measurement_std_m: float) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Correct (K, 6) states and (K, 6, 6) covariances with (K, 2) position measurements.

    Uses the Joseph form, as filterpy does, so covariances stay symmetric positive definite.
    """
    r = np.eye(MEAS_DIM) * measurement_std_m**2
    innovation = z - x[:, :2]
    s = p[:, :2, :2] + r  # H P H^T + R, with H selecting the positions
    p_ht = p[:, :, :2]  # P H^T: (K, 6, 2)
    gain = np.linalg.solve(s, np.swapaxes(p_ht, 1, 2))  # S^-1 (P H^T)^T = K^T: (K, 2, 6)
    gain = np.swapaxes(gain, 1, 2)  # (K, 6, 2)
    x_new = x + np.einsum("kij,kj->ki", gain, innovation)
    i_kh = np.eye(STATE_DIM)[None] - gain @ H_MATRIX[None]
    p_new = i_kh @ p @ np.swapaxes(i_kh, 1, 2) + gain @ r[None] @ np.swapaxes(gain, 1, 2)
    return x_new, p_new


def rollout(
    x: NDArrayFloat, p: NDArrayFloat, step_s: float, n_steps: int, accel_noise_std_mps2: float
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Predict-only rollout: (K, H, 2) mean positions and (K, H, 2) position variances.

    Every track shares the step, so the powers F^h and the accumulated noise
    sum_{j<h} F^j Q F^jT are computed once and applied to all tracks:
    mean_h = F^h x and P_h = F^h P F^hT + Qacc_h (only the position diagonal is formed).
    """
    f = transition_matrices(np.array([step_s]))[0]
    q = process_noise(np.array([step_s]), accel_noise_std_mps2)[0]
    powers = np.empty((n_steps, STATE_DIM, STATE_DIM))
    noise = np.empty((n_steps, STATE_DIM, STATE_DIM))
    power, accumulated = np.eye(STATE_DIM), np.zeros((STATE_DIM, STATE_DIM))
    for step in range(n_steps):
        power = f @ power
        accumulated = f @ accumulated @ f.T + q
        powers[step], noise[step] = power, accumulated
    position_rows = powers[:, :2, :]  # (H, 2, 6)
    means = np.einsum("hai,ki->kha", position_rows, x)
    projected = position_rows[None] @ p[:, None]  # (K, H, 2, 6)
    variances = np.sum(projected * position_rows[None], axis=-1) + np.diagonal(noise[:, :2, :2], axis1=1, axis2=2)[None]
    return means, variances


def initial_covariance(n: int, measurement_std_m: float, velocity_std_mps: float, accel_std_mps2: float) -> NDArrayFloat:
    """(n, 6, 6) covariance of freshly initialized tracks (position from the first detection)."""
    diag = np.array([measurement_std_m**2] * 2 + [velocity_std_mps**2] * 2 + [accel_std_mps2**2] * 2)
    return np.broadcast_to(np.diag(diag), (n, STATE_DIM, STATE_DIM)).copy()
