"""GP late fusion (vehicle_agent/collaboration/fusion.py): closed forms checked by hand, the LML
and its derivatives against numpy and finite differences, fusion semantics per kind, the batched
"gp" against the reference "gp-exact", `fuse_cycle` against the per-category calls, the "gp"
caching policy, padding invariance and edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_agent.collaboration.fusion import (
    FUSER_KINDS,
    LENGTH_BOUNDS_S,
    GPFuser,
    PooledSamples,
    gp_posterior,
    log_marginal_likelihood,
    make_fuser,
    se_kernel,
)

QUERY_S = np.arange(1, 21) * 0.1  # the receiver's 2 s horizon at 10 Hz


def _pool_one(times: np.ndarray, mean: np.ndarray, var: np.ndarray) -> PooledSamples:
    return PooledSamples.from_lists([times], [mean], [var])


def _realistic(n: int, shares: int, seed: int, steps: int = 20) -> dict[str, object]:
    """Smooth constant-turn targets; ego with a drifting bias; shares from senders anchored
    0..3 ticks earlier (times on the receiver's grid), each with its own bias and noise."""
    rng = np.random.default_rng(seed)
    q = np.arange(1, steps + 1) * 0.1
    speed, heading, yaw = rng.uniform(2, 15, n), rng.uniform(-np.pi, np.pi, n), rng.normal(0, 0.2, n)
    start = rng.uniform(-50, 50, (n, 2))

    def pos(i: int, t: np.ndarray) -> np.ndarray:
        ang = heading[i] + yaw[i] * t
        return start[i] + np.stack([speed[i] * t * np.cos(ang), speed[i] * t * np.sin(ang)], axis=-1)

    truth = np.stack([pos(i, q) for i in range(n)])
    ego_var = np.broadcast_to((0.05 + 0.3 * q**2)[None, :, None], (n, steps, 2)).copy()
    ego = truth + rng.normal(0, 0.5, (n, 1, 2)) * q[None, :, None]
    times, means, variances = [], [], []
    for i in range(n):
        t_i, m_i, v_i = [], [], []
        for _ in range(shares):
            horizon = q.copy()
            t = horizon - int(rng.integers(0, 4)) * 0.1
            keep = t > 0
            var = (0.02 + 0.1 * horizon**2)[:, None] * np.ones(2) * rng.uniform(0.5, 2.0)
            obs = pos(i, t) + rng.normal(0, 0.3, 2) * horizon[:, None] + rng.normal(0, 1, (steps, 2)) * np.sqrt(var) * 0.5
            t_i.append(t[keep]), m_i.append(obs[keep]), v_i.append(var[keep])
        times.append(np.concatenate(t_i)), means.append(np.concatenate(m_i)), variances.append(np.concatenate(v_i))
    return {"truth": truth, "ego": ego, "ego_var": ego_var, "pool": PooledSamples.from_lists(times, means, variances)}


# ---------------------------------------------------------------------------------------------
# GP core against closed forms
# ---------------------------------------------------------------------------------------------


def test_se_kernel_values() -> None:
    k = se_kernel(np.array([0.0, 1.0]), np.array([0.0, 2.0]), sf2=4.0, length_s=2.0)
    expected = 4.0 * np.exp(-np.array([[0.0, 4.0], [1.0, 1.0]]) / 8.0)
    np.testing.assert_allclose(k, expected, rtol=1e-15)


def test_gp_posterior_two_observations_by_hand() -> None:
    t, y, noise = np.array([0.0, 1.0]), np.array([1.0, -2.0]), np.array([0.1, 0.4])
    sf2, length = 2.0, 0.5
    tq = np.array([0.25, 1.5])
    # K + Sigma = [[a, b], [b, d]], inverse = [[d, -b], [-b, a]] / (a d - b^2)
    a, d = sf2 + 0.1, sf2 + 0.4
    b = sf2 * math.exp(-1.0 / (2 * length**2))
    det = a * d - b * b
    inv = np.array([[d, -b], [-b, a]]) / det
    kq = sf2 * np.exp(-((tq[:, None] - t[None, :]) ** 2) / (2 * length**2))
    mean_hand = kq @ inv @ y
    var_hand = sf2 - np.einsum("hi,ij,hj->h", kq, inv, kq)
    mean, var = gp_posterior(t, y, noise, tq, sf2=sf2, length_s=length)
    np.testing.assert_allclose(mean, mean_hand, rtol=1e-12)
    np.testing.assert_allclose(var, var_hand, rtol=1e-12)


def test_gp_posterior_batched_shapes_and_mask() -> None:
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0, 2, (3, 2, 6)), axis=-1)
    y, noise = rng.normal(size=(3, 2, 6)), rng.uniform(0.1, 0.5, (3, 2, 6))
    mask = np.ones((3, 2, 6), dtype=bool)
    mask[1, 0, 4:] = False
    mean, var = gp_posterior(t, y, noise, QUERY_S, sf2=np.full((3, 2), 1.5), length_s=0.7, mask=mask)
    assert mean.shape == var.shape == (3, 2, QUERY_S.size)
    alone, alone_var = gp_posterior(t[1, 0, :4], y[1, 0, :4], noise[1, 0, :4], QUERY_S, sf2=1.5, length_s=0.7)
    np.testing.assert_allclose(mean[1, 0], alone, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(var[1, 0], alone_var, rtol=1e-12)


def _lml_direct(t: np.ndarray, y: np.ndarray, noise: np.ndarray, log_l: float, log_sf2: float) -> float:
    k = math.exp(log_sf2) * np.exp(-((t[:, None] - t[None, :]) ** 2) / (2 * math.exp(2 * log_l))) + np.diag(noise)
    sign, logdet = np.linalg.slogdet(k)
    assert sign > 0
    return float(-0.5 * y @ np.linalg.solve(k, y) - 0.5 * logdet - 0.5 * t.size * math.log(2 * math.pi))


@pytest.mark.parametrize("log_l, log_sf2", [(-1.0, 0.0), (0.3, -1.5), (1.5, 2.0)], ids=["short", "medium", "long"])
def test_lml_gradient_and_hessian(log_l: float, log_sf2: float) -> None:
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0, 2, 9))
    y, noise = rng.normal(size=9), rng.uniform(0.05, 0.3, 9)
    lml, grad, hess = log_marginal_likelihood(t, y, noise, log_l, log_sf2)
    assert lml == pytest.approx(_lml_direct(t, y, noise, log_l, log_sf2), rel=1e-12)
    h = 1e-5
    for i, e in enumerate(np.eye(2) * h):
        fd = (_lml_direct(t, y, noise, log_l + e[0], log_sf2 + e[1]) - _lml_direct(t, y, noise, log_l - e[0], log_sf2 - e[1])) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-6, abs=1e-8)
        g_plus = log_marginal_likelihood(t, y, noise, log_l + e[0], log_sf2 + e[1])[1]
        g_minus = log_marginal_likelihood(t, y, noise, log_l - e[0], log_sf2 - e[1])[1]
        np.testing.assert_allclose(hess[i], (g_plus - g_minus) / (2 * h), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(hess, hess.T, rtol=1e-12)


def test_lml_padding_changes_nothing() -> None:
    rng = np.random.default_rng(2)
    t, y, noise = np.sort(rng.uniform(0, 2, 5)), rng.normal(size=5), rng.uniform(0.1, 0.3, 5)
    padded = [np.concatenate([a, [7.0, -3.0]]) for a in (t, y, noise)]
    mask = np.array([True] * 5 + [False] * 2)
    ref = log_marginal_likelihood(t, y, noise, 0.1, 0.2)
    got = log_marginal_likelihood(*padded, 0.1, 0.2, mask=mask)
    for r, g in zip(ref, got):
        np.testing.assert_allclose(g, r, rtol=1e-12, atol=1e-14)


# ---------------------------------------------------------------------------------------------
# Fusion semantics
# ---------------------------------------------------------------------------------------------


def _ego_track(n: int = 1) -> tuple[np.ndarray, np.ndarray]:
    ego = np.stack([np.stack([3.0 * QUERY_S + i, 1.0 - 0.5 * QUERY_S**2], axis=-1) for i in range(n)])
    return ego, np.full(ego.shape, 0.5)


@pytest.mark.parametrize("kind", FUSER_KINDS)
def test_local_fusion_keeps_ego_when_shares_agree(kind: str) -> None:
    ego, ego_var = _ego_track(2)
    # two shares on the query grid (one anchored a tick earlier) that agree exactly with the ego
    times = [np.concatenate([QUERY_S, QUERY_S[:-1]]) for _ in range(2)]
    means = [np.concatenate([ego[i], ego[i, :-1]]) for i in range(2)]
    variances = [np.full((39, 2), 0.2) for _ in range(2)]
    mean, var = make_fuser(kind).fuse_local([0, 1], QUERY_S, ego, ego_var, PooledSamples.from_lists(times, means, variances))
    np.testing.assert_allclose(mean, ego, rtol=0, atol=1e-12)
    assert np.all(var > 0) and np.all(var <= ego_var + 1e-15)


@pytest.mark.parametrize("kind", ["gp", "gp-exact", "ivw"])
def test_local_fusion_pulls_towards_confident_offset_share(kind: str) -> None:
    ego, ego_var = _ego_track()
    ego_var[:] = 1.0
    offset = np.array([2.0, -1.0])
    pooled = _pool_one(QUERY_S, ego[0] + offset, np.full((20, 2), 1e-3))
    mean, var = make_fuser(kind).fuse_local([0], QUERY_S, ego, ego_var, pooled)
    moved = (mean - ego)[0] / offset
    assert np.all(moved > 0.9), moved.min()
    assert np.all(var <= ego_var) and np.all(var > 0)
    assert np.all(var[0] < 0.1 * ego_var[0])


def test_local_variance_is_ego_where_shares_do_not_inform() -> None:
    ego, ego_var = _ego_track()
    # residuals that flip sign from step to step: the LML picks a short length scale
    wiggle = np.array([[0.5, 0.5], [-0.5, -0.5], [0.5, 0.5], [-0.5, -0.5]])
    pooled = _pool_one(QUERY_S[:4], ego[0, :4] + wiggle, np.full((4, 2), 1e-2))
    fuser = GPFuser()
    _, var = fuser.fuse_local([0], QUERY_S, ego, ego_var, pooled)
    assert np.all(np.exp(fuser.last_log_params[..., 0]) < 0.2)
    assert np.all(var <= ego_var)
    assert np.all(var[0, :4] < 0.2 * ego_var[0, :4])
    # far from the four early shares the correction is uninformed, so the ego variance stays
    np.testing.assert_allclose(var[0, -1], ego_var[0, -1], rtol=1e-6)


@pytest.mark.parametrize("kind", ["gp", "gp-exact", "ivw", "none"])
def test_shared_single_share_reproduced(kind: str) -> None:
    share = np.stack([10.0 + 4.0 * QUERY_S, -3.0 + QUERY_S**2], axis=-1)
    mean, var = make_fuser(kind).fuse_shared([0], QUERY_S, _pool_one(QUERY_S, share, np.full((20, 2), 1e-8)))
    np.testing.assert_allclose(mean[0], share, atol=1e-3)
    assert np.all(var > 0) and np.all(np.isfinite(var))


@pytest.mark.parametrize("kind", FUSER_KINDS)
def test_shared_translation_and_scale(kind: str) -> None:
    data = _realistic(3, 3, seed=3)
    pool = data["pool"]
    base_mean, base_var = make_fuser(kind).fuse_shared([0, 1, 2], QUERY_S, pool)
    shifted = PooledSamples(pool.times_s, pool.mean_xy_m + 1000.0, pool.var_xy_m2, pool.mask)
    mean, var = make_fuser(kind).fuse_shared([0, 1, 2], QUERY_S, shifted)
    np.testing.assert_allclose(mean, base_mean + 1000.0, rtol=0, atol=1e-6)  # optimizer tolerance, not drift
    np.testing.assert_allclose(var, base_var, rtol=1e-6)
    scaled = PooledSamples(pool.times_s, pool.mean_xy_m * 10.0, pool.var_xy_m2 * 100.0, pool.mask)
    mean, var = make_fuser(kind).fuse_shared([0, 1, 2], QUERY_S, scaled)
    np.testing.assert_allclose(mean, base_mean * 10.0, rtol=1e-7, atol=1e-6)
    np.testing.assert_allclose(var, base_var * 100.0, rtol=1e-6)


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


# ---------------------------------------------------------------------------------------------
# "gp" against the reference "gp-exact"
# ---------------------------------------------------------------------------------------------


def _raw_lml(pool: PooledSamples, y: np.ndarray, noise: np.ndarray, log_params: np.ndarray) -> np.ndarray:
    """(N, 2) LML of per-node, per-coordinate hyperparameters on the raw (unmerged) samples."""
    t = np.repeat(pool.times_s[:, None, :], 2, axis=1)
    mask = np.repeat(pool.mask[:, None, :], 2, axis=1)
    return log_marginal_likelihood(t, y.transpose(0, 2, 1), noise.transpose(0, 2, 1), log_params[..., 0], log_params[..., 1], mask=mask)[0]


@pytest.mark.parametrize("category", ["local", "shared"])
def test_gp_matches_gp_exact_on_realistic_pools(category: str) -> None:
    data = _realistic(10, 6, seed=4)
    pool, ego, ego_var = data["pool"], data["ego"], data["ego_var"]
    keys = list(range(10))
    fast, exact = GPFuser(), GPFuser(exact=True)
    if category == "local":
        out_fast = fast.fuse_local(keys, QUERY_S, ego, ego_var, pool)
        out_exact = exact.fuse_local(keys, QUERY_S, ego, ego_var, pool)
        ego_at = np.stack([np.stack([np.interp(pool.times_s[i], QUERY_S, ego[i, :, c]) for c in range(2)], -1) for i in range(10)])
        y, noise = pool.mean_xy_m - ego_at, pool.var_xy_m2
    else:
        out_fast = fast.fuse_shared(keys, QUERY_S, pool)
        out_exact = exact.fuse_shared(keys, QUERY_S, pool)
        w = pool.mask[..., None]
        mu = (pool.mean_xy_m * w).sum(1) / w.sum(1)
        std = np.sqrt((((pool.mean_xy_m - mu[:, None]) * w) ** 2).sum(1) / w.sum(1))
        y, noise = (pool.mean_xy_m - mu[:, None]) / std[:, None], pool.var_xy_m2 / std[:, None] ** 2
    max_mean_diff = float(np.abs(out_fast[0] - out_exact[0]).max())
    print(f"{category}: max |gp - gp-exact| fused mean {max_mean_diff:.2e} m")
    assert max_mean_diff < 1e-3
    np.testing.assert_allclose(out_fast[1], out_exact[1], rtol=1e-2)
    lml_fast = _raw_lml(pool, y, noise, fast.last_log_params)
    lml_exact = _raw_lml(pool, y, noise, exact.last_log_params)
    assert np.all(lml_fast >= lml_exact - 1e-5), (lml_fast - lml_exact).min()
    ade = [float(np.linalg.norm(o[0] - data["truth"], axis=-1).mean()) for o in (out_fast, out_exact)]
    assert abs(ade[0] - ade[1]) < 1e-3


def test_gp_warm_cache_tracks_the_optimum() -> None:
    data = _realistic(6, 4, seed=5)
    pool, keys = data["pool"], list(range(6))
    fuser = GPFuser()
    first = fuser.fuse_shared(keys, QUERY_S, pool)
    rng = np.random.default_rng(6)
    nudged = PooledSamples(pool.times_s, pool.mean_xy_m + rng.normal(0, 0.02, pool.mean_xy_m.shape), pool.var_xy_m2, pool.mask)
    warm = fuser.fuse_shared(keys, QUERY_S, nudged)
    cold = GPFuser().fuse_shared(keys, QUERY_S, nudged)
    assert not np.array_equal(first[0], warm[0])
    np.testing.assert_allclose(warm[0], cold[0], atol=1e-4)
    np.testing.assert_allclose(warm[1], cold[1], rtol=1e-3)


@pytest.mark.parametrize("kind", FUSER_KINDS)
def test_node_result_independent_of_batch(kind: str) -> None:
    data = _realistic(3, 6, seed=7)
    pool, ego, ego_var = data["pool"], data["ego"], data["ego_var"]
    real = pool.mask[0]
    small = PooledSamples.from_lists([pool.times_s[0, real][:25]], [pool.mean_xy_m[0, real][:25]], [pool.var_xy_m2[0, real][:25]])
    big = PooledSamples.from_lists(
        [small.times_s[0], pool.times_s[1, pool.mask[1]]],
        [small.mean_xy_m[0], pool.mean_xy_m[1, pool.mask[1]]],
        [small.var_xy_m2[0], pool.var_xy_m2[1, pool.mask[1]]],
    )
    assert big.times_s.shape[1] > small.times_s.shape[1]
    alone_l = make_fuser(kind).fuse_local([0], QUERY_S, ego[:1], ego_var[:1], small)
    both_l = make_fuser(kind).fuse_local([0, 1], QUERY_S, ego[:2], ego_var[:2], big)
    alone_s = make_fuser(kind).fuse_shared([0], QUERY_S, small)
    both_s = make_fuser(kind).fuse_shared([0, 1], QUERY_S, big)
    for alone, both in ((alone_l, both_l), (alone_s, both_s)):
        np.testing.assert_allclose(both[0][0], alone[0][0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(both[1][0], alone[1][0], rtol=1e-9)


# ---------------------------------------------------------------------------------------------
# fuse_cycle and the "gp" caching policy
# ---------------------------------------------------------------------------------------------


def _cycle_inputs(seed: int) -> dict[str, object]:
    """Two Category L nodes and three Category S nodes with realistic pools."""
    local, shared = _realistic(2, 4, seed=seed), _realistic(3, 5, seed=seed + 100)
    return {
        "local_keys": [1, 2],
        "ego": local["ego"],
        "ego_var": local["ego_var"],
        "local_pool": local["pool"],
        "shared_keys": [11, 12, 13],
        "shared_pool": shared["pool"],
    }


def _fuse_cycle(fuser: object, d: dict[str, object]) -> tuple[np.ndarray, ...]:
    return fuser.fuse_cycle(QUERY_S, d["local_keys"], d["ego"], d["ego_var"], d["local_pool"], d["shared_keys"], d["shared_pool"])


@pytest.mark.parametrize("kind", ["ivw", "none", "gp-exact"])
def test_fuse_cycle_equals_separate_calls(kind: str) -> None:
    d = _cycle_inputs(seed=20)
    l_mean, l_var, s_mean, s_var = _fuse_cycle(make_fuser(kind), d)
    fuser = make_fuser(kind)
    sep_l = fuser.fuse_local(d["local_keys"], QUERY_S, d["ego"], d["ego_var"], d["local_pool"])
    sep_s = fuser.fuse_shared(d["shared_keys"], QUERY_S, d["shared_pool"])
    for got, want in zip((l_mean, l_var, s_mean, s_var), (*sep_l, *sep_s)):
        np.testing.assert_array_equal(got, want)


def test_fuse_cycle_gp_agrees_with_separate_fresh_calls() -> None:
    # one batch for both categories: each entry's fit and posterior must not depend on the other category
    d = _cycle_inputs(seed=21)
    fuser = GPFuser()
    l_mean, l_var, s_mean, s_var = _fuse_cycle(fuser, d)
    sep_l = GPFuser().fuse_local(d["local_keys"], QUERY_S, d["ego"], d["ego_var"], d["local_pool"])
    sep_s = GPFuser().fuse_shared(d["shared_keys"], QUERY_S, d["shared_pool"])
    np.testing.assert_allclose(l_mean, sep_l[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(s_mean, sep_s[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(l_var, sep_l[1], rtol=1e-9)
    np.testing.assert_allclose(s_var, sep_s[1], rtol=1e-9)
    assert fuser.last_log_params.shape == (5, 2, 2)
    assert fuser.cached_log_params("local", 1) is not None and fuser.cached_log_params("shared", 1) is None


@pytest.mark.parametrize("kind", FUSER_KINDS)
def test_fuse_cycle_with_both_categories_empty(kind: str) -> None:
    fuser = make_fuser(kind)
    empty = PooledSamples.empty()
    out = fuser.fuse_cycle(QUERY_S, [], np.zeros((0, 20, 2)), np.ones((0, 20, 2)), empty, [], empty)
    assert [a.shape for a in out] == [(0, 20, 2)] * 4


def test_gp_counts_one_cycle_per_call() -> None:
    d = _cycle_inputs(seed=22)
    fuser = GPFuser()
    empty = PooledSamples.empty()
    fuser.fuse_cycle(QUERY_S, [], np.zeros((0, 20, 2)), np.ones((0, 20, 2)), empty, [], empty)
    _fuse_cycle(fuser, d)
    fuser.fuse_shared(d["shared_keys"], QUERY_S, d["shared_pool"])
    fuser.fuse_local(d["local_keys"], QUERY_S, d["ego"], d["ego_var"], d["local_pool"])
    assert fuser.cycles == 4


def test_gp_new_node_is_fitted_and_cached() -> None:
    data = _realistic(4, 4, seed=23)
    fuser, exact = GPFuser(), GPFuser(exact=True)
    mean, _ = fuser.fuse_shared([5, 6, 7, 8], QUERY_S, data["pool"])
    assert fuser.last_counts["cold"] > 0 and fuser.last_counts["warm"] == 0
    for i, key in enumerate([5, 6, 7, 8]):
        np.testing.assert_array_equal(fuser.cached_log_params("shared", key), fuser.last_log_params[i])
    np.testing.assert_allclose(mean, exact.fuse_shared([5, 6, 7, 8], QUERY_S, data["pool"])[0], rtol=0, atol=1e-3)


def test_gp_warm_node_reuses_its_hyperparameters() -> None:
    data = _realistic(4, 4, seed=24)
    keys = [1, 2, 3, 4]
    fuser = GPFuser()
    first = fuser.fuse_shared(keys, QUERY_S, data["pool"])
    fitted = fuser.last_log_params.copy()
    cold = fuser.last_counts["cold"]
    # same data: the cached optimum is already the optimum, no new fit
    again = fuser.fuse_shared(keys, QUERY_S, data["pool"])
    assert fuser.last_counts == {"quiet": fuser.last_counts["quiet"], "warm": cold, "cold": 0}
    np.testing.assert_allclose(fuser.last_log_params, fitted, rtol=0, atol=1e-6)
    np.testing.assert_allclose(again[0], first[0], rtol=0, atol=1e-9)
    # without Newton steps for warm entries the cached hyperparameters are reused as they are
    frozen = GPFuser(warm_max_iter=0)
    frozen.fuse_shared(keys, QUERY_S, data["pool"])
    cached = frozen.last_log_params.copy()
    rng = np.random.default_rng(0)
    pool = data["pool"]
    moved = PooledSamples(pool.times_s, pool.mean_xy_m + rng.normal(0, 0.05, pool.mean_xy_m.shape), pool.var_xy_m2, pool.mask)
    frozen.fuse_shared(keys, QUERY_S, moved)
    signal = cached[..., 1] > math.log(1e-6) + 1e-6
    np.testing.assert_array_equal(frozen.last_log_params[signal], cached[signal])


def test_gp_quiet_entry_is_refitted_when_signal_appears() -> None:
    ego, ego_var = _ego_track()
    agree = _pool_one(QUERY_S, ego[0], np.full((20, 2), 0.05))
    fuser = GPFuser()
    mean, _ = fuser.fuse_local([7], QUERY_S, ego, ego_var, agree)
    assert fuser.last_counts == {"quiet": 2, "warm": 0, "cold": 0}  # zero residuals: no signal, no factorization
    np.testing.assert_allclose(mean, ego, rtol=0, atol=1e-9)
    assert np.all(fuser.cached_log_params("local", 7)[:, 1] <= math.log(1e-6) + 1e-9)
    # a confident share 2 m off: the closed-form test sees signal, the entry is fitted again at once
    offset = _pool_one(QUERY_S, ego[0] + np.array([2.0, -1.0]), np.full((20, 2), 1e-3))
    mean, _ = fuser.fuse_local([7], QUERY_S, ego, ego_var, offset)
    assert fuser.last_counts["cold"] == 2
    assert np.all(fuser.cached_log_params("local", 7)[:, 1] > math.log(1e-6) + 5.0)
    exact = GPFuser(exact=True).fuse_local([7], QUERY_S, ego, ego_var, offset)[0]
    np.testing.assert_allclose(mean, exact, rtol=0, atol=1e-3)
    # and back: shares that agree again turn the entries quiet
    mean, _ = fuser.fuse_local([7], QUERY_S, ego, ego_var, agree)
    np.testing.assert_allclose(mean, ego, rtol=0, atol=1e-6)
    assert np.all(fuser.cached_log_params("local", 7)[:, 1] <= math.log(1e-6) + 1e-9)


def test_gp_alternative_mode_is_probed_on_schedule() -> None:
    data = _realistic(1, 4, seed=25)
    fuser = GPFuser(warm_max_iter=0, probe_period_cycles=3)
    fuser.fuse_shared([9], QUERY_S, data["pool"])  # cycle 1: fitted from the grid
    best = fuser.last_log_params[0].copy()
    assert np.all(best[:, 1] > math.log(1e-6) + 1e-6)
    # plant a poor cached optimum; the true one becomes the alternative modes
    modes = fuser._cache["shared"][9]
    modes[:, 1:] = best[:, None, :]
    modes[:, 0] = best + np.array([-1.0, 1.0])
    fuser.fuse_shared([9], QUERY_S, data["pool"])  # cycle 2: no probe, no Newton step: the poor mode stays
    np.testing.assert_allclose(fuser.last_log_params[0], best + np.array([-1.0, 1.0]), rtol=0, atol=1e-12)
    fuser.fuse_shared([9], QUERY_S, data["pool"])  # cycle 3: probe finds the better mode and switches
    np.testing.assert_allclose(fuser.last_log_params[0], best, rtol=0, atol=1e-4)
    np.testing.assert_allclose(fuser.cached_log_params("shared", 9), best, rtol=0, atol=1e-4)


def _drifting_sequence(n: int, shares: int, cycles: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, PooledSamples]]:
    """Fixed targets and senders whose biases drift slowly from cycle to cycle (fresh noise every
    cycle): per cycle the ego (n, H, 2), its variance and the pool."""
    rng = np.random.default_rng(seed)
    q = QUERY_S
    speed, heading, yaw = rng.uniform(2, 15, n), rng.uniform(-np.pi, np.pi, n), rng.normal(0, 0.2, n)
    start = rng.uniform(-50, 50, (n, 2))

    def pos(i: int, t: np.ndarray) -> np.ndarray:
        ang = heading[i] + yaw[i] * t
        return start[i] + np.stack([speed[i] * t * np.cos(ang), speed[i] * t * np.sin(ang)], axis=-1)

    ego_var = np.broadcast_to((0.05 + 0.3 * q**2)[None, :, None], (n, q.size, 2)).copy()
    ego = np.stack([pos(i, q) for i in range(n)]) + rng.normal(0, 0.5, (n, 1, 2)) * q[None, :, None]
    bias0, drift = rng.normal(0, 0.3, (n, shares, 2)), rng.normal(0, 0.01, (n, shares, 2))
    delay, scale = rng.integers(0, 4, (n, shares)), rng.uniform(0.5, 2.0, (n, shares))
    out = []
    for c in range(cycles):
        times, means, variances = [], [], []
        for i in range(n):
            t_i, m_i, v_i = [], [], []
            for j in range(shares):
                t = q - delay[i, j] * 0.1
                keep = t > 0
                var = (0.02 + 0.1 * q**2)[:, None] * np.ones(2) * scale[i, j]
                obs = pos(i, t) + (bias0[i, j] + c * drift[i, j]) * q[:, None] + rng.normal(0, 1, (q.size, 2)) * np.sqrt(var) * 0.5
                t_i.append(t[keep]), m_i.append(obs[keep]), v_i.append(var[keep])
            times.append(np.concatenate(t_i)), means.append(np.concatenate(m_i)), variances.append(np.concatenate(v_i))
        out.append((ego, ego_var, PooledSamples.from_lists(times, means, variances)))
    return out


def test_gp_tracks_gp_exact_over_a_drifting_sequence() -> None:
    seq = _drifting_sequence(3, 4, cycles=12, seed=26)
    fuser = GPFuser()
    diffs: dict[str, list[float]] = {"local": [], "shared": []}
    for c, (ego, ego_var, pool) in enumerate(seq):
        out = fuser.fuse_cycle(QUERY_S, [0, 1, 2], ego, ego_var, pool, [10, 11, 12], pool)
        if c % 4 == 3:  # the reference is slow: every 4th cycle
            ref = GPFuser(exact=True).fuse_cycle(QUERY_S, [0, 1, 2], ego, ego_var, pool, [10, 11, 12], pool)
            diffs["local"].append(float(np.linalg.norm(out[0] - ref[0], axis=-1).mean()))
            diffs["shared"].append(float(np.linalg.norm(out[2] - ref[2], axis=-1).mean()))
    print({k: f"{np.mean(v):.2e} m" for k, v in diffs.items()})
    assert fuser.last_counts["cold"] == 0  # all entries warm (or quiet) after the first cycle
    for category, d in diffs.items():
        assert np.mean(d) <= 0.005, (category, d)


def test_refit_schedule_holds_warm_hyperparameters_between_refit_cycles() -> None:
    seq = _drifting_sequence(3, 4, cycles=7, seed=31)
    fuser = GPFuser(refit_period_cycles=3, new_from_grid=False)
    keys = [10, 11, 12]
    cached = []
    for ego, ego_var, pool in seq:
        fuser.fuse_cycle(QUERY_S, [], np.zeros((0, QUERY_S.size, 2)), np.ones((0, QUERY_S.size, 2)), PooledSamples.empty(), keys, pool)
        cached.append(np.stack([fuser.cached_log_params("shared", k) for k in keys]))
    warm = cached[0][:, :, 1] > np.log(1e-6) + 1e-3  # entries with signal (not quiet at the sf2 bound)
    assert warm.any()
    # cycles 1, 2 | 3 | 4, 5 | 6 | 7: only the refit cycles 3 and 6 move a warm entry's optimum
    for c in (1, 3, 4, 6):  # 0-based index of the cycle after a hold cycle
        held = cached[c][warm] if c in (1, 4) else None
        if held is not None:
            np.testing.assert_array_equal(held, cached[c - 1][warm])
    assert not np.array_equal(cached[2][warm], cached[1][warm])  # refit at cycle 3: the data drifted
    assert not np.array_equal(cached[5][warm], cached[4][warm])


def test_default_gp_stays_within_parity_of_gp_exact_over_a_drifting_sequence() -> None:
    # make_fuser("gp"): prior starts for new entries, warm hyperparameters refit every 5th cycle.
    # This sequence is harsh (fresh noise at every cycle moves each optimum); on the default
    # scenario the fused ADE of gp and gp-exact differ by <= 0.001 m (closing note of issue 3).
    seq = _drifting_sequence(3, 4, cycles=10, seed=26)
    fuser = make_fuser("gp")
    assert isinstance(fuser, GPFuser) and fuser.refit_period_cycles == 5 and not fuser.new_from_grid
    diffs = []
    for c, (ego, ego_var, pool) in enumerate(seq):
        out = fuser.fuse_cycle(QUERY_S, [0, 1, 2], ego, ego_var, pool, [10, 11, 12], pool)
        if c in (1, 3, 8):  # hold cycles (the reference is slow)
            ref = GPFuser(exact=True).fuse_cycle(QUERY_S, [0, 1, 2], ego, ego_var, pool, [10, 11, 12], pool)
            diffs += [float(np.linalg.norm(out[0] - ref[0], axis=-1).mean()), float(np.linalg.norm(out[2] - ref[2], axis=-1).mean())]
    print(f"max mean |gp - gp-exact| {max(diffs):.2e} m")
    assert max(diffs) <= 0.03 and np.mean(diffs) <= 0.02, diffs


def test_refit_period_must_be_positive() -> None:
    with pytest.raises(ValueError, match="refit_period_cycles"):
        GPFuser(refit_period_cycles=0)


# ---------------------------------------------------------------------------------------------
# Edge cases and validation
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", FUSER_KINDS)
def test_no_nodes(kind: str) -> None:
    fuser = make_fuser(kind)
    empty = PooledSamples.from_lists([], [], [])
    mean, var = fuser.fuse_local([], QUERY_S, np.zeros((0, 20, 2)), np.ones((0, 20, 2)), empty)
    assert mean.shape == var.shape == (0, 20, 2)
    mean, var = fuser.fuse_shared([], QUERY_S, empty)
    assert mean.shape == var.shape == (0, 20, 2)


@pytest.mark.parametrize("kind", FUSER_KINDS)
def test_one_sample_and_shares_outside_the_horizon(kind: str) -> None:
    ego, ego_var = _ego_track(2)
    pooled = PooledSamples.from_lists(
        [np.array([0.7]), np.array([2.5, 3.0, 3.5])],  # node 1: only beyond the 2 s horizon
        [ego[0, 6:7] + 0.5, np.array([[9.0, 1.0], [10.5, 1.0], [12.0, 1.0]])],
        [np.full((1, 2), 0.1), np.full((3, 2), 0.1)],
    )
    fuser = make_fuser(kind)
    for mean, var in (fuser.fuse_local([0, 1], QUERY_S, ego, ego_var, pooled), fuser.fuse_shared([0, 1], QUERY_S, pooled)):
        assert mean.shape == var.shape == (2, 20, 2)
        assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var > 0)
    mean, _ = fuser.fuse_shared([0, 1], QUERY_S, pooled)
    np.testing.assert_allclose(mean[0], np.broadcast_to(ego[0, 6] + 0.5, (20, 2)), atol=1e-6)  # one sample: constant


@pytest.mark.parametrize("kind", FUSER_KINDS)
def test_local_node_without_shares_keeps_ego(kind: str) -> None:
    ego, ego_var = _ego_track(2)
    pooled = PooledSamples.from_lists(
        [QUERY_S[:5], np.zeros(0)], [ego[0, :5] + 1.0, np.zeros((0, 2))], [np.full((5, 2), 0.1), np.zeros((0, 2))]
    )
    mean, var = make_fuser(kind).fuse_local([0, 1], QUERY_S, ego, ego_var, pooled)
    np.testing.assert_array_equal(mean[1], ego[1])
    np.testing.assert_allclose(var[1], ego_var[1], rtol=1e-12)


def test_make_fuser_rejects_unknown_kind() -> None:
    with pytest.raises(ValueError, match="gp-exact"):
        make_fuser("kalman")
    assert [make_fuser(k).name for k in FUSER_KINDS] == list(FUSER_KINDS)


def test_forget_prunes_the_cache() -> None:
    data = _realistic(3, 2, seed=8)
    fuser = GPFuser()
    fuser.fuse_shared([10, 11, 12], QUERY_S, data["pool"])
    fuser.fuse_local([12, 13, 14], QUERY_S, data["ego"], data["ego_var"], data["pool"])
    assert fuser.cached_node_keys() == {10, 11, 12, 13, 14}
    fuser.forget({11, 13, 99})
    assert fuser.cached_node_keys() == {11, 13}
    fuser.forget([])
    assert fuser.cached_node_keys() == frozenset()


def test_deterministic() -> None:
    data = _realistic(4, 3, seed=9)
    a = GPFuser().fuse_shared(list(range(4)), QUERY_S, data["pool"])
    b = GPFuser().fuse_shared(list(range(4)), QUERY_S, data["pool"])
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_length_scale_within_bounds() -> None:
    data = _realistic(4, 3, seed=10)
    fuser = GPFuser()
    fuser.fuse_shared(list(range(4)), QUERY_S, data["pool"])
    lengths = np.exp(fuser.last_log_params[..., 0])
    assert np.all(lengths >= LENGTH_BOUNDS_S[0] * (1 - 1e-12)) and np.all(lengths <= LENGTH_BOUNDS_S[1] * (1 + 1e-12))


@pytest.mark.parametrize(
    "field, kwargs",
    [
        ("times_s", {"times_s": np.zeros(3)}),
        ("mean_xy_m", {"mean_xy_m": np.zeros((1, 3, 3))}),
        ("var_xy_m2", {"var_xy_m2": np.zeros((1, 3, 2))}),
        ("mask", {"mask": np.ones((1, 3))}),
        ("mean_xy_m", {"mean_xy_m": np.full((1, 3, 2), np.nan)}),
    ],
    ids=["times-shape", "mean-shape", "var-nonpositive", "mask-dtype", "mean-nan"],
)
def test_pooled_samples_validation(field: str, kwargs: dict[str, np.ndarray]) -> None:
    base = {
        "times_s": np.zeros((1, 3)),
        "mean_xy_m": np.zeros((1, 3, 2)),
        "var_xy_m2": np.ones((1, 3, 2)),
        "mask": np.ones((1, 3), dtype=bool),
    }
    base.update(kwargs)
    with pytest.raises(ValueError, match=field):
        PooledSamples(**base)


def test_pooled_samples_padding_may_hold_zero_variance() -> None:
    pool = PooledSamples(np.zeros((1, 2)), np.zeros((1, 2, 2)), np.array([[[1.0, 1.0], [0.0, 0.0]]]), np.array([[True, False]]))
    assert pool.n_real.tolist() == [1]


def test_from_lists_pads_and_validates() -> None:
    pool = PooledSamples.from_lists(
        [np.array([0.1]), np.array([0.1, 0.2])], [np.zeros((1, 2)), np.ones((2, 2))], [np.ones((1, 2)), np.ones((2, 2))]
    )
    assert pool.times_s.shape == (2, 2)
    assert pool.mask.tolist() == [[True, False], [True, True]]
    with pytest.raises(ValueError, match=r"means\[0\]"):
        PooledSamples.from_lists([np.array([0.1])], [np.zeros((2, 2))], [np.ones((1, 2))])


def test_fuse_argument_validation() -> None:
    ego, ego_var = _ego_track()
    pooled = _pool_one(QUERY_S, ego[0], np.ones((20, 2)))
    fuser = make_fuser("gp")
    with pytest.raises(ValueError, match="query_times_s"):
        fuser.fuse_local([0], QUERY_S[::-1], ego, ego_var, pooled)
    with pytest.raises(ValueError, match="ego_var_xy_m2"):
        fuser.fuse_local([0], QUERY_S, ego, -ego_var, pooled)
    with pytest.raises(ValueError, match="node_keys"):
        fuser.fuse_shared([0, 1], QUERY_S, pooled)
    empty_node = PooledSamples(np.zeros((1, 1)), np.zeros((1, 1, 2)), np.ones((1, 1, 2)), np.zeros((1, 1), dtype=bool))
    with pytest.raises(ValueError, match="no real sample"):
        fuser.fuse_shared([0], QUERY_S, empty_node)


def _cycle_validation_cases() -> list[tuple[str, dict[str, object]]]:
    ego, ego_var = _ego_track()
    no_sample = PooledSamples(np.zeros((1, 1)), np.zeros((1, 1, 2)), np.ones((1, 1, 2)), np.zeros((1, 1), dtype=bool))
    return [
        ("query_times_s", {"query_times_s": QUERY_S[::-1]}),
        ("local_keys", {"local_keys": [0, 1]}),
        ("local_pooled", {"local_pooled": "pool"}),
        ("ego_mean_xy_m", {"ego_mean_xy_m": ego[:, :5]}),
        ("ego_var_xy_m2", {"ego_var_xy_m2": -ego_var}),
        ("ego_mean_xy_m", {"ego_mean_xy_m": np.full(ego.shape, np.nan)}),
        ("shared_keys", {"shared_keys": []}),
        ("shared_pooled", {"shared_pooled": None}),
        ("shared_pooled", {"shared_keys": [5], "shared_pooled": no_sample}),
    ]


@pytest.mark.parametrize("kind", FUSER_KINDS)
@pytest.mark.parametrize("argument, change", _cycle_validation_cases(), ids=[c[0] + str(i) for i, c in enumerate(_cycle_validation_cases())])
def test_fuse_cycle_argument_validation(kind: str, argument: str, change: dict[str, object]) -> None:
    ego, ego_var = _ego_track()
    pooled = _pool_one(QUERY_S, ego[0], np.ones((20, 2)))
    args = {
        "query_times_s": QUERY_S,
        "local_keys": [0],
        "ego_mean_xy_m": ego,
        "ego_var_xy_m2": ego_var,
        "local_pooled": pooled,
        "shared_keys": [1],
        "shared_pooled": pooled,
    }
    args.update(change)
    with pytest.raises(ValueError, match=argument):
        make_fuser(kind).fuse_cycle(**args)
