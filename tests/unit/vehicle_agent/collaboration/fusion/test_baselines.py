"""The baseline fusers "ivw" and "none" (fusion/baselines.py), by hand."""

from __future__ import annotations

import numpy as np
import pytest

from tests.unit.vehicle_agent.collaboration.fusion.gp_reference import QUERY_S
from vehicle_agent.collaboration.fusion import PooledSamples, make_fuser


def _ego_track() -> tuple[np.ndarray, np.ndarray]:
    ego = np.stack([QUERY_S * 10.0, np.full(20, 2.0)], axis=-1)[None]
    return ego, np.full((1, 20, 2), 0.5)


def _pool_one(times: np.ndarray, mean: np.ndarray, var: np.ndarray) -> PooledSamples:
    return PooledSamples.from_lists([times], [mean], [var])


def test_ivw_by_hand() -> None:
    ego, ego_var = _ego_track()
    share_times = np.array([0.1, 0.1, 0.52])  # two shares at the first step, one near step 5
    share = np.array([[1.0, 2.0], [3.0, 2.0], [5.0, 5.0]])
    share_var = np.array([[1.0, 1.0], [0.5, 1.0], [0.25, 0.25]])
    pooled = _pool_one(share_times, share, share_var)
    mean, var = make_fuser("ivw").fuse_local([0], QUERY_S, ego, ego_var, pooled)
    w = np.array([1 / 0.5, 1.0, 2.0])  # ego, share 1, share 2 (x) at t = 0.1
    expected_x = (w[0] * ego[0, 0, 0] + w[1] * 1.0 + w[2] * 3.0) / w.sum()
    assert mean[0, 0, 0] == pytest.approx(expected_x, rel=1e-12)
    assert var[0, 0, 0] == pytest.approx(1.0 / w.sum(), rel=1e-12)
    assert mean[0, 4, 1] == pytest.approx((2 * ego[0, 4, 1] + 4 * 5.0) / 6.0, rel=1e-12)
    np.testing.assert_allclose(mean[0, 1:4], ego[0, 1:4])  # no share near steps 2..4
    shared_mean, shared_var = make_fuser("ivw").fuse_shared([0], QUERY_S, pooled)
    assert shared_mean[0, 0, 0] == pytest.approx((1.0 * 1.0 + 2.0 * 3.0) / 3.0, rel=1e-12)
    assert shared_var[0, 0, 0] == pytest.approx(1.0 / 3.0, rel=1e-12)
    np.testing.assert_allclose(shared_mean[0, 4], [5.0, 5.0])
    # steps 2..4 interpolate between the per-time IVW means at 0.1 s and 0.52 s
    frac = (0.3 - 0.1) / (0.52 - 0.1)
    assert shared_mean[0, 2, 0] == pytest.approx(7.0 / 3.0 * (1 - frac) + 5.0 * frac, rel=1e-12)


def test_none_by_hand() -> None:
    times = np.array([0.1, 0.1, 0.3])
    means = np.array([[0.0, 0.0], [2.0, 4.0], [3.0, 3.0]])
    variances = np.array([[1.0, 1.0], [3.0, 1.0], [2.0, 2.0]])
    mean, var = make_fuser("none").fuse_shared([0], QUERY_S, _pool_one(times, means, variances))
    np.testing.assert_allclose(mean[0, 0], [1.0, 2.0])  # plain mean at 0.1 s
    np.testing.assert_allclose(var[0, 0], [2.0, 1.0])
    np.testing.assert_allclose(mean[0, 1], [2.0, 2.5])  # halfway to 0.3 s
    np.testing.assert_allclose(mean[0, 2:], np.broadcast_to([3.0, 3.0], (18, 2)))  # clamped after
    ego, ego_var = _ego_track()
    out = make_fuser("none").fuse_local([0], QUERY_S, ego, ego_var, _pool_one(times, means, variances))
    np.testing.assert_array_equal(out[0], ego)
    np.testing.assert_array_equal(out[1], ego_var)
