"""Compiled linear algebra of the GP fusers (fusion/gp_linalg.py) against numpy."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle_agent.collaboration.fusion import gp_linalg


def _pooled_times(rng: np.random.Generator, senders: int, jitter: bool = True) -> np.ndarray:
    """Sample times as the layer pools them: one uniform block per sender (phase offsets), plus a
    few isolated times."""
    blocks = []
    for _ in range(senders):
        dt = float(rng.choice([0.05, 0.1, 0.2]))
        blocks.append(np.arange(1, int(rng.integers(2, 40))) * dt + (rng.uniform(-dt, 0) if jitter else 0.0))
    if rng.random() < 0.3:
        blocks.append(rng.uniform(0, 3, 5))
    return np.concatenate(blocks)


def _runs(t: np.ndarray) -> tuple[np.ndarray, int]:
    starts = np.zeros(t.size + 1, dtype=np.int64)
    return starts, gp_linalg.find_runs(t, t.size, starts)


def test_find_runs_splits_uniform_blocks() -> None:
    t = np.concatenate([np.arange(5) * 0.1, np.arange(3) * 0.2 + 1.0, [5.0], np.arange(4) * 0.05 + 7.0])
    starts, runs = _runs(t)
    assert starts[: runs + 1].tolist() == [0, 5, 8, 9, 13]


@pytest.mark.parametrize("seed", range(20))
def test_se_row_matches_direct_exponentials(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = _pooled_times(rng, int(rng.integers(1, 7)))
    starts, runs = _runs(t)
    out = np.empty(t.size)
    for length in (0.05, 0.2, 1.0, 20.0):
        for tp in (t[0], t[t.size // 2], 1.234, -0.5, 5.0):
            gp_linalg.se_row(t, starts, runs, tp, 1.0 / length**2, out)
            ref = np.exp(-0.5 * (t - tp) ** 2 / length**2)
            np.testing.assert_allclose(out, ref, rtol=0, atol=2e-14)  # absolute, against the unit diagonal
            big = ref > 1e-10
            np.testing.assert_allclose(out[big], ref[big], rtol=2e-13)


@pytest.mark.parametrize("length", [0.05, 0.15, 0.5, 2.0, 20.0])
def test_pivoted_cholesky_residual_bound(length: float) -> None:
    rng = np.random.default_rng(3)
    t = _pooled_times(rng, 4)
    n = t.size
    starts, runs = _runs(t)
    g, resid = np.zeros((n, n)), np.zeros(n)
    r = gp_linalg.pivoted_cholesky(t, n, starts, runs, 1.0 / length**2, 1e-12, n, g, resid)
    k = np.exp(-0.5 * (t[:, None] - t[None, :]) ** 2 / length**2)
    approx = g[:r].T @ g[:r]
    assert np.abs(k - approx).max() <= max(resid.max(), 1e-12) + 1e-13
    np.testing.assert_allclose(np.diag(k - approx), resid, atol=1e-13)
    assert r <= n
    if length >= 2.0:
        assert r < n // 3  # the SE kernel's spectrum decays fast at long lengths


def test_pivoted_cholesky_stops_at_rmax() -> None:
    t = np.linspace(0, 2, 40)
    starts, runs = _runs(t)
    g, resid = np.zeros((40, 40)), np.zeros(40)
    assert gp_linalg.pivoted_cholesky(t, 40, starts, runs, 1.0 / 0.05**2, 1e-12, 7, g, resid) == 7
    assert gp_linalg.largest_residual(resid, 40) > 1e-12


@pytest.mark.parametrize("k", [1, 2, 3, 8, 30])
def test_tridiagonalize_preserves_spectrum_and_forms(k: int) -> None:
    rng = np.random.default_rng(k)
    x = rng.normal(size=(k, k))
    a0 = x @ x.T
    vecs0 = rng.normal(size=(3, k))
    a, vecs = a0.copy(), vecs0.copy()
    diag, off, v, p = np.zeros(k), np.zeros(k), np.zeros(k), np.zeros(k)
    gp_linalg.tridiagonalize(a, k, vecs, 3, diag, off, v, p)
    t = np.diag(diag) + np.diag(off[: k - 1], 1) + np.diag(off[: k - 1], -1)
    np.testing.assert_allclose(np.linalg.eigvalsh(t), np.linalg.eigvalsh(a0), rtol=1e-10, atol=1e-10)
    for s in (1e-6, 0.3, 50.0):
        # x^T (I + s A)^-1 y is invariant under the orthogonal reduction
        ref = vecs0 @ np.linalg.solve(np.eye(k) + s * a0, vecs0.T)
        got = vecs[:, :k] @ np.linalg.solve(np.eye(k) + s * t, vecs[:, :k].T)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12)


def _random_tridiagonal(seed: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    diag = rng.uniform(0.1, 3.0, k)
    off = rng.uniform(-0.04, 0.04, k)  # diagonally dominant: T positive definite
    t = np.diag(diag) + np.diag(off[: k - 1], 1) + np.diag(off[: k - 1], -1)
    return diag, off, t


@pytest.mark.parametrize("s", [0.0, 1e-6, 0.7, 1e3])
def test_tridiagonal_forms_against_numpy(s: float) -> None:
    k = 12
    diag, off, t = _random_tridiagonal(5, k)
    rhs = np.random.default_rng(6).normal(size=(3, k))
    gram, x, pivots, lower = np.zeros((3, 3)), np.zeros((3, k)), np.zeros(k), np.zeros(k)
    rows = np.array([2, 0, 1])
    logdet = gp_linalg.tridiagonal_forms(diag, off, k, s, rhs, rows, 3, gram, x, pivots, lower)
    m = np.eye(k) + s * t
    assert logdet == pytest.approx(np.linalg.slogdet(m)[1], rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(gram, rhs[rows] @ np.linalg.solve(m, rhs[rows].T), rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("indefinite", [False, True])
def test_tridiagonal_quad_lanes_is_tridiagonal_forms_per_lane(indefinite: bool) -> None:
    """Every lane gives exactly (bit for bit) what the one-value routine gives: over s from 0 to
    values whose determinants leave the double range, and where a pivot turns non-positive."""
    k = 40
    diag, off, _ = _random_tridiagonal(7, k)
    if indefinite:
        diag[5] = -0.5  # I + s T loses definiteness for s >= ~2 (the pivot at 5 turns negative)
    z = np.random.default_rng(8).normal(size=k)
    s_values = np.concatenate([[0.0, 1e-6, 0.3, 1.0, 2.5], np.geomspace(1e1, 1e9, 11)])
    lanes = np.zeros((7, gp_linalg.N_LANES))
    lanes[gp_linalg.LANE_S, : s_values.size] = s_values
    gp_linalg.tridiagonal_quad_lanes(diag, off, k, s_values.size, z, lanes)
    gram, x, pivots, lower = np.zeros((1, 1)), np.zeros((1, k)), np.zeros(k), np.zeros(k)
    for j, s in enumerate(s_values):
        logdet = gp_linalg.tridiagonal_forms(diag, off, k, s, z[None], np.array([0]), 1, gram, x, pivots, lower)
        if logdet == -np.inf:
            assert lanes[gp_linalg.LANE_LOGDET, j] == -np.inf and np.isnan(lanes[gp_linalg.LANE_QUAD, j])
            continue
        assert lanes[gp_linalg.LANE_LOGDET, j] == logdet
        assert lanes[gp_linalg.LANE_QUAD, j] == gram[0, 0]
        if not indefinite:
            m = np.eye(k) + s * (np.diag(diag) + np.diag(off[: k - 1], 1) + np.diag(off[: k - 1], -1))
            assert logdet == pytest.approx(np.linalg.slogdet(m)[1], rel=1e-11)
    assert np.isinf(lanes[gp_linalg.LANE_LOGDET, s_values.size - 1]) == indefinite
    if not indefinite:
        assert lanes[gp_linalg.LANE_LOGDET, s_values.size - 1] > 709.0  # det(I + s T) itself would overflow


def test_dot_and_cholesky() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=37), rng.normal(size=37)
    assert gp_linalg.dot(a, b, 37) == pytest.approx(float(a @ b), rel=1e-13)
    x = rng.normal(size=(9, 9))
    m = x @ x.T + np.eye(9)
    c = m.copy()
    assert gp_linalg.cholesky(c, 9)
    np.testing.assert_allclose(np.tril(c), np.linalg.cholesky(m), rtol=1e-12)
    out = np.zeros(9)
    gp_linalg.forward_solve(c, 9, a[:9].copy(), out)
    np.testing.assert_allclose(out, np.linalg.solve(np.linalg.cholesky(m), a[:9]), rtol=1e-11)
    assert not gp_linalg.cholesky(-np.eye(3), 3)
