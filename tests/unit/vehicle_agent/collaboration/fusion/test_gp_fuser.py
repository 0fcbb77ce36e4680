"""The "gp-exact" and "gp" fusers (fusion/gp_fuser.py): exact on arbitrary sample times (against a
dense numpy GP and an exhaustive search), Category L on the receiver's timeline, the refit policy,
variances, and the protocol's checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.unit.vehicle_agent.collaboration.fusion import gp_reference as ref
from vehicle_agent.collaboration.fusion import (
    FUSER_KINDS,
    GP_REFIT_PERIOD_CYCLES,
    GPFuser,
    LocalNodes,
    PooledSamples,
    SharedNodes,
    make_fuser,
)

Q = ref.QUERY_S


def _pool(times, mean, var) -> PooledSamples:
    return PooledSamples.from_lists([times], [mean], [var])


def _fit_shared(kind: str, p: ref.RandomPool):
    fuser = make_fuser(kind)
    mean, var = fuser.fuse_shared([0], Q, _pool(p.times_s, p.mean_xy_m, p.var_xy_m2))
    return fuser, mean[0], var[0]


# ---------------------------------------------------------------------------------------------
# Exact on arbitrary sample times: the dense reference and the exhaustive search
# ---------------------------------------------------------------------------------------------

POOL_CASES = [
    (seed, senders, kind)
    for seed, (senders, kind) in enumerate([(1, "agree"), (3, "agree"), (3, "bias"), (5, "agree"), (2, "wild"), (8, "bias")])
]


@pytest.mark.parametrize("seed, senders, kind", POOL_CASES)
def test_shared_fusion_is_the_global_optimum_and_its_exact_posterior(seed: int, senders: int, kind: str) -> None:
    rng = np.random.default_rng(100 + seed)
    p = ref.random_pool(rng, senders, kind)
    fuser, mean, var = _fit_shared("gp-exact", p)
    last = fuser.last["shared"]
    t, y, v, mu, std = ref.shared_working_values(p.times_s, p.mean_xy_m, p.var_xy_m2)
    for c in range(2):
        log_l, log_sf2, kernel = last.theta[0, c]
        assert kernel == 0.0  # Category S: SE only
        # abs 1e-5, or 1e-6 relative: at the bounds' corner (shortest l, largest sf2: one coordinate
        # of the 8-sender bias pool, sf2 / noise ~1e9) double precision fixes the LML only to ~1e-6
        # relative; numpy's own dense LML there moves by 6e-3 of 18202 nats with the sample order.
        reference_lml = ref.lml(t, y[c], v[c], log_l, log_sf2)
        assert last.lml[0, c] == pytest.approx(reference_lml, abs=ref.lml_tolerance(reference_lml, 1e-5))
        best = ref.exhaustive_search(t, y[c], v[c], n_grid=60)
        assert last.lml[0, c] >= best[2] - ref.lml_tolerance(best[2], 1e-3), (c, last.theta[0, c], best)
        post_mean, post_var, _ = ref.posterior(t, y[c], v[c], Q, log_l, log_sf2)
        np.testing.assert_allclose(mean[:, c], post_mean * std[c] + mu[c], rtol=0, atol=1e-6 * max(1.0, std[c]))
        # the posterior variance is the prior less a term near it: exact to ~1e-9 of the prior
        sf2 = math.exp(log_sf2)
        np.testing.assert_allclose(var[:, c], np.maximum(post_var, 1e-9 * sf2) * std[c] ** 2, rtol=1e-6, atol=1e-9 * sf2 * std[c] ** 2)


@pytest.mark.parametrize("seed, senders, kind", POOL_CASES[:4])
def test_local_fusion_is_the_global_optimum_over_its_kernels(seed: int, senders: int, kind: str) -> None:
    rng = np.random.default_rng(200 + seed)
    p = ref.random_pool(rng, senders, kind)
    ego_state = p.truth([0.0])[0] + rng.normal(0, 0.2, 2)
    ego_mean = p.truth(Q) + rng.normal(0, 0.4, 2) * Q[:, None]  # a coasting ego drifts
    ego_var = np.stack([0.02 + 0.3 * Q**2, 0.05 + 0.1 * Q], -1)  # growing along the horizon, unlike per axis
    fuser = make_fuser("gp-exact")
    mean, var = fuser.fuse_local([0], Q, ego_mean[None], ego_var[None], _pool(p.times_s, p.mean_xy_m, p.var_xy_m2), ego_state[None])
    last = fuser.last["local"]
    t, y, v, jacobian = ref.local_working_values(Q, ego_state, ego_mean, ego_var, p.times_s, p.mean_xy_m, p.var_xy_m2)
    for c in range(2):
        log_l, log_sf2, kernel = last.theta[0, c]
        trend = kernel == 1.0
        assert trend in ref.LOCAL_KERNELS and ref.LOCAL_LOG_BOUNDS[1][0] - 1e-12 <= log_sf2 <= ref.LOCAL_LOG_BOUNDS[1][1] + 1e-12
        assert last.lml[0, c] == pytest.approx(ref.lml(t, y[c], v[c], log_l, log_sf2, trend) + jacobian[c], abs=1e-5)
        best = max(ref.exhaustive_search(t, y[c], v[c], trend=tr, n_grid=50, bounds=ref.LOCAL_LOG_BOUNDS)[2] for tr in ref.LOCAL_KERNELS)
        assert last.lml[0, c] >= best + jacobian[c] - 1e-3
        post_mean, post_var, prior = ref.posterior(t, y[c], v[c], Q, log_l, log_sf2, trend)
        want_mean, want_var = ref.local_fused(ego_mean[:, c], ego_var[:, c], post_mean, post_var, prior)
        np.testing.assert_allclose(mean[0, :, c], want_mean, atol=1e-6)
        np.testing.assert_allclose(var[0, :, c], want_var, rtol=1e-5, atol=1e-12)


@pytest.mark.parametrize("jitter_ms", [0.0, 7.0, 40.0])
def test_results_do_not_depend_on_whether_samples_coincide(jitter_ms: float) -> None:
    """The same trajectories sampled on the receiver's grid or off it fuse to the same forecast
    (no fast path that is exact only for coincident samples)."""
    rng = np.random.default_rng(7)
    truth = lambda t: np.stack([5 + 9 * t + 0.4 * t**2, -2 + 1.5 * t - 0.3 * t**2], -1)
    times, means, variances = [], [], []
    for delay in (0, 1, 2):
        t = Q - delay * 0.1 + rng.uniform(-jitter_ms, 0) * 1e-3 * (jitter_ms > 0)
        t = t[t >= 0]
        std = rng.uniform(0.05, 0.3, (t.size, 2))
        times.append(t), means.append(truth(t) + std * rng.normal(size=(t.size, 2))), variances.append(std**2)
    pool = PooledSamples.from_lists([np.concatenate(times)], [np.concatenate(means)], [np.concatenate(variances)])
    mean, _ = make_fuser("gp").fuse_shared([0], Q, pool)
    assert np.linalg.norm(mean[0] - truth(Q), axis=1).mean() < 0.12


# ---------------------------------------------------------------------------------------------
# Category L on the receiver's timeline
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["gp", "gp-exact"])
@pytest.mark.parametrize("offset_s", [0.0, -0.013, -0.05, -0.099])
@pytest.mark.parametrize("horizon_s", [2.0, 3.0])
def test_an_agreeing_share_leaves_the_ego_unchanged(kind: str, offset_s: float, horizon_s: float) -> None:
    """A peer that forecasts the ego's own trajectory (any phase offset, a longer horizon, a
    curved path that a cubic does not reproduce exactly) moves the fused forecast by under 1 cm."""
    state = np.array([4.0, -1.0])
    path = lambda t: state + np.stack([11 * t + 0.6 * t**2, 20 * np.sin(0.15 * t)], -1)
    ts = np.arange(1, round(horizon_s * 10) + 1) * 0.1 + offset_s
    ts = ts[ts >= 0]
    pool = _pool(ts, path(ts), np.full((ts.size, 2), 0.02))
    mean, var = make_fuser(kind).fuse_local([0], Q, path(Q)[None], np.full((1, 20, 2), 0.05), pool, state[None])
    assert np.abs(mean[0] - path(Q)).max() < 0.01
    assert np.all(var[0] <= 0.05 + 1e-12)


@pytest.mark.parametrize("offset_s", [0.0, -0.037, -0.1])
@pytest.mark.parametrize("ego_var_name, max_ade_m, max_fde_m", [("constant", 0.13, 1.05), ("growing", 0.05, 0.3)])
def test_a_correction_is_carried_to_the_end_of_the_horizon(offset_s: float, ego_var_name: str, max_ade_m: float, max_fde_m: float) -> None:
    """The ego coasts straight, the truth curves away at 2 m/s^2, one share (a frame old, variance
    0.01 m^2) follows the truth. The correction is modelled in units of the ego's std at each time,
    so past the share's last sample it holds there, and in metres it grows as the ego's std does.
    "constant": the issue's case, the ego's 0.04 m^2 all along (claiming a 20th of its 4 m final
    error; on main ADE 1.435 -> 0.438 m, FDE 4.00 -> 3.74 m). "growing": a variance that grows
    along the horizon as a Kalman rollout's does (0.01 + 0.1 t^2 m^2)."""
    truth = lambda t: np.stack([10.0 * t, t**2], -1)
    ego = np.stack([10.0 * Q, 0.0 * Q], -1)
    ego_var = np.full(20, 0.04) if ego_var_name == "constant" else 0.01 + 0.1 * Q**2
    ts = np.arange(0, 20) * 0.1 + 0.1 + offset_s
    ts = ts[ts >= 0]
    pool = _pool(ts, truth(ts), np.full((ts.size, 2), 0.01))
    fuser = make_fuser("gp-exact")
    mean, _ = fuser.fuse_local([0], Q, ego[None], np.repeat(ego_var[None, :, None], 2, axis=2), pool, np.zeros((1, 2)))
    err = np.linalg.norm(mean[0] - truth(Q), axis=1)
    err_ego = np.linalg.norm(ego - truth(Q), axis=1)
    assert err_ego.mean() == pytest.approx(1.435, abs=1e-3) and err_ego[-1] == pytest.approx(4.0)
    assert err.mean() < max_ade_m and err[-1] < max_fde_m


def test_local_samples_outside_the_ego_horizon_are_dropped() -> None:
    """A share beyond the ego's horizon only: no residual to compare, the ego is kept as it is."""
    ts = np.arange(21, 31) * 0.1
    pool = _pool(ts, np.full((10, 2), 100.0), np.full((10, 2), 0.01))
    ego = np.stack([Q, Q], -1)
    fuser = make_fuser("gp")
    mean, var = fuser.fuse_local([0], Q, ego[None], np.full((1, 20, 2), 0.2), pool, np.zeros((1, 2)))
    np.testing.assert_array_equal(mean[0], ego)
    np.testing.assert_array_equal(var[0], np.full((20, 2), 0.2))
    assert fuser.last["local"].n_samples[0] == 0


def test_local_without_a_state_extrapolates_the_forecast() -> None:
    """Without the ego's state the trajectory before the first query time is its forecast's cubic:
    a share at t = 0.03 s on that cubic agrees."""
    curve = lambda t: np.stack([2 + 7 * t + 0.5 * t**2, 3 * t], -1)
    ts = np.array([0.03, 0.13, 0.23])
    mean, _ = make_fuser("gp-exact").fuse_local(
        [0], Q, curve(Q)[None], np.full((1, 20, 2), 0.1), _pool(ts, curve(ts), np.full((3, 2), 0.01))
    )
    assert np.abs(mean[0] - curve(Q)).max() < 1e-9


def test_local_variance_is_the_egos_where_no_share_informs() -> None:
    rng = np.random.default_rng(3)
    ts = np.arange(1, 6) * 0.1  # shares only over the first half second
    ego = np.stack([10 * Q, 0 * Q], -1)
    pool = _pool(ts, np.stack([10 * ts, 2.0 + 0 * ts], -1) + rng.normal(0, 0.05, (5, 2)), np.full((5, 2), 0.01))
    _, var = make_fuser("gp-exact").fuse_local([0], Q, ego[None], np.full((1, 20, 2), 0.5), pool, np.zeros((1, 2)))
    assert np.all(var[0] <= 0.5 + 1e-12)
    assert var[0, 0, 1] < 0.25  # informed by a confident share


# ---------------------------------------------------------------------------------------------
# "gp": the refit policy
# ---------------------------------------------------------------------------------------------


def _drifting_pools(n_cycles: int, seed: int = 0) -> list[PooledSamples]:
    rng = np.random.default_rng(seed)
    pools = []
    for cycle in range(n_cycles):
        times, means, variances = [], [], []
        for node in range(3):
            p = ref.random_pool(np.random.default_rng([seed, node]), 3)
            drift = 0.03 * cycle * np.array([1.0, -0.5])
            (
                times.append(p.times_s),
                means.append(p.mean_xy_m + drift + rng.normal(0, 0.01, p.mean_xy_m.shape)),
                variances.append(p.var_xy_m2),
            )
        pools.append(PooledSamples.from_lists(times, means, variances))
    return pools


def test_gp_equals_gp_exact_on_every_refit_cycle_and_holds_between() -> None:
    """Each node searches on its own refit cycles (its key's phase) and equals gp-exact there."""
    pools = _drifting_pools(2 * GP_REFIT_PERIOD_CYCLES + 1)
    gp, exact = make_fuser("gp"), make_fuser("gp-exact")
    assert isinstance(gp, GPFuser)
    keys = [10, 11, 12]
    phases = [gp.refit_phase(k) for k in keys]
    held = np.zeros((len(keys), 2, 3))
    for cycle, pool in enumerate(pools, start=1):
        m_gp, v_gp = gp.fuse_shared(keys, Q, pool)
        m_ex, v_ex = exact.fuse_shared(keys, Q, pool)
        searched = gp.last["shared"].searched
        for i, phase in enumerate(phases):
            if cycle == 1 or (cycle + phase) % GP_REFIT_PERIOD_CYCLES == 0:
                assert searched[i]
                np.testing.assert_array_equal(m_gp[i], m_ex[i])
                np.testing.assert_array_equal(v_gp[i], v_ex[i])
                np.testing.assert_array_equal(gp.last["shared"].theta[i], exact.last["shared"].theta[i])
                held[i] = gp.last["shared"].theta[i]
            else:
                assert not searched[i]
                np.testing.assert_array_equal(gp.last["shared"].theta[i], held[i])  # the cached hyperparameters, on the new pool
                assert np.abs(m_gp[i] - m_ex[i]).max() < 0.05
        assert exact.last["shared"].searched.all()


def test_refits_spread_over_the_cycles_and_their_phases_are_stable() -> None:
    fuser = GPFuser()
    keys = list(range(1000, 1400))
    phases = np.array([fuser.refit_phase(k) for k in keys])
    assert phases.tolist() == [GPFuser().refit_phase(k) for k in keys]  # a digest, not hash(): the same in every process
    counts = np.bincount(phases, minlength=GP_REFIT_PERIOD_CYCLES)
    assert counts.size == GP_REFIT_PERIOD_CYCLES
    assert counts.min() > 0.6 * len(keys) / GP_REFIT_PERIOD_CYCLES  # no cycle takes every search


def test_gp_searches_a_new_node_at_once_and_forgets_the_dead() -> None:
    pools = _drifting_pools(3)
    fuser = make_fuser("gp")
    assert isinstance(fuser, GPFuser)
    keys = [3, 5, 6, 7]  # none of them on its refit phase at cycles 2 and 3
    assert all((c + fuser.refit_phase(k)) % GP_REFIT_PERIOD_CYCLES for k in keys for c in (2, 3))
    fuser.fuse_shared([3, 5, 6], Q, pools[0])
    fuser.fuse_shared([3, 5, 7], Q, pools[1])  # node 7 is new
    assert fuser.last["shared"].searched.tolist() == [False, False, True]
    fuser.forget({3, 7})
    assert fuser.cached_node_keys() == frozenset({3, 7})
    fuser.fuse_shared([3, 5, 7], Q, pools[2])
    assert fuser.last["shared"].searched.tolist() == [False, True, False]
    assert fuser.cycles == 3


def test_categories_keep_separate_caches() -> None:
    """A node that changes category is new in its new category (its working values differ)."""
    pool = _drifting_pools(1)[0]
    fuser = make_fuser("gp")
    local = LocalNodes([5, 6, 7], np.zeros((3, 2)), np.zeros((3, 20, 2)), np.ones((3, 20, 2)), pool)
    fuser.fuse_cycle(Q, local, SharedNodes.none())
    fuser.fuse_cycle(Q, LocalNodes.none(20), SharedNodes([5, 6, 7], pool))
    assert fuser.last["shared"].searched.all()


def test_refit_period_is_validated() -> None:
    with pytest.raises(ValueError, match="refit_period_cycles"):
        GPFuser(refit_period_cycles=0)


def test_deterministic() -> None:
    pools = _drifting_pools(4)
    outs = []
    for _ in range(2):
        fuser = make_fuser("gp")
        outs.append([fuser.fuse_shared([1, 2, 3], Q, pool) for pool in pools])
    for (m1, v1), (m2, v2) in zip(*outs):
        np.testing.assert_array_equal(m1, m2)
        np.testing.assert_array_equal(v1, v2)


def test_node_result_independent_of_batch() -> None:
    pools = _drifting_pools(1)[0]
    together, _ = make_fuser("gp-exact").fuse_shared([1, 2, 3], Q, pools)
    for i in range(3):
        alone, _ = make_fuser("gp-exact").fuse_shared(
            [i], Q, PooledSamples(pools.times_s[i : i + 1], pools.mean_xy_m[i : i + 1], pools.var_xy_m2[i : i + 1], pools.mask[i : i + 1])
        )
        np.testing.assert_allclose(alone[0], together[i], rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Every fuser kind: semantics and checks
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", FUSER_KINDS)
def test_every_kind_fuses_empty_categories(kind: str) -> None:
    out = make_fuser(kind).fuse_cycle(Q, LocalNodes.none(20), SharedNodes.none())
    assert out.local_mean_xy_m.shape == out.shared_mean_xy_m.shape == (0, 20, 2)


@pytest.mark.parametrize("kind", FUSER_KINDS)
def test_fuse_cycle_equals_the_per_category_calls(kind: str) -> None:
    pool = _drifting_pools(1)[0]
    ego = np.stack([np.stack([Q, -Q], -1)] * 3) + 1.0
    ego_var, state = np.full((3, 20, 2), 0.2), np.ones((3, 2))
    out = make_fuser(kind).fuse_cycle(Q, LocalNodes([1, 2, 3], state, ego, ego_var, pool), SharedNodes([4, 5, 6], pool))
    lm, lv = make_fuser(kind).fuse_local([1, 2, 3], Q, ego, ego_var, pool, state)
    sm, sv = make_fuser(kind).fuse_shared([4, 5, 6], Q, pool)
    np.testing.assert_allclose(out.local_mean_xy_m, lm, atol=1e-12)
    np.testing.assert_allclose(out.local_var_xy_m2, lv, rtol=1e-12)
    np.testing.assert_allclose(out.shared_mean_xy_m, sm, atol=1e-12)
    np.testing.assert_allclose(out.shared_var_xy_m2, sv, rtol=1e-12)


@pytest.mark.parametrize("kind", ["gp", "gp-exact"])
def test_single_sample_and_single_query(kind: str) -> None:
    pool = _pool(np.array([0.4]), np.array([[3.0, 4.0]]), np.array([[0.1, 0.1]]))
    mean, var = make_fuser(kind).fuse_shared([0], np.array([0.5]), pool)
    np.testing.assert_allclose(mean[0, 0], [3.0, 4.0], atol=1e-9)
    assert np.all(np.isfinite(var)) and np.all(var > 0)


def test_make_fuser_rejects_unknown_kind() -> None:
    with pytest.raises(ValueError, match="kind must be one of"):
        make_fuser("kalman")


@pytest.mark.parametrize(
    "change, message",
    [
        ({"query": np.array([0.2, 0.1])}, "strictly increasing"),
        ({"query": np.zeros((2, 2))}, "non-empty"),
        ({"keys": [1]}, "local.keys has 1 entries"),
        ({"ego_mean": np.zeros((2, 19, 2))}, "local.ego_mean_xy_m must have shape"),
        ({"ego_var": np.zeros((2, 20, 2))}, "local.ego_var_xy_m2 must be finite and > 0"),
        ({"ego_state": np.full((2, 2), np.nan)}, "local.ego_state_xy_m must be finite"),
        ({"shared_keys": [1, 2, 3]}, "shared.keys has 3 entries"),
        ({"shared_empty": True}, "no real sample for Category S node"),
    ],
)
@pytest.mark.parametrize("kind", FUSER_KINDS)
def test_inputs_are_checked_with_errors_naming_them(kind: str, change: dict, message: str) -> None:
    pool = _drifting_pools(1)[0]
    pool2 = PooledSamples(pool.times_s[:2], pool.mean_xy_m[:2], pool.var_xy_m2[:2], pool.mask[:2])
    query = change.get("query", Q)
    local = LocalNodes(
        change.get("keys", [1, 2]),
        change.get("ego_state", np.zeros((2, 2))),
        change.get("ego_mean", np.zeros((2, 20, 2))),
        change.get("ego_var", np.ones((2, 20, 2))),
        pool2,
    )
    shared_pool = pool2
    if change.get("shared_empty"):
        shared_pool = PooledSamples(pool2.times_s, pool2.mean_xy_m, pool2.var_xy_m2, np.zeros_like(pool2.mask))
    with pytest.raises(ValueError, match=message):
        make_fuser(kind).fuse_cycle(query, local, SharedNodes(change.get("shared_keys", [3, 4]), shared_pool))
