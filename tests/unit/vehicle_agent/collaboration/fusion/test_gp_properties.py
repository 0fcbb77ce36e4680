"""Property tests of both GP fusers against scikit-learn's GaussianProcessRegressor on the same
model: random pools with phase offsets, rates (5, 10, 20 Hz), horizons, variance spreads and 1-8
senders, agreeing or not, for Category S and Category L nodes.

For every entry (node, coordinate): the fusers' LML is never below the optimum scikit-learn finds
with restarts by more than 1e-3 nats, and at the fusers' hyperparameters scikit-learn computes the
same LML, posterior mean and posterior variance. Over a fixed set of pools, the fused means are
within 1 cm of scikit-learn's optimized posterior means at the 99th percentile."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.unit.vehicle_agent.collaboration.fusion import gp_reference as ref
from vehicle_agent.collaboration.fusion import PooledSamples, make_fuser

Q = ref.QUERY_S
SK_RESTARTS = 6


def _pool_case(seed: int, senders: int, kind: str, jitter: bool) -> ref.RandomPool:
    rng = np.random.default_rng(seed)
    # many senders at high rates and long horizons make scikit-learn's restarts slow: cap the samples
    rates = (5.0, 10.0, 20.0) if senders <= 3 else (5.0, 10.0)
    horizons = (1.0, 2.0, 3.0) if senders <= 3 else (1.0, 2.0)
    return ref.random_pool(rng, senders, kind, rates_hz=rates, horizons_s=horizons, jitter=jitter)


def _fuse(kind: str, category: str, p: ref.RandomPool, seed: int):
    """(fuser, fused mean (H, 2), fused variance (H, 2), working values, de-normalization)."""
    pool = PooledSamples.from_lists([p.times_s], [p.mean_xy_m], [p.var_xy_m2])
    fuser = make_fuser(kind)
    if category == "S":
        mean, var = fuser.fuse_shared([0], Q, pool)
        t, y, v, mu, std = ref.shared_working_values(p.times_s, p.mean_xy_m, p.var_xy_m2)
        return fuser, fuser.last["shared"], mean[0], var[0], (t, y, v), (mu, std, None, None, np.zeros(2))
    rng = np.random.default_rng([seed, 1])
    state = p.truth([0.0])[0] + rng.normal(0, 0.2, 2)
    ego = p.truth(Q) + rng.normal(0, 0.4, 2) * Q[:, None]
    # the ego's variance grows along its horizon, at a random rate per axis (a Kalman rollout's does)
    ego_var = rng.uniform(0.001, 0.05, 2) + rng.uniform(0.01, 1.0, 2) * Q[:, None] ** 2
    mean, var = fuser.fuse_local([0], Q, ego[None], ego_var[None], pool, state[None])
    t, y, v, jacobian = ref.local_working_values(Q, state, ego, ego_var, p.times_s, p.mean_xy_m, p.var_xy_m2)
    return fuser, fuser.last["local"], mean[0], var[0], (t, y, v), (np.zeros(2), np.ones(2), ego, ego_var, jacobian)


def _merged(t, y, v):
    """The fusers merge coincident samples exactly; scikit-learn gets the same merged problem (the
    merge only adds a constant to the LML, `test_gp_model`), so both are compared on it."""
    mt, my, mv = ref.merge_coincident(t, y, v)
    order = np.argsort(t, kind="stable")
    ts, ys, vs = t[order], y[order], v[order]
    const = 0.0
    i = 0
    while i < ts.size:
        j = i + 1
        while j < ts.size and ts[j] - ts[i] <= 1e-6:
            j += 1
        if j - i > 1:
            w = 1.0 / vs[i:j]
            vb, yb = 1.0 / w.sum(), (w * ys[i:j]).sum() / w.sum()
            const += float(
                np.sum(-0.5 * np.log(2 * np.pi * vs[i:j]) - 0.5 * ys[i:j] ** 2 / vs[i:j]) + 0.5 * np.log(2 * np.pi * vb) + 0.5 * yb**2 / vb
            )
        i = j
    return mt, my, mv, const


def _check_entry(last, c: int, category: str, working, scale, mean, var, seed: int) -> None:
    t, y, v = working
    mt, my, mv, const = _merged(t, y[c], v[c])
    log_l, log_sf2, kernel = last.theta[0, c]
    trend = kernel == 1.0
    mu, std, ego, ego_var, jacobian = scale
    const += jacobian[c]  # Category L: the LML of the residuals in metres (the scaling's Jacobian)
    # scikit-learn's optimum over the same kernel family and bounds (Category L: its kernels, sf2
    # in units of the ego's variance)
    kernels, sf2_bounds = (ref.LOCAL_KERNELS, ref.LOCAL_SF2_BOUNDS) if category == "L" else ((False,), ref.SF2_BOUNDS)
    sk_best = max(
        ref.sklearn_fit(mt, my, mv, trend=tr, restarts=SK_RESTARTS, seed=seed, sf2_bounds=sf2_bounds).log_marginal_likelihood_value_
        for tr in kernels
    )
    assert last.lml[0, c] >= sk_best + const - ref.lml_tolerance(sk_best, 1e-3), (last.theta[0, c], last.lml[0, c], sk_best + const)
    # at the fusers' hyperparameters: the same LML and posterior
    gp = ref.sklearn_fit(mt, my, mv, trend=trend, fixed=(log_l, log_sf2))
    assert gp.log_marginal_likelihood_value_ + const == pytest.approx(last.lml[0, c], abs=ref.lml_tolerance(last.lml[0, c], 1e-4))
    sk_mean, sk_std = gp.predict(Q[:, None], return_std=True)
    if category == "S":
        # to 1e-6 relative; an optimum at the largest signal variance (sf2 / noise ~1e9: pools of
        # 'wild' senders, whose GP weaves between them at the shortest length) is ill-conditioned,
        # and there the two differ by up to ~1e-5 (0.2 mm of 15 m at an extrapolated last step)
        at_sf2_bound = log_sf2 >= ref.LOG_BOUNDS[1][1] - 1e-6
        rtol = 1e-4 if at_sf2_bound else 1e-6
        np.testing.assert_allclose(mean[:, c], sk_mean * std[c] + mu[c], rtol=rtol, atol=1e-6 * max(std[c], 1.0))
        # the posterior variance is a difference of two terms near the prior (scikit-learn's form):
        # compare to 1e-7 of the prior variance
        np.testing.assert_allclose(
            var[:, c], np.maximum(sk_std**2, 1e-9 * math.exp(log_sf2)) * std[c] ** 2, rtol=1e-4, atol=1e-7 * math.exp(log_sf2) * std[c] ** 2
        )
    else:
        prior = math.exp(log_sf2) * (1.0 + ((1.0 + Q**2) if trend else 0.0))
        want_mean, want_var = ref.local_fused(ego[:, c], ego_var[:, c], sk_mean, np.maximum(sk_std**2, 1e-9 * prior), prior)
        np.testing.assert_allclose(mean[:, c], want_mean, rtol=1e-6, atol=1e-6)
        # as fractions of the ego's variance (the posterior / prior ratio), to 1e-7 of it
        np.testing.assert_allclose(var[:, c] / ego_var[:, c], want_var / ego_var[:, c], rtol=1e-4, atol=1e-7)


@settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    senders=st.integers(1, 8),
    kind=st.sampled_from(["agree", "bias", "wild"]),
    jitter=st.booleans(),
    category=st.sampled_from(["S", "L"]),
)
def test_both_fusers_reach_the_independent_optimum(seed: int, senders: int, kind: str, jitter: bool, category: str) -> None:
    p = _pool_case(seed, senders, kind, jitter)
    exact = _fuse("gp-exact", category, p, seed)
    cold = _fuse("gp", category, p, seed)  # a first cycle is always a refit: the same search
    np.testing.assert_array_equal(cold[2], exact[2])
    np.testing.assert_array_equal(cold[1].theta, exact[1].theta)
    _, last, mean, var, working, scale = exact
    for c in range(2):
        _check_entry(last, c, category, working, scale, mean, var, seed)


def test_fused_means_match_scikit_learn_at_the_99th_percentile() -> None:
    """The issue's measurement: 40 Category S pools of 3 senders x 20 steps, each sender's samples
    offset in [-100, 0] ms, noisy quadratic trajectories, per-sample std 0.05-0.5 m; scikit-learn
    fitted to the same normalized data with 8 restarts."""
    rng = np.random.default_rng(0)
    diffs = []
    for trial in range(40):
        a, vel, start = rng.normal(0, 1.5, 2), rng.uniform(-12, 12, 2), rng.uniform(-50, 50, 2)
        times, means, variances = [], [], []
        for _ in range(3):
            t = np.arange(1, 21) * 0.1 + rng.uniform(-0.1, 0.0)
            keep = t >= 0
            std = rng.uniform(0.05, 0.5, (20, 2))
            obs = start + vel * t[:, None] + 0.5 * a * t[:, None] ** 2 + rng.normal(size=(20, 2)) * std
            times.append(t[keep]), means.append(obs[keep]), variances.append(std[keep] ** 2)
        t, m, v = np.concatenate(times), np.concatenate(means), np.concatenate(variances)
        mean, _ = make_fuser("gp").fuse_shared([0], Q, PooledSamples.from_lists([t], [m], [v]))
        tt, y, vv, mu, std = ref.shared_working_values(t, m, v)
        for c in range(2):
            gp = ref.sklearn_fit(tt, y[c], vv[c], restarts=8, seed=trial)
            diffs.append(np.abs(gp.predict(Q[:, None]) * std[c] + mu[c] - mean[0, :, c]))
    diffs = np.concatenate(diffs)
    assert np.percentile(diffs, 99) < 0.01
    assert np.median(diffs) < 1e-3
