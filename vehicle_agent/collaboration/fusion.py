"""Late fusion of local and shared forecasts by Gaussian-process regression (paper, "Fusion Mechanism").

Model (both GP kinds): per node and per coordinate (x, y) an independent scalar GP in time with a
squared-exponential kernel k(t, t') = sf2 * exp(-(t - t')^2 / (2 l^2)), zero prior mean, and
heteroscedastic diagonal observation noise equal to the per-sample variances the senders shared.
A tiny white-noise jitter sf2 * JITTER_REL on every observation keeps the Cholesky factor stable.
The hyperparameters (l, sf2) are chosen at every fusion step by maximizing the log marginal
likelihood (LML) within LENGTH_BOUNDS_S x SF2_BOUNDS, in log-parameters.

- Category L (`fuse_local`): GP on the residuals pooled - ego (ego linearly interpolated at the
  pooled sample times); the posterior mean of the correction is added to the ego forecast.
- Category S (`fuse_shared`): GP on the pooled values normalized per node and coordinate to zero
  mean and unit variance; the posterior is de-normalized.

Fusers (`make_fuser`): "gp-exact" is the paper's procedure (scipy L-BFGS-B per node and coordinate,
several starts, no cache) and serves as reference; "gp" is the same model and optimum computed in
batch (see `GPFuser`); "ivw" and "none" are baselines.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection, Hashable, Sequence
from typing import NamedTuple, Protocol

import numpy as np
import scipy.linalg
import scipy.optimize

from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

FUSER_KINDS = ("gp", "gp-exact", "ivw", "none")

LENGTH_BOUNDS_S = (0.05, 20.0)  # kernel length scale l
SF2_BOUNDS = (1e-6, 1e4)  # kernel signal variance, in the working units (m^2 for L, normalized for S)
JITTER_REL = 1e-8  # white-noise jitter on each observation, relative to sf2
STD_FLOOR_M = 1e-3  # Category S normalization: smallest std used to scale a coordinate
COINCIDENT_TOL_S = 1e-6  # baselines: samples closer in time than this count as one time
MERGE_TOL_S = 1e-3  # gp kind: samples closer than this are merged (exact for equal times, else O((tol/l)^2))
DEFAULT_HALF_STEP_S = 0.05  # ivw: half query step when there is a single query time

_LOG_LO = np.array([math.log(LENGTH_BOUNDS_S[0]), math.log(SF2_BOUNDS[0])])
_LOG_HI = np.array([math.log(LENGTH_BOUNDS_S[1]), math.log(SF2_BOUNDS[1])])
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_MIN_VAR_RATIO = 1e-9  # floor of posterior / prior variance, keeps every output variance > 0
_EXACT_START_LENGTHS_S = (0.3, 1.5, 6.0)
_GRID_LENGTHS_S = (0.08, 0.17, 0.35, 0.7, 1.4, 2.8, 5.6, 12.0)
_GRID_SF2_FACTORS = (0.05, 0.5, 5.0)
_N_COLD_STARTS = 3


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class PooledSamples:
    """Shared forecast samples pooled per node, padded to M samples.

    times_s: (N, M) sample times in seconds on the receiver's prediction timeline (0 = receiver's
        prediction time; query times are typically 0.1..2.0)
    mean_xy_m: (N, M, 2) shared positions; var_xy_m2: (N, M, 2) their per-sample variances (> 0)
    mask: (N, M) bool, which entries are real (padding entries may hold any finite values)
    """

    times_s: NDArrayFloat
    mean_xy_m: NDArrayFloat
    var_xy_m2: NDArrayFloat
    mask: NDArrayBool

    def __post_init__(self) -> None:
        times = np.asarray(self.times_s, dtype=np.float64)
        mean = np.asarray(self.mean_xy_m, dtype=np.float64)
        var = np.asarray(self.var_xy_m2, dtype=np.float64)
        mask = np.asarray(self.mask)
        if times.ndim != 2:
            raise ValueError(f"times_s must be (N, M), got shape {times.shape}")
        n, m = times.shape
        if mean.shape != (n, m, 2):
            raise ValueError(f"mean_xy_m must be (N, M, 2) = {(n, m, 2)}, got shape {mean.shape}")
        if var.shape != (n, m, 2):
            raise ValueError(f"var_xy_m2 must be (N, M, 2) = {(n, m, 2)}, got shape {var.shape}")
        if mask.shape != (n, m) or mask.dtype != np.bool_:
            raise ValueError(f"mask must be a bool (N, M) = {(n, m)} array, got {mask.dtype} {mask.shape}")
        for name, arr in (("times_s", times), ("mean_xy_m", mean), ("var_xy_m2", var)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} must be finite everywhere (padding included)")
        if np.any(var[mask] <= 0.0):
            raise ValueError("var_xy_m2 must be > 0 for every real (masked-in) sample")
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "mean_xy_m", mean)
        object.__setattr__(self, "var_xy_m2", var)
        object.__setattr__(self, "mask", mask)

    @property
    def n_nodes(self) -> int:
        return int(self.times_s.shape[0])

    @property
    def n_real(self) -> NDArrayInt:
        """(N,) number of real samples per node."""
        return self.mask.sum(axis=1)

    @classmethod
    def from_lists(cls, times: list[NDArrayFloat], means: list[NDArrayFloat], variances: list[NDArrayFloat]) -> PooledSamples:
        """One entry per node: times (S_i,), means (S_i, 2), variances (S_i, 2); padded to M = max S_i."""
        if not len(times) == len(means) == len(variances):
            raise ValueError(f"times, means and variances need one entry per node, got {len(times)}, {len(means)}, {len(variances)}")
        sizes = []
        for i, (t, mu, v) in enumerate(zip(times, means, variances)):
            t, mu, v = np.asarray(t), np.asarray(mu), np.asarray(v)
            if t.ndim != 1:
                raise ValueError(f"times[{i}] must be (S,), got shape {t.shape}")
            if mu.shape != (t.size, 2):
                raise ValueError(f"means[{i}] must be (S, 2) = {(t.size, 2)}, got shape {mu.shape}")
            if v.shape != (t.size, 2):
                raise ValueError(f"variances[{i}] must be (S, 2) = {(t.size, 2)}, got shape {v.shape}")
            sizes.append(t.size)
        n, m = len(times), max(sizes, default=0)
        out_t, out_mu, out_v = np.zeros((n, m)), np.zeros((n, m, 2)), np.ones((n, m, 2))
        out_mask = np.arange(m)[None, :] < np.asarray(sizes, dtype=np.int64).reshape(n, 1)
        for i, s in enumerate(sizes):
            out_t[i, :s], out_mu[i, :s], out_v[i, :s] = times[i], means[i], variances[i]
        return cls(times_s=out_t, mean_xy_m=out_mu, var_xy_m2=out_v, mask=out_mask)


class Fuser(Protocol):
    name: str

    def fuse_local(
        self,
        node_keys: Sequence[Hashable],
        query_times_s: NDArrayFloat,
        ego_mean_xy_m: NDArrayFloat,
        ego_var_xy_m2: NDArrayFloat,
        pooled: PooledSamples,
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        """Category L nodes whose KF gate is open: (N, H, 2) fused mean and variance on query_times_s (H,).
        ego_* are (N, H, 2) on query_times_s."""
        ...

    def fuse_shared(
        self, node_keys: Sequence[Hashable], query_times_s: NDArrayFloat, pooled: PooledSamples
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        """Category S nodes: (N, H, 2) fused mean and variance from the pool alone."""
        ...

    def forget(self, live_keys: Collection[Hashable]) -> None:
        """Drop any per-node cache entry whose key is not in live_keys (called every cycle)."""
        ...


def _check_query(query_times_s: NDArrayFloat) -> NDArrayFloat:
    tq = np.asarray(query_times_s, dtype=np.float64)
    if tq.ndim != 1 or tq.size == 0:
        raise ValueError(f"query_times_s must be a non-empty (H,) array, got shape {tq.shape}")
    if not np.all(np.isfinite(tq)) or np.any(np.diff(tq) <= 0.0):
        raise ValueError("query_times_s must be finite and strictly increasing")
    return tq


def _check_common(node_keys: Sequence[Hashable], pooled: PooledSamples) -> None:
    if not isinstance(pooled, PooledSamples):
        raise ValueError(f"pooled must be a PooledSamples, got {type(pooled).__name__}")
    if len(node_keys) != pooled.n_nodes:
        raise ValueError(f"node_keys has {len(node_keys)} entries but pooled has {pooled.n_nodes} nodes")


def _check_ego(name: str, arr: NDArrayFloat, shape: tuple[int, int, int], positive: bool) -> NDArrayFloat:
    out = np.asarray(arr, dtype=np.float64)
    if out.shape != shape:
        raise ValueError(f"{name} must be (N, H, 2) = {shape}, got shape {out.shape}")
    if not np.all(np.isfinite(out)) or (positive and np.any(out <= 0.0)):
        raise ValueError(f"{name} must be finite{' and > 0' if positive else ''}")
    return out


def _check_shared_nonempty(pooled: PooledSamples) -> None:
    empty = np.flatnonzero(pooled.n_real == 0)
    if empty.size:
        raise ValueError(f"pooled has no real sample for Category S node(s) at index {empty.tolist()}")


# --------------------------------------------------------------------------------------------
# Array helpers (vectorized over nodes)
# --------------------------------------------------------------------------------------------


def _interp_on_query(query_times_s: NDArrayFloat, values: NDArrayFloat, times_s: NDArrayFloat) -> NDArrayFloat:
    """Linear interpolation of (N, H, C) values given on the common grid query_times_s (H,) at
    per-node times (N, M), clamped to the end values outside the grid -> (N, M, C)."""
    h = query_times_s.size
    if h == 1:
        return np.repeat(values, times_s.shape[1], axis=1)
    hi = np.clip(np.searchsorted(query_times_s, times_s, side="right"), 1, h - 1)
    t0, t1 = query_times_s[hi - 1], query_times_s[hi]
    w = np.clip((times_s - t0) / (t1 - t0), 0.0, 1.0)[..., None]
    f0 = np.take_along_axis(values, (hi - 1)[..., None], axis=1)
    f1 = np.take_along_axis(values, hi[..., None], axis=1)
    return f0 + w * (f1 - f0)


def _interp_rows(query_times_s: NDArrayFloat, times_s: NDArrayFloat, values: NDArrayFloat, n_valid: NDArrayFloat) -> NDArrayFloat:
    """Per-node linear interpolation, clamped outside each node's span.

    query_times_s (H,); times_s (N, P) ascending in their first n_valid (N,) >= 1 entries;
    values (N, P, C) -> (N, H, C)."""
    n, p = times_s.shape
    valid = np.arange(p)[None, :] < n_valid[:, None]
    count = ((times_s[:, None, :] <= query_times_s[None, :, None]) & valid[:, None, :]).sum(axis=2)
    last = np.maximum(n_valid - 1, 1)[:, None]
    hi = np.minimum(np.maximum(count, 1), last)
    hi = np.where((n_valid == 1)[:, None], 0, hi)  # one point: constant
    lo = np.maximum(hi - 1, 0)
    t0, t1 = np.take_along_axis(times_s, lo, axis=1), np.take_along_axis(times_s, hi, axis=1)
    span = t1 - t0
    w = np.where(span > 0.0, (query_times_s[None, :] - t0) / np.where(span > 0.0, span, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0)[..., None]
    f0 = np.take_along_axis(values, lo[..., None], axis=1)
    f1 = np.take_along_axis(values, hi[..., None], axis=1)
    return f0 + w * (f1 - f0)


class _Merged(NamedTuple):
    times_s: NDArrayFloat  # (N, m) plain mean time of each group, ascending, real entries first; padding 0
    coord_times_s: NDArrayFloat  # (N, m, C) per-coordinate weighted centroid time (see _merge_close)
    values: NDArrayFloat  # (N, m, C); padding 0
    variances: NDArrayFloat  # (N, m, C); padding 1
    n_valid: NDArrayInt  # (N,) real entries per node


def _merge_close(times_s: NDArrayFloat, values: NDArrayFloat, variances: NDArrayFloat, mask: NDArrayBool, tol_s: float, plain: bool) -> _Merged:
    """Sort each node's real samples by time and merge runs of samples less than tol_s apart (a run
    is cut into windows of tol_s so that a group never spans more than tol_s).

    IVW merge (plain=False): a group becomes one sample with value sum(y / v) / sum(1 / v), variance
    1 / sum(1 / v), at the precision-weighted centroid time (per coordinate). For samples at one time
    this is exact for a GP: the product of the group's Gaussian likelihoods equals the merged one up
    to a factor that depends on neither f nor the hyperparameters, so posterior and LML optimum are
    unchanged. For times spread by at most tau the error is second order, O((tau / l)^2), because a
    locally linear f is reproduced exactly at the weighted centroid.
    Plain merge (plain=True): plain means of times, values and variances.
    Output has m = max(1, max groups) columns."""
    n, m, c = values.shape
    if n == 0 or m == 0:
        return _Merged(np.zeros((n, 1)), np.zeros((n, 1, c)), np.zeros((n, 1, c)), np.ones((n, 1, c)), np.zeros(n, dtype=np.int64))
    key = np.where(mask, times_s, np.inf)
    order = np.argsort(key, axis=1, kind="stable")
    ts = np.take_along_axis(key, order, axis=1)
    ms = np.take_along_axis(mask, order, axis=1)
    ys = np.take_along_axis(values, order[..., None], axis=1)
    vs = np.take_along_axis(variances, order[..., None], axis=1)
    tsf = np.where(ms, ts, 0.0)
    new = np.ones((n, m), dtype=bool)
    new[:, 1:] = ~(ms[:, 1:] & ((tsf[:, 1:] - tsf[:, :-1]) <= tol_s))
    # cut long runs into windows of tol_s measured from the run's first sample
    run_start = np.take_along_axis(tsf, np.maximum.accumulate(np.where(new, np.arange(m)[None, :], 0), axis=1), axis=1)
    window = np.floor((tsf - run_start) / tol_s)
    new[:, 1:] |= window[:, 1:] != window[:, :-1]
    gid = np.cumsum(new, axis=1) - 1
    n_groups = (new & ms).sum(axis=1)
    m_out = max(1, int(n_groups.max()))
    flat = (np.arange(n)[:, None] * m_out + gid)[ms]
    size = n * m_out
    counts = np.bincount(flat, minlength=size).astype(np.float64)
    filled = (counts > 0).reshape(n, m_out)
    safe = np.maximum(counts, 1.0)
    t_real, y_real, v_real = ts[ms], ys[ms], vs[ms]
    t_out = np.where(filled, (np.bincount(flat, weights=t_real, minlength=size) / safe).reshape(n, m_out), 0.0)
    ct_out, y_out, v_out = np.zeros((n, m_out, c)), np.zeros((n, m_out, c)), np.ones((n, m_out, c))
    for j in range(c):
        if plain:
            w = np.ones_like(t_real)
        else:
            w = 1.0 / v_real[:, j]
        sum_w = np.bincount(flat, weights=w, minlength=size)
        sum_w = np.where(sum_w > 0.0, sum_w, 1.0)
        ct_j = np.bincount(flat, weights=w * t_real, minlength=size) / sum_w
        y_j = np.bincount(flat, weights=w * y_real[:, j], minlength=size) / sum_w
        v_j = np.bincount(flat, weights=v_real[:, j], minlength=size) / safe if plain else 1.0 / sum_w
        ct_out[..., j] = np.where(filled, ct_j.reshape(n, m_out), 0.0)
        y_out[..., j] = np.where(filled, y_j.reshape(n, m_out), 0.0)
        v_out[..., j] = np.where(filled, v_j.reshape(n, m_out), 1.0)
    return _Merged(t_out, ct_out, y_out, v_out, n_groups)


# --------------------------------------------------------------------------------------------
# GP core, batched: a leading batch axis B (nodes x coordinates); padded entries are masked out
# --------------------------------------------------------------------------------------------


def se_kernel(times_a_s: NDArrayFloat, times_b_s: NDArrayFloat, sf2: NDArrayFloat | float, length_s: NDArrayFloat | float) -> NDArrayFloat:
    """Squared-exponential kernel sf2 * exp(-(a - b)^2 / (2 l^2)).

    times_a_s (..., A), times_b_s (..., B), sf2 and length_s broadcastable to the batch shape (...)
    -> (..., A, B)."""
    ta, tb = np.asarray(times_a_s, dtype=np.float64), np.asarray(times_b_s, dtype=np.float64)
    sf2_a, l_a = np.asarray(sf2, dtype=np.float64), np.asarray(length_s, dtype=np.float64)
    d2 = (ta[..., :, None] - tb[..., None, :]) ** 2
    return sf2_a[..., None, None] * np.exp(-0.5 * d2 / l_a[..., None, None] ** 2)


def _tri_inv_lower(lower: NDArrayFloat) -> NDArrayFloat:
    """Inverse of a batch (B, m, m) of lower-triangular matrices by forward substitution, one row
    per step (numpy's batched inv is several times slower for the small m seen here)."""
    b, m, _ = lower.shape
    out = np.zeros_like(lower)
    inv_diag = 1.0 / np.diagonal(lower, axis1=1, axis2=2)
    out[:, 0, 0] = inv_diag[:, 0]
    for i in range(1, m):
        out[:, i, :i] = -(lower[:, i, None, :i] @ out[:, :i, :i])[:, 0, :] * inv_diag[:, i, None]
        out[:, i, i] = inv_diag[:, i]
    return out


class _Problem(NamedTuple):
    """A batch of B scalar GP regressions with m (padded) observations each."""

    times_s: NDArrayFloat  # (B, m)
    y: NDArrayFloat  # (B, m) targets, 0 at padding
    noise: NDArrayFloat  # (B, m) observation variances, 1 at padding
    maskf: NDArrayFloat  # (B, m) 1.0 for real entries
    d2: NDArrayFloat  # (B, m, m) squared time differences
    n_real: NDArrayFloat  # (B,)

    def take(self, idx: NDArrayFloat) -> _Problem:
        return _Problem(*(a[idx] for a in self))


def _make_problem(times_s: NDArrayFloat, y: NDArrayFloat, noise: NDArrayFloat, maskf: NDArrayFloat) -> _Problem:
    y = np.where(maskf > 0, y, 0.0)
    noise = np.where(maskf > 0, noise, 1.0)
    d2 = (times_s[:, :, None] - times_s[:, None, :]) ** 2
    return _Problem(times_s, y, noise, maskf, d2, maskf.sum(axis=1))


class _Eval(NamedTuple):
    lml: NDArrayFloat  # (B,)
    grad: NDArrayFloat  # (B, 2) d lml / d (log l, log sf2)
    hess: NDArrayFloat  # (B, 2, 2)
    cinv: NDArrayFloat  # (B, m, m) (K + noise)^-1
    alpha: NDArrayFloat  # (B, m) (K + noise)^-1 y


def _evaluate(prob: _Problem, log_params: NDArrayFloat, jitter_rel: float, hessian: bool = True) -> _Eval:
    """LML, analytic gradient and Hessian in (log l, log sf2) for a batch.

    With C = K + Sigma, dC/dlog sf2 = K and dC/dlog l = K * S where S = (t - t')^2 / l^2, the usual
    identities give g_i = a^T C_i a / 2 - tr(C^-1 C_i) / 2 and
    H_ij = -a^T C_i C^-1 C_j a + a^T C_ij a / 2 + tr(C^-1 C_i C^-1 C_j) / 2 - tr(C^-1 C_ij) / 2.
    Padded entries have unit diagonal and no coupling, so they add nothing to any term."""
    sf2 = np.exp(log_params[:, 1])
    s = prob.d2 * np.exp(-2.0 * log_params[:, 0])[:, None, None]
    mm = prob.maskf[:, :, None] * prob.maskf[:, None, :]
    k = np.exp(-0.5 * s) * mm
    diag = np.arange(k.shape[1])
    k[:, diag, diag] += jitter_rel * prob.maskf
    k *= sf2[:, None, None]
    c = k.copy()
    c[:, diag, diag] += prob.noise
    try:
        chol = np.linalg.cholesky(c)
    except np.linalg.LinAlgError:  # should not happen with the jitter; a larger one as last resort
        c[:, diag, diag] += 1e-6 * sf2[:, None] * prob.maskf
        chol = np.linalg.cholesky(c)
    linv = _tri_inv_lower(chol)
    cinv = np.swapaxes(linv, 1, 2) @ linv
    alpha = np.einsum("bij,bj->bi", cinv, prob.y)
    logdet = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
    lml = -0.5 * np.einsum("bi,bi->b", prob.y, alpha) - 0.5 * logdet - _HALF_LOG_2PI * prob.n_real
    ku = k * s
    vw = np.einsum("bij,bj->bi", k, alpha)
    vu = np.einsum("bij,bj->bi", ku, alpha)
    a_kw_a = np.einsum("bi,bi->b", alpha, vw)
    a_ku_a = np.einsum("bi,bi->b", alpha, vu)
    tr_w = np.einsum("bij,bij->b", cinv, k)
    tr_u = np.einsum("bij,bij->b", cinv, ku)
    grad = np.stack([0.5 * a_ku_a - 0.5 * tr_u, 0.5 * a_kw_a - 0.5 * tr_w], axis=1)
    hess = np.zeros((grad.shape[0], 2, 2))
    if hessian:
        kuu = ku * (s - 2.0)
        # C^-1 K = I - C^-1 Sigma: no product needed for the sf2 direction
        pw = -cinv * prob.noise[:, None, :]
        pw[:, diag, diag] += 1.0
        pu = cinv @ ku
        cvw = np.einsum("bij,bj->bi", cinv, vw)
        cvu = np.einsum("bij,bj->bi", cinv, vu)
        tr_ww = np.einsum("bij,bji->b", pw, pw)
        tr_wu = np.einsum("bij,bji->b", pw, pu)
        tr_uu = np.einsum("bij,bji->b", pu, pu)
        a_kuu_a = np.einsum("bi,bij,bj->b", alpha, kuu, alpha)
        tr_kuu = np.einsum("bij,bij->b", cinv, kuu)
        h_ww = -np.einsum("bi,bi->b", vw, cvw) + 0.5 * a_kw_a + 0.5 * tr_ww - 0.5 * tr_w
        h_wu = -np.einsum("bi,bi->b", vw, cvu) + 0.5 * a_ku_a + 0.5 * tr_wu - 0.5 * tr_u
        h_uu = -np.einsum("bi,bi->b", vu, cvu) + 0.5 * a_kuu_a + 0.5 * tr_uu - 0.5 * tr_kuu
        hess[:, 0, 0], hess[:, 0, 1], hess[:, 1, 0], hess[:, 1, 1] = h_uu, h_wu, h_wu, h_ww
    return _Eval(lml, grad, hess, cinv, alpha)


def _posterior(prob: _Problem, log_params: NDArrayFloat, cinv: NDArrayFloat, alpha: NDArrayFloat, query_times_s: NDArrayFloat) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Posterior mean and variance of the latent f at query_times_s (H,) -> (B, H) each."""
    sf2 = np.exp(log_params[:, 1])
    inv_l2 = np.exp(-2.0 * log_params[:, 0])
    dq = query_times_s[None, :, None] - prob.times_s[:, None, :]
    kq = sf2[:, None, None] * np.exp(-0.5 * dq * dq * inv_l2[:, None, None]) * prob.maskf[:, None, :]
    mean = np.einsum("bhm,bm->bh", kq, alpha)
    var = sf2[:, None] - np.einsum("bhm,bhm->bh", kq @ cinv, kq)
    return mean, np.maximum(var, _MIN_VAR_RATIO * sf2[:, None])


def _batch_inputs(times_obs_s: NDArrayFloat, y_obs: NDArrayFloat, noise_var: NDArrayFloat, mask: NDArrayBool | None) -> tuple[_Problem, tuple[int, ...]]:
    t, y, v = (np.asarray(a, dtype=np.float64) for a in (times_obs_s, y_obs, noise_var))
    if not t.shape == y.shape == v.shape or t.ndim < 1:
        raise ValueError(f"times_obs_s, y_obs and noise_var must share one shape (..., M), got {t.shape}, {y.shape}, {v.shape}")
    mk = np.ones(t.shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if mk.shape != t.shape:
        raise ValueError(f"mask must have the shape of times_obs_s {t.shape}, got {mk.shape}")
    if np.any(v[mk] <= 0.0):
        raise ValueError("noise_var must be > 0 for every real observation")
    batch = t.shape[:-1]
    m = t.shape[-1]
    prob = _make_problem(t.reshape(-1, m), y.reshape(-1, m), v.reshape(-1, m), mk.reshape(-1, m).astype(np.float64))
    return prob, batch


def gp_posterior(
    times_obs_s: NDArrayFloat,
    y_obs: NDArrayFloat,
    noise_var: NDArrayFloat,
    times_query_s: NDArrayFloat,
    sf2: NDArrayFloat | float,
    length_s: NDArrayFloat | float,
    mask: NDArrayBool | None = None,
    jitter_rel: float = JITTER_REL,
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """GP posterior of the latent function at fixed hyperparameters.

    times_obs_s, y_obs, noise_var, mask: (..., M) observations (mask: which are real, default all);
    times_query_s: (H,) common query times; sf2, length_s: scalars or (...) per batch entry.
    Returns the posterior mean and variance, (..., H) each:
    mean = K*^T (K + Sigma)^-1 y, var = sf2 - diag(K*^T (K + Sigma)^-1 K*), with Sigma = diag(noise_var)
    (+ jitter_rel * sf2 on each observation)."""
    prob, batch = _batch_inputs(times_obs_s, y_obs, noise_var, mask)
    tq = np.asarray(times_query_s, dtype=np.float64).reshape(-1)
    b = prob.y.shape[0]
    log_params = np.stack([np.broadcast_to(np.log(length_s), batch).reshape(b), np.broadcast_to(np.log(sf2), batch).reshape(b)], axis=1)
    ev = _evaluate(prob, log_params, jitter_rel, hessian=False)
    mean, var = _posterior(prob, log_params, ev.cinv, ev.alpha, tq)
    return mean.reshape(*batch, tq.size), var.reshape(*batch, tq.size)


def log_marginal_likelihood(
    times_obs_s: NDArrayFloat,
    y_obs: NDArrayFloat,
    noise_var: NDArrayFloat,
    log_length_s: NDArrayFloat | float,
    log_sf2: NDArrayFloat | float,
    mask: NDArrayBool | None = None,
    jitter_rel: float = JITTER_REL,
) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """log p(y | t, l, sf2) = -y^T C^-1 y / 2 - log|C| / 2 - n log(2 pi) / 2, C = K + Sigma.

    Inputs (..., M) as in `gp_posterior`; log_length_s, log_sf2 scalars or (...).
    Returns lml (...), its gradient (..., 2) and Hessian (..., 2, 2) with respect to
    (log l, log sf2), in that order."""
    prob, batch = _batch_inputs(times_obs_s, y_obs, noise_var, mask)
    b = prob.y.shape[0]
    log_params = np.stack([np.broadcast_to(log_length_s, batch).reshape(b), np.broadcast_to(log_sf2, batch).reshape(b)], axis=1).astype(np.float64)
    ev = _evaluate(prob, log_params, jitter_rel, hessian=True)
    return ev.lml.reshape(batch), ev.grad.reshape(*batch, 2), ev.hess.reshape(*batch, 2, 2)


# --------------------------------------------------------------------------------------------
# Hyperparameter optimization
# --------------------------------------------------------------------------------------------


def _second_moment(prob: _Problem) -> NDArrayFloat:
    """(B,) mean of y^2 over the real entries (the zero-mean prior's natural sf2 scale)."""
    return np.clip((prob.y**2).sum(axis=1) / np.maximum(prob.n_real, 1.0), SF2_BOUNDS[0], SF2_BOUNDS[1])


def _grid_starts(prob: _Problem, jitter_rel: float, n_starts: int) -> NDArrayFloat:
    """Starting points (B, n_starts, 2) in (log l, log sf2) from a coarse grid of LML values.

    The grid is _GRID_LENGTHS_S x (_GRID_SF2_FACTORS * mean y^2); per length the best sf2 gives a
    profile over l, whose local maxima (best first, then the best remaining lengths) are the starts,
    so that separate modes of the LML each get a Newton run. All grid points are factorized in one
    batched Cholesky of the bordered matrix [[C, y], [y^T, c]]: its last row holds L^-1 y, so the
    factor gives both log|C| and y^T C^-1 y."""
    b, m = prob.y.shape
    log_l = np.log(np.asarray(_GRID_LENGTHS_S))
    log_sf2 = np.clip(np.log(_second_moment(prob))[:, None] + np.log(np.asarray(_GRID_SF2_FACTORS))[None, :], _LOG_LO[1], _LOG_HI[1])
    nl, ns = log_l.size, log_sf2.shape[1]
    mm = prob.maskf[:, :, None] * prob.maskf[:, None, :]
    r = np.exp(-0.5 * prob.d2[:, None] * np.exp(-2.0 * log_l)[None, :, None, None]) * mm[:, None]  # (B, nl, m, m)
    diag = np.arange(m)
    r[..., diag, diag] += jitter_rel * prob.maskf[:, None, :]
    aug = np.empty((b, nl, ns, m + 1, m + 1))
    aug[..., :m, :m] = np.exp(log_sf2)[:, None, :, None, None] * r[:, :, None]
    aug[..., diag, diag] += prob.noise[:, None, None, :]
    aug[..., :m, m] = prob.y[:, None, None, :]
    aug[..., m, :m] = prob.y[:, None, None, :]
    # any corner above y^T C^-1 y <= |y|^2 / min(noise) keeps the bordered matrix positive definite
    aug[..., m, m] = ((prob.y**2).sum(axis=1) / prob.noise.min(axis=1) + 1.0)[:, None, None]
    chol = np.linalg.cholesky(aug)
    logdet = 2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)[..., :m]).sum(axis=-1)
    quad = (chol[..., m, :m] ** 2).sum(axis=-1)
    lml = -0.5 * quad - 0.5 * logdet  # (B, nl, ns)
    best_s = np.argmax(lml, axis=2)
    profile = np.take_along_axis(lml, best_s[..., None], axis=2)[..., 0]  # (B, nl)
    padded = np.pad(profile, ((0, 0), (1, 1)), constant_values=-np.inf)
    peak = (profile >= padded[:, :-2]) & (profile >= padded[:, 2:])
    rank = np.argsort(-(profile + np.where(peak, 1e300, 0.0)), axis=1, kind="stable")[:, :n_starts]
    rows = np.arange(b)[:, None]
    return np.stack([log_l[rank], log_sf2[rows, best_s[rows, rank]]], axis=2)


def _newton_direction(log_params: NDArrayFloat, grad: NDArrayFloat, hess: NDArrayFloat, max_step: float) -> NDArrayFloat:
    """Projected, regularized Newton ascent step (B, 2) within the log-parameter box.

    Coordinates at a bound whose gradient points outwards are frozen; the 2x2 Hessian of the rest is
    shifted to be negative definite (Levenberg style) and the step length is capped."""
    eps = 1e-12
    frozen = ((log_params <= _LOG_LO + eps) & (grad < 0.0)) | ((log_params >= _LOG_HI - eps) & (grad > 0.0))
    free = ~frozen
    g = np.where(free, grad, 0.0)
    a = np.where(free[:, 0], hess[:, 0, 0], -1.0)
    c = np.where(free[:, 1], hess[:, 1, 1], -1.0)
    b = np.where(free[:, 0] & free[:, 1], hess[:, 0, 1], 0.0)
    lam_max = 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b)
    margin = 1e-3 * (np.abs(a) + np.abs(c)) + 1e-9
    shift = np.maximum(lam_max + margin, 0.0)
    a, c = a - shift, c - shift
    det = a * c - b * b
    step = np.stack([-(c * g[:, 0] - b * g[:, 1]) / det, -(a * g[:, 1] - b * g[:, 0]) / det], axis=1)
    norm = np.sqrt((step**2).sum(axis=1))
    step *= np.minimum(1.0, max_step / np.maximum(norm, 1e-300))[:, None]
    return step


def _maximize_newton(
    prob: _Problem, start: NDArrayFloat, jitter_rel: float, max_iter: int, step_tol: float
) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """Batched projected Newton ascent of the LML from start (B, 2), with step halving on failure.

    An entry stops when its Newton step is below step_tol in every log-parameter (quadratic
    convergence: the remaining error is about that step) or after max_iter steps. Returns the
    log-parameters (B, 2), their LML (B,) and the matching C^-1 (B, m, m) and alpha (B, m)."""
    theta = np.clip(start, _LOG_LO, _LOG_HI)
    ev = _evaluate(prob, theta, jitter_rel)
    lml, grad, hess, cinv, alpha = ev.lml.copy(), ev.grad.copy(), ev.hess.copy(), ev.cinv.copy(), ev.alpha.copy()
    scale = np.ones(theta.shape[0])
    active = np.arange(theta.shape[0])
    for _ in range(max_iter):
        step = _newton_direction(theta[active], grad[active], hess[active], max_step=2.0)
        done = (np.abs(step).max(axis=1) < step_tol) | (scale[active] < 1e-4)
        active, step = active[~done], step[~done]
        if active.size == 0:
            break
        trial = np.clip(theta[active] + step * scale[active, None], _LOG_LO, _LOG_HI)
        ev = _evaluate(prob.take(active), trial, jitter_rel)
        ok = ev.lml >= lml[active] - 1e-12 * (1.0 + np.abs(lml[active]))
        acc, sel = active[ok], np.flatnonzero(ok)
        theta[acc], lml[acc], grad[acc], hess[acc] = trial[sel], ev.lml[sel], ev.grad[sel], ev.hess[sel]
        cinv[acc], alpha[acc] = ev.cinv[sel], ev.alpha[sel]
        scale[acc] = 1.0
        scale[active[~ok]] *= 0.25
    return theta, lml, cinv, alpha


def _lml_single(log_params: NDArrayFloat, t: NDArrayFloat, y: NDArrayFloat, noise: NDArrayFloat, jitter_rel: float) -> tuple[float, NDArrayFloat]:
    """Negative LML and its gradient for one scalar GP (scipy, unbatched): the reference path."""
    length, sf2 = math.exp(log_params[0]), math.exp(log_params[1])
    s = (t[:, None] - t[None, :]) ** 2 / length**2
    k = sf2 * (np.exp(-0.5 * s) + jitter_rel * np.eye(t.size))
    factor = scipy.linalg.cho_factor(k + np.diag(noise), lower=True)
    alpha = scipy.linalg.cho_solve(factor, y)
    cinv = scipy.linalg.cho_solve(factor, np.eye(t.size))
    logdet = 2.0 * np.log(np.diag(factor[0])).sum()
    lml = -0.5 * y @ alpha - 0.5 * logdet - _HALF_LOG_2PI * t.size
    ku = k * s
    grad = np.array([0.5 * alpha @ ku @ alpha - 0.5 * np.sum(cinv * ku), 0.5 * alpha @ k @ alpha - 0.5 * np.sum(cinv * k)])
    return -lml, -grad


def _maximize_exact(t: NDArrayFloat, y: NDArrayFloat, noise: NDArrayFloat, jitter_rel: float) -> NDArrayFloat:
    """Paper's procedure for one (node, coordinate): L-BFGS-B from a few deterministic starts, best LML."""
    if t.size == 0:
        return np.array([0.0, _LOG_LO[1]])
    log_sf2 = float(np.clip(np.log(max(float(np.mean(y**2)), SF2_BOUNDS[0])), _LOG_LO[1], _LOG_HI[1]))
    best_x, best_f = None, np.inf
    for length in _EXACT_START_LENGTHS_S:
        res = scipy.optimize.minimize(
            _lml_single,
            np.array([math.log(length), log_sf2]),
            args=(t, y, noise, jitter_rel),
            jac=True,
            method="L-BFGS-B",
            bounds=list(zip(_LOG_LO, _LOG_HI)),
            options={"ftol": 1e-13, "gtol": 1e-9, "maxiter": 300},
        )
        if res.fun < best_f:
            best_x, best_f = res.x, float(res.fun)
    assert best_x is not None
    return np.clip(best_x, _LOG_LO, _LOG_HI)


# --------------------------------------------------------------------------------------------
# Fusers
# --------------------------------------------------------------------------------------------


def _empty(h: int) -> tuple[NDArrayFloat, NDArrayFloat]:
    return np.zeros((0, h, 2)), np.ones((0, h, 2))


def _normalize(pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """Category S normalization per node and coordinate over the real samples.

    Returns normalized values (N, M, 2), rescaled variances (N, M, 2), mu (N, 2), std (N, 2)."""
    w = pooled.mask[..., None].astype(np.float64)
    count = np.maximum(w.sum(axis=1), 1.0)
    mu = (pooled.mean_xy_m * w).sum(axis=1) / count
    centered = (pooled.mean_xy_m - mu[:, None, :]) * w
    std = np.maximum(np.sqrt((centered**2).sum(axis=1) / count), STD_FLOOR_M)
    return centered / std[:, None, :], pooled.var_xy_m2 / std[:, None, :] ** 2, mu, std


class GPFuser:
    """GP late fusion (paper). exact=False is "gp", exact=True is "gp-exact".

    "gp-exact": for every node and coordinate, L-BFGS-B (analytic gradient, starts l in {0.3, 1.5, 6} s
    with sf2 = mean residual^2) on the raw pooled samples, at every call, no cache.

    "gp": the same model and optimum, batched over nodes x coordinates:
    1. samples closer in time than COINCIDENT_TOL_S are merged by inverse-variance weighting, which is
       exact for the GP (shares from peers that tick on the same clock land on the same times);
    2. the padded batch (padding: unit diagonal, no coupling, zero target) is optimized by projected
       Newton ascent on (log l, log sf2) with analytic gradient and Hessian from batched Cholesky;
    3. a node starts from its cached optimum of the previous call (per node key and category), or,
       when new, from the best point of a coarse 5 x 3 (l, sf2) grid evaluated in one batched call.

    Fused variances: L (fuse_local) returns ego_var * (posterior variance of the correction / sf2),
    the ego's variance scaled by the fraction of residual uncertainty left once the shares are
    conditioned on (<= ego_var; = ego_var where no share informs). S (fuse_shared) returns the
    de-normalized posterior variance of the latent trajectory.

    After each call, `last_log_params` holds the chosen (N, 2, 2) hyperparameters
    [node, coordinate x/y, (log l_s, log sf2)] in the working units (m^2 for L, normalized for S).
    """

    def __init__(
        self, exact: bool = False, jitter_rel: float = JITTER_REL, step_tol: float = 1e-5, max_iter: int = 30, merge_tol_s: float = MERGE_TOL_S
    ) -> None:
        if merge_tol_s <= 0.0:
            raise ValueError(f"merge_tol_s must be > 0, got {merge_tol_s}")
        self.exact = exact
        self.merge_tol_s = merge_tol_s
        self.name = "gp-exact" if exact else "gp"
        self.jitter_rel = jitter_rel
        self.step_tol = step_tol
        self.max_iter = max_iter
        self.last_log_params: NDArrayFloat = np.zeros((0, 2, 2))
        self._cache: dict[str, dict[Hashable, NDArrayFloat]] = {"local": {}, "shared": {}}

    def cached_node_keys(self) -> frozenset[Hashable]:
        """Node keys that currently hold a warm start (either category)."""
        return frozenset(self._cache["local"]) | frozenset(self._cache["shared"])

    def forget(self, live_keys: Collection[Hashable]) -> None:
        live = set(live_keys)
        for cache in self._cache.values():
            for key in [k for k in cache if k not in live]:
                del cache[key]

    def fuse_local(
        self,
        node_keys: Sequence[Hashable],
        query_times_s: NDArrayFloat,
        ego_mean_xy_m: NDArrayFloat,
        ego_var_xy_m2: NDArrayFloat,
        pooled: PooledSamples,
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        """Residual correction: (N, H, 2) fused mean = ego + E[correction], fused variance =
        ego_var * Var[correction] / sf2 (see class docstring)."""
        tq = _check_query(query_times_s)
        _check_common(node_keys, pooled)
        n, h = pooled.n_nodes, tq.size
        ego_mean = _check_ego("ego_mean_xy_m", ego_mean_xy_m, (n, h, 2), positive=False)
        ego_var = _check_ego("ego_var_xy_m2", ego_var_xy_m2, (n, h, 2), positive=True)
        if n == 0:
            self.last_log_params = np.zeros((0, 2, 2))
            return _empty(h)
        residual = pooled.mean_xy_m - _interp_on_query(tq, ego_mean, pooled.times_s)
        corr, corr_var, sf2 = self._fit_predict("local", node_keys, pooled.times_s, residual, pooled.var_xy_m2, pooled.mask, tq)
        ratio = np.clip(corr_var / sf2[:, None, :], _MIN_VAR_RATIO, 1.0)
        return ego_mean + corr, ego_var * ratio

    def fuse_shared(self, node_keys: Sequence[Hashable], query_times_s: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
        """Normalized GP on the pool: (N, H, 2) de-normalized posterior mean and variance."""
        tq = _check_query(query_times_s)
        _check_common(node_keys, pooled)
        if pooled.n_nodes == 0:
            self.last_log_params = np.zeros((0, 2, 2))
            return _empty(tq.size)
        _check_shared_nonempty(pooled)
        y, noise, mu, std = _normalize(pooled)
        mean_n, var_n, _ = self._fit_predict("shared", node_keys, pooled.times_s, y, noise, pooled.mask, tq)
        return mean_n * std[:, None, :] + mu[:, None, :], var_n * std[:, None, :] ** 2

    def _fit_predict(
        self,
        category: str,
        node_keys: Sequence[Hashable],
        times_s: NDArrayFloat,
        y: NDArrayFloat,
        noise: NDArrayFloat,
        mask: NDArrayBool,
        tq: NDArrayFloat,
    ) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """Fit and predict the (N, 2) scalar GPs: posterior mean and variance (N, H, 2) and sf2 (N, 2)."""
        if self.exact:
            return self._fit_predict_exact(times_s, y, noise, mask, tq)
        n = times_s.shape[0]
        merged = _merge_close(times_s, y, noise, mask, self.merge_tol_s, plain=False)
        m = merged.times_s.shape[1]
        maskf = (np.arange(m)[None, :] < merged.n_valid[:, None]).astype(np.float64)
        # batch entry b = 2 * node + coordinate
        prob = _make_problem(
            merged.coord_times_s.transpose(0, 2, 1).reshape(2 * n, m),
            merged.values.transpose(0, 2, 1).reshape(2 * n, m),
            merged.variances.transpose(0, 2, 1).reshape(2 * n, m),
            np.repeat(maskf, 2, axis=0),
        )
        cache = self._cache[category]
        start = np.empty((n, 2, 2))
        cold = np.zeros(n, dtype=bool)
        for i, key in enumerate(node_keys):
            hit = cache.get(key)
            if hit is None:
                cold[i] = True
            else:
                start[i] = hit
        start = start.reshape(2 * n, 2)
        rows = np.arange(2 * n)
        if cold.any():
            # new nodes: one Newton run per grid start, all in the same batch; the best LML wins
            cold_b = np.flatnonzero(np.repeat(cold, 2))
            starts = _grid_starts(prob.take(cold_b), self.jitter_rel, _N_COLD_STARTS)
            rows = np.concatenate([np.flatnonzero(~np.repeat(cold, 2)), np.repeat(cold_b, _N_COLD_STARTS)])
            start = np.concatenate([start[~np.repeat(cold, 2)], starts.reshape(-1, 2)])
            theta, lml, cinv, alpha = _maximize_newton(prob.take(rows), start, self.jitter_rel, self.max_iter, self.step_tol)
            order = np.lexsort((-lml, rows))
            first = order[np.r_[True, rows[order][1:] != rows[order][:-1]]]
            theta, cinv, alpha = theta[first], cinv[first], alpha[first]
        else:
            theta, _, cinv, alpha = _maximize_newton(prob, start, self.jitter_rel, self.max_iter, self.step_tol)
        mean, var = _posterior(prob, theta, cinv, alpha, tq)
        per_node = theta.reshape(n, 2, 2)
        for i, key in enumerate(node_keys):
            cache[key] = per_node[i].copy()
        self.last_log_params = per_node.copy()
        sf2 = np.exp(theta[:, 1]).reshape(n, 2)
        return mean.reshape(n, 2, -1).transpose(0, 2, 1), var.reshape(n, 2, -1).transpose(0, 2, 1), sf2

    def _fit_predict_exact(
        self, times_s: NDArrayFloat, y: NDArrayFloat, noise: NDArrayFloat, mask: NDArrayBool, tq: NDArrayFloat
    ) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        n, h = times_s.shape[0], tq.size
        mean, var, params = np.zeros((n, h, 2)), np.zeros((n, h, 2)), np.zeros((n, 2, 2))
        for i in range(n):
            t = times_s[i, mask[i]]
            for j in range(2):
                yj, vj = y[i, mask[i], j], noise[i, mask[i], j]
                theta = _maximize_exact(t, yj, vj, self.jitter_rel)
                params[i, j] = theta
                sf2, length = math.exp(theta[1]), math.exp(theta[0])
                if t.size == 0:
                    mean[i, :, j], var[i, :, j] = 0.0, sf2
                    continue
                k = sf2 * (np.exp(-0.5 * (t[:, None] - t[None, :]) ** 2 / length**2) + self.jitter_rel * np.eye(t.size))
                factor = scipy.linalg.cho_factor(k + np.diag(vj), lower=True)
                kq = sf2 * np.exp(-0.5 * (tq[:, None] - t[None, :]) ** 2 / length**2)
                mean[i, :, j] = kq @ scipy.linalg.cho_solve(factor, yj)
                var[i, :, j] = sf2 - np.sum(kq * scipy.linalg.cho_solve(factor, kq.T).T, axis=1)
        self.last_log_params = params
        var = np.maximum(var, _MIN_VAR_RATIO * np.exp(params[:, None, :, 1]))
        return mean, var, np.exp(params[..., 1])


def _half_steps(tq: NDArrayFloat) -> NDArrayFloat:
    """(H,) half the distance from each query time to its nearest neighbour."""
    if tq.size == 1:
        return np.array([DEFAULT_HALF_STEP_S])
    gaps = np.diff(tq)
    return 0.5 * np.minimum(np.concatenate([gaps[:1], gaps]), np.concatenate([gaps, gaps[-1:]]))


def _assign_to_query(tq: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayBool]:
    """Nearest query index (N, M) of each pooled sample and whether it lies within half a step of it."""
    hi = np.clip(np.searchsorted(tq, pooled.times_s), 0, tq.size - 1)
    lo = np.maximum(hi - 1, 0)
    nearest = np.where(np.abs(pooled.times_s - tq[lo]) <= np.abs(pooled.times_s - tq[hi]), lo, hi)
    near = (np.abs(pooled.times_s - tq[nearest]) <= _half_steps(tq)[nearest] + 1e-9) & pooled.mask
    return nearest, near


def _binned_ivw(tq: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Per query time, sums of weights 1/v and of weighted values over the near samples, (N, H, 2) each."""
    nearest, near = _assign_to_query(tq, pooled)
    onehot = ((nearest[..., None] == np.arange(tq.size)) & near[..., None]).astype(np.float64)  # (N, M, H)
    w = 1.0 / np.where(pooled.mask[..., None], pooled.var_xy_m2, 1.0)
    return np.einsum("nmh,nmc->nhc", onehot, w), np.einsum("nmh,nmc->nhc", onehot, w * pooled.mean_xy_m)


class IVWFuser:
    """Baseline: inverse-variance weighting per query time, no GP.

    Each pooled sample counts as one point and goes to its nearest query time if it lies within half
    a query step of it (DEFAULT_HALF_STEP_S when H = 1). Per query time:
    L: mean = (ego / ego_var + sum y / v) / (1 / ego_var + sum 1 / v), var = 1 / (1 / ego_var + sum 1 / v);
       with no near sample that is the ego itself.
    S: mean = sum(y / v) / sum(1 / v), var = 1 / sum(1 / v) over the near samples; a query time with no
       near sample takes the linear interpolation (clamped at the ends) of the per-time IVW means and
       variances of all pooled samples (samples at one time merged by IVW)."""

    name = "ivw"

    def forget(self, live_keys: Collection[Hashable]) -> None:
        """Stateless: nothing to drop."""

    def fuse_local(
        self,
        node_keys: Sequence[Hashable],
        query_times_s: NDArrayFloat,
        ego_mean_xy_m: NDArrayFloat,
        ego_var_xy_m2: NDArrayFloat,
        pooled: PooledSamples,
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        tq = _check_query(query_times_s)
        _check_common(node_keys, pooled)
        n, h = pooled.n_nodes, tq.size
        ego_mean = _check_ego("ego_mean_xy_m", ego_mean_xy_m, (n, h, 2), positive=False)
        ego_var = _check_ego("ego_var_xy_m2", ego_var_xy_m2, (n, h, 2), positive=True)
        if n == 0:
            return _empty(h)
        sum_w, sum_wy = _binned_ivw(tq, pooled)
        precision = 1.0 / ego_var + sum_w
        return (ego_mean / ego_var + sum_wy) / precision, 1.0 / precision

    def fuse_shared(self, node_keys: Sequence[Hashable], query_times_s: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
        tq = _check_query(query_times_s)
        _check_common(node_keys, pooled)
        if pooled.n_nodes == 0:
            return _empty(tq.size)
        _check_shared_nonempty(pooled)
        sum_w, sum_wy = _binned_ivw(tq, pooled)
        merged = _merge_close(pooled.times_s, pooled.mean_xy_m, pooled.var_xy_m2, pooled.mask, COINCIDENT_TOL_S, plain=False)
        fill_mean = _interp_rows(tq, merged.times_s, merged.values, merged.n_valid)
        fill_var = _interp_rows(tq, merged.times_s, merged.variances, merged.n_valid)
        has = sum_w > 0.0
        safe = np.where(has, sum_w, 1.0)
        return np.where(has, sum_wy / safe, fill_mean), np.where(has, 1.0 / safe, fill_var)


class NoFusionFuser:
    """Baseline without fusion.

    L: the ego mean and variance unchanged.
    S: per node, the pooled samples linearly interpolated in time at the query times (clamped at the
       ends), samples at one time replaced by the plain mean of their values and of their variances;
       the variances are interpolated the same way. No weighting, no GP."""

    name = "none"

    def forget(self, live_keys: Collection[Hashable]) -> None:
        """Stateless: nothing to drop."""

    def fuse_local(
        self,
        node_keys: Sequence[Hashable],
        query_times_s: NDArrayFloat,
        ego_mean_xy_m: NDArrayFloat,
        ego_var_xy_m2: NDArrayFloat,
        pooled: PooledSamples,
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        tq = _check_query(query_times_s)
        _check_common(node_keys, pooled)
        n, h = pooled.n_nodes, tq.size
        ego_mean = _check_ego("ego_mean_xy_m", ego_mean_xy_m, (n, h, 2), positive=False)
        ego_var = _check_ego("ego_var_xy_m2", ego_var_xy_m2, (n, h, 2), positive=True)
        return ego_mean.copy(), ego_var.copy()

    def fuse_shared(self, node_keys: Sequence[Hashable], query_times_s: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
        tq = _check_query(query_times_s)
        _check_common(node_keys, pooled)
        if pooled.n_nodes == 0:
            return _empty(tq.size)
        _check_shared_nonempty(pooled)
        merged = _merge_close(pooled.times_s, pooled.mean_xy_m, pooled.var_xy_m2, pooled.mask, COINCIDENT_TOL_S, plain=True)
        return _interp_rows(tq, merged.times_s, merged.values, merged.n_valid), _interp_rows(tq, merged.times_s, merged.variances, merged.n_valid)


def make_fuser(kind: str) -> Fuser:
    """A fresh fuser of the given kind, one of FUSER_KINDS."""
    if kind == "gp":
        return GPFuser(exact=False)
    if kind == "gp-exact":
        return GPFuser(exact=True)
    if kind == "ivw":
        return IVWFuser()
    if kind == "none":
        return NoFusionFuser()
    raise ValueError(f"kind must be one of {FUSER_KINDS}, got {kind!r}")
