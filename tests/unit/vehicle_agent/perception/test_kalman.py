"""The batched CA Kalman bank against filterpy and against hand-derived kinematics."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from vehicle_agent.perception import kalman

ACCEL_STD = 1.3
MEAS_STD = 0.2


def _filterpy_q(dt: float, accel_std: float = ACCEL_STD) -> np.ndarray:
    return Q_discrete_white_noise(dim=3, dt=dt, var=accel_std**2, block_size=2, order_by_dim=False)


def _filterpy_filter(x0: np.ndarray, p0: np.ndarray) -> KalmanFilter:
    kf = KalmanFilter(dim_x=6, dim_z=2)
    kf.x = x0.reshape(6, 1).copy()
    kf.P = p0.copy()
    kf.H = kalman.H_MATRIX.copy()
    kf.R = np.eye(2) * MEAS_STD**2
    return kf


@pytest.mark.parametrize("dt", [0.05, 0.1, 0.25, 1.0, 2.0], ids=["20Hz", "10Hz", "4Hz", "1s", "2s"])
def test_process_noise_equals_filterpy_q(dt: float) -> None:
    q = kalman.process_noise(np.array([dt]), ACCEL_STD)
    assert q.shape == (1, 6, 6)
    np.testing.assert_allclose(q[0], _filterpy_q(dt), rtol=1e-12, atol=1e-15)


def test_process_noise_batches_different_dts() -> None:
    dts = np.array([0.05, 0.1, 0.3])
    q = kalman.process_noise(dts, ACCEL_STD)
    for row, dt in enumerate(dts):
        np.testing.assert_allclose(q[row], _filterpy_q(float(dt)), rtol=1e-12, atol=1e-15)


def test_transition_matrix_applies_constant_acceleration_kinematics() -> None:
    # x = x0 + v t + a t^2 / 2, v = v0 + a t, a constant; per axis.
    dt = 0.5
    state = np.array([1.0, -2.0, 3.0, 4.0, 2.0, -1.0])
    f = kalman.transition_matrices(np.array([dt]))
    assert f.shape == (1, 6, 6)
    expected = np.array(
        [
            1.0 + 3.0 * 0.5 + 0.5 * 2.0 * 0.25,  # 2.75
            -2.0 + 4.0 * 0.5 + 0.5 * -1.0 * 0.25,  # -0.125
            3.0 + 2.0 * 0.5,  # 4.0
            4.0 + -1.0 * 0.5,  # 3.5
            2.0,
            -1.0,
        ]
    )
    np.testing.assert_allclose(f[0] @ state, expected, rtol=0, atol=1e-12)


def test_transition_matrix_at_zero_dt_is_identity() -> None:
    np.testing.assert_array_equal(kalman.transition_matrices(np.array([0.0]))[0], np.eye(6))


def test_bank_matches_filterpy_step_for_step() -> None:
    rng = np.random.default_rng(7)
    n_tracks, n_steps = 4, 25
    x0 = rng.normal(scale=[5, 5, 2, 2, 0.5, 0.5], size=(n_tracks, 6))
    p0 = kalman.initial_covariance(n_tracks, MEAS_STD, 5.0, 2.0)
    filters = [_filterpy_filter(x0[k], p0[k]) for k in range(n_tracks)]
    x, p = x0.copy(), p0.copy()
    for step in range(n_steps):
        # Every track runs at its own rate and the rates change over time.
        dt = rng.uniform(0.02, 0.4, size=n_tracks)
        x, p = kalman.predict(x, p, dt, ACCEL_STD)
        for k, kf in enumerate(filters):
            kf.predict(F=kalman.transition_matrices(dt[k : k + 1])[0], Q=_filterpy_q(float(dt[k])))
            np.testing.assert_allclose(x[k], kf.x.ravel(), rtol=1e-9, atol=1e-9, err_msg=f"predict x, step {step}")
            np.testing.assert_allclose(p[k], kf.P, rtol=1e-9, atol=1e-9, err_msg=f"predict P, step {step}")
        if step % 3 == 2:
            continue  # some predict-only steps in between, as when coasting
        z = x[:, :2] + rng.normal(scale=0.5, size=(n_tracks, 2))
        x, p = kalman.update(x, p, z, MEAS_STD)
        for k, kf in enumerate(filters):
            kf.update(z[k])
            np.testing.assert_allclose(x[k], kf.x.ravel(), rtol=1e-9, atol=1e-9, err_msg=f"update x, step {step}")
            np.testing.assert_allclose(p[k], kf.P, rtol=1e-9, atol=1e-9, err_msg=f"update P, step {step}")


def test_rollout_means_equal_repeated_transition() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(3, 6))
    p = kalman.initial_covariance(3, MEAS_STD, 2.0, 1.0)
    step_s, n_steps = 0.1, 12
    means, variances = kalman.rollout(x, p, step_s, n_steps, ACCEL_STD)
    assert means.shape == (3, n_steps, 2) and variances.shape == (3, n_steps, 2)
    f = kalman.transition_matrices(np.array([step_s]))[0]
    state = x.copy()
    for h in range(n_steps):
        state = state @ f.T
        np.testing.assert_allclose(means[:, h], state[:, :2], rtol=1e-12, atol=1e-12)


def test_rollout_variances_grow_with_horizon() -> None:
    x = np.zeros((2, 6))
    p = kalman.initial_covariance(2, MEAS_STD, 2.0, 1.0)
    _, variances = kalman.rollout(x, p, 0.1, 30, ACCEL_STD)
    assert np.all(np.diff(variances, axis=1) > 0)
    assert np.all(variances[:, 0] > MEAS_STD**2)


def test_rollout_does_not_mutate_its_inputs() -> None:
    x = np.ones((1, 6))
    p = kalman.initial_covariance(1, MEAS_STD, 2.0, 1.0)
    x_copy, p_copy = x.copy(), p.copy()
    kalman.rollout(x, p, 0.1, 5, ACCEL_STD)
    np.testing.assert_array_equal(x, x_copy)
    np.testing.assert_array_equal(p, p_copy)


def test_update_pulls_toward_measurement_and_shrinks_position_variance() -> None:
    x = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    p = kalman.initial_covariance(1, 1.0, 2.0, 1.0)  # position var 1 before the update
    z = np.array([[2.0, -1.0]])
    x_new, p_new = kalman.update(x, p, z, measurement_std_m=1.0)
    # Equal prior and measurement variance, uncorrelated: gain 1/2 on the positions.
    np.testing.assert_allclose(x_new[0, :2], [1.0, -0.5], atol=1e-12)
    np.testing.assert_allclose(np.diag(p_new[0])[:2], [0.5, 0.5], atol=1e-12)
    # Unobserved, uncorrelated components are untouched.
    np.testing.assert_allclose(x_new[0, 2:], x[0, 2:], atol=1e-12)
    np.testing.assert_allclose(p_new[0], p_new[0].T, atol=1e-12)


def test_update_after_predict_moves_estimate_between_prior_and_measurement() -> None:
    rng = np.random.default_rng(11)
    x = rng.normal(size=(5, 6))
    p = kalman.initial_covariance(5, MEAS_STD, 3.0, 1.0)
    x, p = kalman.predict(x, p, np.full(5, 0.1), ACCEL_STD)
    z = x[:, :2] + rng.normal(scale=2.0, size=(5, 2))
    x_new, p_new = kalman.update(x, p, z, MEAS_STD)
    before = np.linalg.norm(z - x[:, :2], axis=1)
    after = np.linalg.norm(z - x_new[:, :2], axis=1)
    assert np.all(after < before)
    assert np.all(p_new[:, [0, 1], [0, 1]] < p[:, [0, 1], [0, 1]])


def test_initial_covariance_diagonal() -> None:
    p = kalman.initial_covariance(2, 0.1, 3.0, 0.5)
    assert p.shape == (2, 6, 6)
    np.testing.assert_allclose(p[1], np.diag([0.01, 0.01, 9.0, 9.0, 0.25, 0.25]))
    p[0, 0, 0] = 99.0  # rows are independent copies
    assert p[1, 0, 0] == pytest.approx(0.01)
