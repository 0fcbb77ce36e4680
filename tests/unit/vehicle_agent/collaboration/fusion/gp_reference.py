"""Independent references for the GP fusion tests: a dense numpy GP, the model's working values
written from its documentation (numpy Lagrange interpolation, no shared code), an exhaustive
hyperparameter search, scikit-learn fits, and random pools like the runtime's.

Nothing here imports the fusion package's numerics; only its documented constants.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from vehicle_agent.collaboration.fusion.gp_model import (
    COINCIDENT_TOL_S,
    EGO_VAR_FLOOR_M2,
    HORIZON_TOL_S,
    LENGTH_BOUNDS_S,
    LOCAL_SF2_BOUNDS,
    LOCAL_TREND,
    NOISE_FLOOR,
    SF2_BOUNDS,
    STD_FLOOR_M,
    TREND_BIAS,
    TREND_SLOPE_PER_S2,
)

QUERY_S = np.arange(1, 21) * 0.1  # the receiver's 2 s horizon at 10 Hz
LOG_BOUNDS = np.log(np.array([LENGTH_BOUNDS_S, SF2_BOUNDS]))  # [[log l lo, hi], [log sf2 lo, hi]]
LOCAL_LOG_BOUNDS = np.log(np.array([LENGTH_BOUNDS_S, LOCAL_SF2_BOUNDS]))  # Category L (sf2 in units of the ego's variance)


def lml_tolerance(lml: float, nats: float) -> float:
    """`nats`, or 1e-6 of the LML where it is larger: two Cholesky factorizations of one ill-
    conditioned matrix differ by up to a few 1e-7 of it. Pools of disagreeing senders reach LMLs
    of -8e4 with their optimum at the bounds' corner (the shortest length, the largest signal
    variance: sf2 / noise ~1e9); there numpy's dense LML of one 8-sender pool moves by 3e-7 of
    itself when the samples are reordered, and scikit-learn's and ours differ by 1.7e-7."""
    return max(nats, 1e-6 * abs(lml))


LOCAL_KERNELS = (False, True) if LOCAL_TREND else (False,)  # Category L: the kernels that compete (trend or not)


# --------------------------------------------------------------------------------------------
# Dense GP
# --------------------------------------------------------------------------------------------


def kernel(a: np.ndarray, b: np.ndarray, length_s: float, sf2: float, trend: bool) -> np.ndarray:
    k = np.exp(-0.5 * (a[:, None] - b[None, :]) ** 2 / length_s**2)
    if trend:
        k = k + TREND_BIAS + TREND_SLOPE_PER_S2 * a[:, None] * b[None, :]
    return sf2 * k


def lml(t: np.ndarray, y: np.ndarray, v: np.ndarray, log_l: float, log_sf2: float, trend: bool = False) -> float:
    c = kernel(t, t, math.exp(log_l), math.exp(log_sf2), trend) + np.diag(v)
    chol = np.linalg.cholesky(c)
    z = np.linalg.solve(chol, y)
    return float(-0.5 * z @ z - np.log(np.diag(chol)).sum() - 0.5 * t.size * math.log(2 * math.pi))


def posterior(t, y, v, tq, log_l, log_sf2, trend=False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Posterior mean, variance and prior variance of the latent f at tq."""
    length, sf2 = math.exp(log_l), math.exp(log_sf2)
    c = kernel(t, t, length, sf2, trend) + np.diag(v)
    kq = kernel(tq, t, length, sf2, trend)
    prior = np.diag(kernel(tq, tq, length, sf2, trend))
    mean = kq @ np.linalg.solve(c, y)
    var = prior - np.einsum("ij,ji->i", kq, np.linalg.solve(c, kq.T))
    return mean, var, prior


def exhaustive_search(t, y, v, trend=False, n_grid=120, bounds=LOG_BOUNDS) -> tuple[float, float, float]:
    """(log l, log sf2, LML) maximizing the LML within `bounds` (log l, log sf2 rows): a dense grid
    over both log-parameters (over log l alone where sf2 is fixed), every grid point that beats its
    neighbours polished by L-BFGS-B (numerical gradients)."""
    ls = np.linspace(*bounds[0], n_grid)
    fixed_sf2 = bounds[1][0] == bounds[1][1]
    us = np.array([bounds[1][0]]) if fixed_sf2 else np.linspace(*bounds[1], n_grid)
    values = np.array([[lml(t, y, v, a, b, trend) for b in us] for a in ls])
    padded = np.pad(values, 1, constant_values=-np.inf)
    peaks = np.ones_like(values, dtype=bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di or dj:
                peaks &= values >= padded[1 + di : 1 + di + values.shape[0], 1 + dj : 1 + dj + values.shape[1]]
    best = (ls[0], us[0], -np.inf)
    for i, j in zip(*np.nonzero(peaks)):
        if fixed_sf2:
            res = scipy.optimize.minimize(
                lambda x: -lml(t, y, v, x[0], us[0], trend), [ls[i]], method="L-BFGS-B", bounds=[tuple(bounds[0])]
            )
            cand = (float(res.x[0]), float(us[0]), -float(res.fun))
        else:
            res = scipy.optimize.minimize(
                lambda x: -lml(t, y, v, x[0], x[1], trend), [ls[i], us[j]], method="L-BFGS-B", bounds=list(map(tuple, bounds))
            )
            cand = (float(res.x[0]), float(res.x[1]), -float(res.fun))
        if values[i, j] > cand[2]:
            cand = (float(ls[i]), float(us[j]), float(values[i, j]))
        if cand[2] > best[2]:
            best = cand
    return best


# --------------------------------------------------------------------------------------------
# scikit-learn
# --------------------------------------------------------------------------------------------


def sklearn_fit(t, y, v, trend=False, restarts=10, seed=0, fixed: tuple[float, float] | None = None, sf2_bounds=SF2_BOUNDS):
    """A GaussianProcessRegressor on (t, y) with per-sample noise v, the model's kernel and bounds
    (sf2_bounds: LOCAL_SF2_BOUNDS for Category L; equal bounds fix sf2): optimized with `restarts`
    restarts, or at fixed (log l, log sf2)."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, DotProduct

    if fixed is None and sf2_bounds[0] == sf2_bounds[1]:
        sf2, length = ConstantKernel(sf2_bounds[0], "fixed"), RBF(1.0, LENGTH_BOUNDS_S)
    elif fixed is None:
        sf2, length = ConstantKernel(1.0, sf2_bounds), RBF(1.0, LENGTH_BOUNDS_S)
    else:
        sf2, length = ConstantKernel(math.exp(fixed[1]), "fixed"), RBF(math.exp(fixed[0]), "fixed")
    inner = length
    if trend:
        # TREND_BIAS + TREND_SLOPE t t' = TREND_SLOPE * (sigma_0^2 + t t'), sigma_0^2 = TREND_BIAS / TREND_SLOPE
        inner = length + ConstantKernel(TREND_SLOPE_PER_S2, "fixed") * DotProduct(math.sqrt(TREND_BIAS / TREND_SLOPE_PER_S2), "fixed")
    gp = GaussianProcessRegressor(
        sf2 * inner, alpha=v, optimizer=None if fixed is not None else "fmin_l_bfgs_b", n_restarts_optimizer=restarts, random_state=seed
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gp.fit(t[:, None], y)
    return gp


# --------------------------------------------------------------------------------------------
# The model's working values, from its documentation
# --------------------------------------------------------------------------------------------


def shared_working_values(times, mean, var):
    """S: per coordinate (t, y, v) normalized (population std floored), and (mu, std)."""
    mu = mean.mean(axis=0)
    std = np.maximum(mean.std(axis=0), STD_FLOOR_M)
    y = (mean - mu) / std
    v = np.maximum(var / std**2, NOISE_FLOOR)
    return times, y.T, v.T, mu, std


def ego_trajectory(query_s, ego_state, ego_mean, t):
    """The ego forecast at times t: Lagrange cubic through the 4 nearest of [0 (state), q_1 .. q_H]."""
    nodes = np.concatenate([[0.0], query_s])
    values = np.concatenate([ego_state[None], ego_mean])
    out = np.empty((t.size, 2))
    for i, ti in enumerate(t):
        hi = int(np.searchsorted(nodes, ti, side="right"))
        lo = min(max(hi - 2, 0), nodes.size - 4)
        idx = np.arange(lo, lo + 4)
        for c in range(2):
            out[i, c] = np.polyval(np.polyfit(nodes[idx], values[idx, c], 3), ti)
    return out


def ego_std(query_s, ego_var, t):
    """(2, n) the ego's standard deviation at times t: its variance linear between the query times,
    held outside them, floored at EGO_VAR_FLOOR_M2."""
    var = np.stack([np.interp(t, query_s, ego_var[:, c]) for c in range(2)])
    return np.sqrt(np.maximum(var, EGO_VAR_FLOOR_M2))


def local_working_values(query_s, ego_state, ego_mean, ego_var, times, mean, var):
    """L: residuals against the ego trajectory in units of the ego's std at each sample's time,
    samples outside [0, t_H] dropped -> (t, y, v, jacobian): the LML of the residuals in metres is
    the LML of (t, y, v) plus jacobian[c] = -sum(log s_i)."""
    keep = (times >= -HORIZON_TOL_S) & (times <= query_s[-1] + HORIZON_TOL_S)
    t = times[keep]
    resid = mean[keep] - ego_trajectory(query_s, ego_state, ego_mean, np.clip(t, 0.0, query_s[-1]))
    s = ego_std(query_s, ego_var, t)
    return t, resid.T / s, np.maximum(var[keep].T / s**2, NOISE_FLOOR), -np.log(s).sum(axis=1)


def local_fused(ego_mean, ego_var, post_mean, post_var, prior):
    """L: the fused forecast of one coordinate from the correction's posterior (in ego std units):
    ego + posterior mean * ego std, ego variance * posterior / prior variance (clipped to [1e-9, 1])."""
    return ego_mean + post_mean * np.sqrt(np.maximum(ego_var, EGO_VAR_FLOOR_M2)), ego_var * np.clip(post_var / prior, 1e-9, 1.0)


def merge_coincident(t, y, v):
    """Samples within COINCIDENT_TOL_S merged by inverse variance (the model's exact reduction)."""
    order = np.argsort(t, kind="stable")
    t, y, v = t[order], y[order], v[order]
    out_t, out_y, out_v = [], [], []
    i = 0
    while i < t.size:
        j = i + 1
        while j < t.size and t[j] - t[i] <= COINCIDENT_TOL_S:
            j += 1
        w = 1.0 / v[i:j]
        out_t.append(t[i:j].mean())
        out_v.append(1.0 / w.sum())
        out_y.append((w * y[i:j]).sum() / w.sum())
        i = j
    return np.array(out_t), np.array(out_y), np.array(out_v)


# --------------------------------------------------------------------------------------------
# Random pools
# --------------------------------------------------------------------------------------------


@dataclass
class RandomPool:
    times_s: np.ndarray  # (M,)
    mean_xy_m: np.ndarray  # (M, 2)
    var_xy_m2: np.ndarray  # (M, 2)
    truth: object  # t -> (len(t), 2)


def random_pool(
    rng: np.random.Generator,
    senders: int,
    kind: str = "agree",
    rates_hz=(5.0, 10.0, 20.0),
    horizons_s=(1.0, 2.0, 3.0),
    spreads=(0.01, 0.05, 0.2, 1.0),
    jitter: bool = True,
) -> RandomPool:
    """Shares of one target from `senders` senders, each with its own rate, horizon, phase offset
    in [-step, 0) (a share at least some of a frame old), variance spread and, for kind "bias" or
    "wild", a bias that grows along its horizon (senders that disagree by more than they state)."""
    accel = rng.normal(0, 1.5, 2)
    vel = rng.uniform(-15, 15, 2)
    start = rng.uniform(-50, 50, 2)

    def truth(t):
        t = np.asarray(t, dtype=np.float64)[:, None]
        return start + vel * t + 0.5 * accel * t**2

    times, means, variances = [], [], []
    for _ in range(senders):
        dt = 1.0 / float(rng.choice(rates_hz))
        steps = round(float(rng.choice(horizons_s)) / dt)
        offset = rng.uniform(-dt, 0.0) if jitter else 0.0
        t = np.arange(1, steps + 1) * dt + offset
        keep = t >= 0.0
        spread = float(rng.choice(spreads))
        std = np.exp(rng.uniform(np.log(spread), np.log(10 * spread), (steps, 2)))
        if rng.random() < 0.5:
            std[:, 1] = std[:, 0]
        bias = {"agree": 0.0, "bias": 0.5, "wild": 3.0}[kind] * rng.normal(size=2) * (1 + t[:, None])
        obs = truth(t) + bias + rng.normal(size=(steps, 2)) * std
        times.append(t[keep]), means.append(obs[keep]), variances.append(std[keep] ** 2)
    return RandomPool(np.concatenate(times), np.concatenate(means), np.concatenate(variances), truth)
