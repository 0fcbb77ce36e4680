"""The working values of the GP model (fusion/gp_model.py) against references written from its
documentation (tests/unit/vehicle_agent/collaboration/fusion/gp_reference.py)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.unit.vehicle_agent.collaboration.fusion import gp_reference as ref
from vehicle_agent.collaboration.fusion import PooledSamples, gp_model


def _working(pool: PooledSamples, node: int, is_local: bool, query_s: np.ndarray, ego_state=None, ego_mean=None, ego_var=None):
    """(t, y (2, n), v (2, n), scale, merge_const) of `node` as the compiled kernel builds them
    (Category L: ego_var defaults to 1 m^2 everywhere, which leaves the residuals in metres)."""
    m = pool.times_s.shape[1]
    h = query_s.size
    if is_local:
        nodes = np.concatenate([[0.0], query_s])
        values = np.concatenate([ego_state[:, None, :], ego_mean], axis=1)
        ego_var = np.ones((ego_mean.shape[0], h, 2)) if ego_var is None else ego_var
    else:
        nodes, values, ego_var = query_s.copy(), np.zeros((0, h, 2)), np.zeros((0, h, 2))
    t, y, v = np.empty(m), np.empty((2, m)), np.empty((2, m))
    scale, merge_const = np.empty((2, 2)), np.empty(2)
    n = gp_model.working_values(
        node,
        pool.times_s,
        pool.mean_xy_m,
        pool.var_xy_m2,
        pool.mask,
        is_local,
        nodes,
        np.ascontiguousarray(values),
        np.ascontiguousarray(ego_var),
        t,
        y,
        v,
        scale,
        merge_const,
        np.empty(m, dtype=np.int64),
        np.empty(2 * m, dtype=np.int64),
    )
    return t[:n], y[:, :n], v[:, :n], scale, merge_const


def _sorted(t, y, v):
    order = np.argsort(t, kind="stable")
    return t[order], y[:, order], v[:, order]


@pytest.mark.parametrize("seed", range(6))
def test_shared_values_are_the_normalized_pool(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = ref.random_pool(rng, senders=int(rng.integers(1, 6)))
    pool = PooledSamples.from_lists([p.times_s], [p.mean_xy_m], [p.var_xy_m2])
    t, y, v, scale, const = _working(pool, 0, False, ref.QUERY_S)
    rt, ry, rv, mu, std = ref.shared_working_values(p.times_s, p.mean_xy_m, p.var_xy_m2)
    t_s, y_s, v_s = _sorted(t, y, v)
    rt_s, ry_s, rv_s = _sorted(rt, ry, rv)
    np.testing.assert_allclose(t_s, rt_s)
    np.testing.assert_allclose(y_s, ry_s, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(v_s, rv_s, rtol=1e-12)
    np.testing.assert_allclose(scale[:, 0], mu)
    np.testing.assert_allclose(scale[:, 1], std)
    assert np.all(const == 0.0)  # jittered senders: nothing coincides


def test_local_residuals_use_the_ego_at_each_samples_own_time() -> None:
    """Residuals against the ego trajectory through its state at t = 0 and its forecast, never a
    clamped end value; samples outside [0, t_H] are dropped (here: a 3 s share)."""
    rng = np.random.default_rng(1)
    q = ref.QUERY_S
    ego_state = np.array([[1.0, -2.0]])
    ego_mean = (ego_state[:, None, :] + np.stack([8 * q + 0.7 * q**2, -3 * q + np.sin(q)], -1)[None]).copy()
    ts = np.concatenate([[0.0], np.arange(1, 31) * 0.1 - 0.043])
    share = rng.normal(size=(ts.size, 2))
    pool = PooledSamples.from_lists([ts], [share], [np.full((ts.size, 2), 0.3)])
    ego_var = np.stack([0.01 + 0.5 * q**2, 0.2 + 0 * q], -1)
    t, y, v, scale, const = _working(pool, 0, True, q, ego_state, ego_mean, ego_var[None])
    rt, ry, rv, jacobian = ref.local_working_values(q, ego_state[0], ego_mean[0], ego_var, ts, share, np.full((ts.size, 2), 0.3))
    assert t.max() <= q[-1] and rt.size == t.size == int(np.sum(ts <= 2.0))
    np.testing.assert_allclose(t, rt)
    np.testing.assert_allclose(y, ry, atol=1e-12)
    np.testing.assert_allclose(v, rv)
    np.testing.assert_allclose(const, jacobian, atol=1e-12)  # nothing coincides: the constant is the scaling's
    assert np.all(scale == [[0.0, 1.0], [0.0, 1.0]])
    # the share's sample at t = 0 is compared with the ego's state, not with its first forecast,
    # in units of the ego's std there (its first forecast's, held before q_1)
    np.testing.assert_allclose(y[:, 0], (share[0] - ego_state[0]) / np.sqrt(ego_var[0]), atol=1e-12)


def test_local_residuals_are_zero_for_a_quadratic_share_of_the_ego() -> None:
    """A constant-acceleration ego (the Kalman rollout) is reproduced exactly at any time offset."""
    q = ref.QUERY_S
    state = np.array([[3.0, 4.0]])
    curve = lambda t: state[0] + np.stack([12 * t - 0.9 * t**2, 2 * t + 1.5 * t**2], -1)
    ego_mean = curve(q)[None]
    ts = np.arange(1, 21) * 0.1 - 0.0731
    pool = PooledSamples.from_lists([ts[ts >= 0]], [curve(ts[ts >= 0])], [np.full((int((ts >= 0).sum()), 2), 0.1)])
    _, y, _, _, _ = _working(pool, 0, True, q, state, ego_mean)
    assert np.abs(y).max() < 1e-12


def test_coincident_samples_merge_exactly() -> None:
    """Shares on the receiver's grid (lockstep) coincide: merged by inverse variance, with the LML
    constant that makes the merged problem's LML that of the unmerged samples."""
    rng = np.random.default_rng(4)
    q = ref.QUERY_S
    times = np.concatenate([q, q + 3e-8, q[:10]])  # three senders, one ~3e-8 s off the grid
    mean = rng.normal(size=(times.size, 2))
    var = rng.uniform(0.01, 0.5, (times.size, 2))
    pool = PooledSamples.from_lists([times], [mean], [var])
    t, y, v, _, const = _working(pool, 0, False, q)
    assert t.size == 20
    rt, ry, rv, _, _ = ref.shared_working_values(times, mean, var)
    for c in range(2):
        mt, my, mv = ref.merge_coincident(rt, ry[c], rv[c])
        np.testing.assert_allclose(t, mt, atol=1e-12)
        np.testing.assert_allclose(y[c], my, rtol=1e-12)
        np.testing.assert_allclose(v[c], mv, rtol=1e-12)
        for log_l, log_sf2 in ((-1.0, 0.5), (0.7, -2.0), (2.5, 3.0)):
            # the merge changes the LML by a constant independent of the hyperparameters (exactly
            # for equal times; 3e-8 s apart, by far less than the search's 1e-3 nats)
            full = ref.lml(rt, ry[c], rv[c], log_l, log_sf2)
            merged = ref.lml(t, y[c], v[c], log_l, log_sf2) + const[c]
            assert merged == pytest.approx(full, abs=1e-5)


def test_equal_times_merge_without_changing_the_lml() -> None:
    rng = np.random.default_rng(5)
    q = ref.QUERY_S
    times = np.concatenate([q, q, q[:7]])
    mean, var = rng.normal(size=(times.size, 2)), rng.uniform(0.01, 0.5, (times.size, 2))
    t, y, v, _, const = _working(PooledSamples.from_lists([times], [mean], [var]), 0, False, q)
    rt, ry, rv, _, _ = ref.shared_working_values(times, mean, var)
    for c in range(2):
        for log_l, log_sf2 in ((-2.5, 0.5), (0.7, -2.0), (2.5, 3.0)):
            assert ref.lml(t, y[c], v[c], log_l, log_sf2) + const[c] == pytest.approx(ref.lml(rt, ry[c], rv[c], log_l, log_sf2), abs=1e-9)


def test_sort_by_time_is_a_stable_merge_of_runs() -> None:
    rng = np.random.default_rng(0)
    keys = np.concatenate([np.sort(rng.uniform(0, 2, 13)) for _ in range(5)] + [np.array([0.5, 0.5, 0.5])])
    order = np.arange(keys.size, dtype=np.int64)
    gp_model.sort_by_time(keys, order, keys.size, np.empty(keys.size, dtype=np.int64))
    np.testing.assert_array_equal(order, np.argsort(keys, kind="stable"))
