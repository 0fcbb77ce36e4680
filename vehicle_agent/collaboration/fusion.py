"""Late fusion of local and shared forecasts by Gaussian-process regression (paper, "Fusion Mechanism").

Model (both GP kinds): per node and per coordinate (x, y) an independent scalar GP in time with a
squared-exponential kernel k(t, t') = sf2 * exp(-(t - t')^2 / (2 l^2)), zero prior mean, and
heteroscedastic diagonal observation noise equal to the per-sample variances the senders shared.
The variances are floored at NOISE_FLOOR (working units) to keep the factorization well conditioned.
The hyperparameters (l, sf2) are chosen at every fusion step by maximizing the log marginal
likelihood (LML) within LENGTH_BOUNDS_S x SF2_BOUNDS, in log-parameters.

- Category L (`fuse_local`): GP on the residuals pooled - ego (ego linearly interpolated at the
  pooled sample times); the posterior mean of the correction is added to the ego forecast.
- Category S (`fuse_shared`): GP on the pooled values normalized per node and coordinate to zero
  mean and unit variance; the posterior is de-normalized.
- `fuse_cycle` does both for one collaboration cycle (the layer calls it exactly once per cycle).

Fusers (`make_fuser`): "gp-exact" is the paper's procedure (scipy L-BFGS-B per node and coordinate,
several starts, no cache) and serves as reference; "gp" is the same model with cached, warm-started
hyperparameters, solved per node by compiled kernels (`gp_kernels`, see `GPFuser`); "ivw" and "none" are
baselines.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection, Hashable, Sequence
from typing import NamedTuple, Protocol

import numpy as np
import scipy.linalg
import scipy.optimize

from vehicle_agent.collaboration import gp_kernels
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

FUSER_KINDS = ("gp", "gp-exact", "ivw", "none")
GP_REFIT_PERIOD_CYCLES = 5  # "gp": warm hyperparameters re-optimized every 5th cycle (0.5 s at 10 Hz)

# the model's constants live in gp_kernels (its compiled kernels read them too)
LENGTH_BOUNDS_S = gp_kernels.LENGTH_BOUNDS_S  # kernel length scale l
SF2_BOUNDS = gp_kernels.SF2_BOUNDS  # kernel signal variance, in the working units (m^2 for L, normalized for S)
NOISE_FLOOR = gp_kernels.NOISE_FLOOR  # smallest observation variance used by the GP, in the working units
STD_FLOOR_M = gp_kernels.STD_FLOOR_M  # Category S normalization: smallest std used to scale a coordinate
COINCIDENT_TOL_S = 1e-6  # samples closer in time than this count as one time (merged; exact for the GP)
DEFAULT_HALF_STEP_S = 0.05  # ivw: half query step when there is a single query time

_LOG_LO = np.array([gp_kernels.LOG_L_LO, gp_kernels.LOG_SF2_LO])
_LOG_HI = np.array([gp_kernels.LOG_L_HI, gp_kernels.LOG_SF2_HI])
_HALF_LOG_2PI = gp_kernels.HALF_LOG_2PI
_MIN_VAR_RATIO = gp_kernels.MIN_VAR_RATIO  # floor of posterior / prior variance, keeps every output variance > 0
_GRID_LENGTHS_S = gp_kernels.GRID_LENGTHS_S
_GRID_SF2_FACTORS = gp_kernels.GRID_SF2_FACTORS
_N_COLD_STARTS = 3
_MAX_BATCH_ELEMENTS = 4_000_000  # cap on the size of one (batch, m, m) work array (32 MB)


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


def _all_finite(arr: NDArrayFloat) -> bool:
    """Whether every entry is finite; one reduction in the common case (a sum of finite values is
    finite unless it overflows, which only then costs the elementwise check)."""
    return bool(np.isfinite(arr.sum())) or bool(np.isfinite(arr).all())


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
            if not _all_finite(arr):
                raise ValueError(f"{name} must be finite everywhere (padding included)")
        # smallest variance over the real samples (padding counts as +inf)
        if var.size and np.min(var, axis=2, initial=np.inf, where=mask[:, :, None]).min() <= 0.0:
            raise ValueError("var_xy_m2 must be > 0 for every real (masked-in) sample")
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "mean_xy_m", mean)
        object.__setattr__(self, "var_xy_m2", var)
        object.__setattr__(self, "mask", mask)

    @classmethod
    def trusted(cls, times_s: NDArrayFloat, mean_xy_m: NDArrayFloat, var_xy_m2: NDArrayFloat, mask: NDArrayBool) -> PooledSamples:
        """Wrap arrays that the caller has already checked (float64 (N, M) / (N, M, 2), bool mask,
        finite, real variances > 0) without validating them again (the collaboration layer's
        gather checks them while it builds them)."""
        pool = object.__new__(cls)
        for name, value in (("times_s", times_s), ("mean_xy_m", mean_xy_m), ("var_xy_m2", var_xy_m2), ("mask", mask)):
            object.__setattr__(pool, name, value)
        return pool

    @property
    def n_nodes(self) -> int:
        return int(self.times_s.shape[0])

    @property
    def n_real(self) -> NDArrayInt:
        """(N,) number of real samples per node."""
        return self.mask.sum(axis=1)

    @classmethod
    def empty(cls) -> PooledSamples:
        """A pool of zero nodes (e.g. for a category without fusion this cycle)."""
        return cls(times_s=np.zeros((0, 0)), mean_xy_m=np.zeros((0, 0, 2)), var_xy_m2=np.ones((0, 0, 2)), mask=np.zeros((0, 0), dtype=bool))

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

    def fuse_cycle(
        self,
        query_times_s: NDArrayFloat,
        local_keys: Sequence[Hashable],
        ego_mean_xy_m: NDArrayFloat,
        ego_var_xy_m2: NDArrayFloat,
        local_pooled: PooledSamples,
        shared_keys: Sequence[Hashable],
        shared_pooled: PooledSamples,
    ) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """One collaboration cycle, called exactly once per cycle (also when both categories are
        empty): Category L nodes (local_keys, N_L, whose KF gate is open; ego_* (N_L, H, 2) on
        query_times_s (H,)) and Category S nodes (shared_keys, N_S). Returns the fused L mean and
        variance (N_L, H, 2) and the fused S mean and variance (N_S, H, 2), as `fuse_local` and
        `fuse_shared` would."""
        ...

    def fuse_local(
        self,
        node_keys: Sequence[Hashable],
        query_times_s: NDArrayFloat,
        ego_mean_xy_m: NDArrayFloat,
        ego_var_xy_m2: NDArrayFloat,
        pooled: PooledSamples,
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        """Category L nodes whose KF gate is open: (N, H, 2) fused mean and variance on query_times_s (H,).
        ego_* are (N, H, 2) on query_times_s. Same as one `fuse_cycle` without Category S nodes."""
        ...

    def fuse_shared(
        self, node_keys: Sequence[Hashable], query_times_s: NDArrayFloat, pooled: PooledSamples
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        """Category S nodes: (N, H, 2) fused mean and variance from the pool alone. Same as one
        `fuse_cycle` without Category L nodes."""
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


def _check_common(node_keys: Sequence[Hashable], pooled: PooledSamples, keys_name: str = "node_keys", pooled_name: str = "pooled") -> None:
    if not isinstance(pooled, PooledSamples):
        raise ValueError(f"{pooled_name} must be a PooledSamples, got {type(pooled).__name__}")
    if len(node_keys) != pooled.n_nodes:
        raise ValueError(f"{keys_name} has {len(node_keys)} entries but {pooled_name} has {pooled.n_nodes} nodes")


def _check_ego(name: str, arr: NDArrayFloat, shape: tuple[int, int, int], positive: bool) -> NDArrayFloat:
    out = np.asarray(arr, dtype=np.float64)
    if out.shape != shape:
        raise ValueError(f"{name} must be (N, H, 2) = {shape}, got shape {out.shape}")
    if not _all_finite(out) or (positive and out.size and out.min() <= 0.0):
        raise ValueError(f"{name} must be finite{' and > 0' if positive else ''}")
    return out


def _check_shared_nonempty(pooled: PooledSamples, pooled_name: str = "pooled") -> None:
    if pooled.n_nodes == 0:
        return
    empty = np.flatnonzero(~pooled.mask.any(axis=1))
    if empty.size:
        raise ValueError(f"{pooled_name} has no real sample for Category S node(s) at index {empty.tolist()}")


def _check_local_inputs(
    node_keys: Sequence[Hashable],
    query_times_s: NDArrayFloat,
    ego_mean_xy_m: NDArrayFloat,
    ego_var_xy_m2: NDArrayFloat,
    pooled: PooledSamples,
    keys_name: str = "node_keys",
    pooled_name: str = "pooled",
) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """Validated query times (H,) and ego mean / variance (N, H, 2) of a fuse_local call."""
    tq = _check_query(query_times_s)
    _check_common(node_keys, pooled, keys_name, pooled_name)
    shape = (pooled.n_nodes, tq.size, 2)
    return tq, _check_ego("ego_mean_xy_m", ego_mean_xy_m, shape, positive=False), _check_ego("ego_var_xy_m2", ego_var_xy_m2, shape, positive=True)


def _check_cycle_inputs(
    query_times_s: NDArrayFloat,
    local_keys: Sequence[Hashable],
    ego_mean_xy_m: NDArrayFloat,
    ego_var_xy_m2: NDArrayFloat,
    local_pooled: PooledSamples,
    shared_keys: Sequence[Hashable],
    shared_pooled: PooledSamples,
) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """Validated query times (H,) and ego mean / variance (N_L, H, 2) of a fuse_cycle call; every
    error names the offending argument."""
    if _cycle_inputs_pass(query_times_s, local_keys, ego_mean_xy_m, ego_var_xy_m2, local_pooled, shared_keys, shared_pooled):
        return query_times_s, ego_mean_xy_m, ego_var_xy_m2
    tq, ego_mean, ego_var = _check_local_inputs(local_keys, query_times_s, ego_mean_xy_m, ego_var_xy_m2, local_pooled, "local_keys", "local_pooled")
    _check_common(shared_keys, shared_pooled, "shared_keys", "shared_pooled")
    _check_shared_nonempty(shared_pooled, "shared_pooled")
    return tq, ego_mean, ego_var


def _cycle_inputs_pass(
    query_times_s: object, local_keys: Sequence[Hashable], ego_mean_xy_m: object, ego_var_xy_m2: object, local_pooled: object,
    shared_keys: Sequence[Hashable], shared_pooled: object,
) -> bool:
    """The checks of `_check_cycle_inputs` in one compiled pass for float64 C-contiguous inputs (the
    layer's, every cycle): True if they all pass; False sends the caller to the full checks, which
    name what failed (a dozen numpy reductions: a sixth of the "gp" cycle)."""
    arrays = (query_times_s, ego_mean_xy_m, ego_var_xy_m2)
    if not all(isinstance(a, np.ndarray) and a.dtype == np.float64 and a.flags.c_contiguous for a in arrays):
        return False
    if not isinstance(local_pooled, PooledSamples) or not isinstance(shared_pooled, PooledSamples):
        return False
    h = query_times_s.shape[0] if query_times_s.ndim == 1 else 0
    n = local_pooled.n_nodes
    if h == 0 or len(local_keys) != n or len(shared_keys) != shared_pooled.n_nodes or ego_mean_xy_m.shape != (n, h, 2) or ego_var_xy_m2.shape != (n, h, 2):
        return False
    return bool(gp_kernels.cycle_inputs_ok(query_times_s, ego_mean_xy_m, ego_var_xy_m2, gp_kernels.kernel_array(shared_pooled.mask, np.bool_)))


# --------------------------------------------------------------------------------------------
# Array helpers (vectorized over nodes)
# --------------------------------------------------------------------------------------------


def _interp_on_query(query_times_s: NDArrayFloat, values: NDArrayFloat, times_s: NDArrayFloat) -> NDArrayFloat:
    """Linear interpolation of (N, H, C) values given on the common grid query_times_s (H,) at
    per-node times (N, M), clamped to the end values outside the grid -> (N, M, C)."""
    n, h, c = values.shape
    if h == 1:
        return np.repeat(values, times_s.shape[1], axis=1)
    hi = np.clip(np.searchsorted(query_times_s, times_s, side="right"), 1, h - 1)
    t0 = query_times_s[hi - 1]
    w = np.clip((times_s - t0) / (query_times_s[hi] - t0), 0.0, 1.0)[..., None]
    flat = (hi + (np.arange(n) * h)[:, None]).ravel()
    rows = values.reshape(n * h, c)
    f0 = np.take(rows, flat - 1, axis=0).reshape(n, -1, c)
    f1 = np.take(rows, flat, axis=0).reshape(n, -1, c)
    return f0 * (1.0 - w) + f1 * w  # exact at both ends of a segment


def _interp_rows(query_times_s: NDArrayFloat, times_s: NDArrayFloat, values: NDArrayFloat, n_valid: NDArrayInt) -> NDArrayFloat:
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
    return f0 * (1.0 - w) + f1 * w  # exact at both ends of a segment


class _Merged(NamedTuple):
    times_s: NDArrayFloat  # (N, m) plain mean time of each group, ascending, real entries first; padding 0
    values: NDArrayFloat  # (N, C, m); padding 0
    variances: NDArrayFloat  # (N, C, m); padding 1
    n_valid: NDArrayInt  # (N,) real entries per node


def _merge_close(
    times_s: NDArrayFloat, values: NDArrayFloat, variances: NDArrayFloat, mask: NDArrayBool, tol_s: float, plain: bool
) -> _Merged:
    """Sort each node's real samples (N, M) / (N, M, C) by time and merge runs of samples less than
    tol_s apart (a run is cut into windows of tol_s so that a group never spans more than tol_s).

    IVW merge (plain=False): a group becomes one sample with value sum(y / v) / sum(1 / v), variance
    1 / sum(1 / v), at the plain mean time of the group. For samples at one time
    this is exact for a GP: the product of the group's Gaussian likelihoods equals the merged one up
    to a factor that depends on neither f nor the hyperparameters, so posterior and LML optimum are
    unchanged. It is not a good approximation for times that merely lie close: two disagreeing
    samples a few milliseconds apart tell the GP about a steep slope, which merging discards.
    Plain merge (plain=True): plain means of times, values and variances.
    Output has m = max(1, max groups) columns, in (N, C, m) layout."""
    n, m, c = values.shape
    n_real = int(mask.sum())
    if n_real == 0:
        return _Merged(np.zeros((n, 1)), np.zeros((n, c, 1)), np.ones((n, c, 1)), np.zeros(n, dtype=np.int64))
    order = np.argsort(np.where(mask, times_s, np.inf), axis=1, kind="stable")
    flat = (order + (np.arange(n) * m)[:, None]).ravel()
    flat = flat[np.take(mask.ravel(), flat)]  # real samples, node-major, ascending time within a node
    node = flat // m
    t = np.take(times_s.ravel(), flat)
    y = np.take(values.reshape(n * m, c), flat, axis=0)
    v = np.take(variances.reshape(n * m, c), flat, axis=0)
    new = np.ones(n_real, dtype=bool)
    new[1:] = (node[1:] != node[:-1]) | (t[1:] - t[:-1] > tol_s)
    run_start = np.take(t, np.maximum.accumulate(np.where(new, np.arange(n_real), 0)))
    window = np.floor((t - run_start) / tol_s)
    new[1:] |= window[1:] != window[:-1]
    starts = np.flatnonzero(new)
    group_node = np.take(node, starts)
    n_groups = np.bincount(group_node, minlength=n)
    pos = np.arange(starts.size) - (np.cumsum(n_groups) - n_groups)[group_node]
    m_out = max(1, int(n_groups.max()))
    count = np.diff(np.append(starts, n_real)).astype(np.float64)
    t_out = np.zeros((n, m_out))
    t_out.reshape(-1)[group_node * m_out + pos] = np.add.reduceat(t, starts) / count
    y_out, v_out = np.zeros((n, c, m_out)), np.ones((n, c, m_out))
    base = group_node * (c * m_out) + pos
    for j in range(c):
        idx = base + j * m_out
        if plain:
            y_out.reshape(-1)[idx] = np.add.reduceat(y[:, j], starts) / count
            v_out.reshape(-1)[idx] = np.add.reduceat(v[:, j], starts) / count
        else:
            w = 1.0 / v[:, j]
            sum_w = np.add.reduceat(w, starts)
            y_out.reshape(-1)[idx] = np.add.reduceat(w * y[:, j], starts) / sum_w
            v_out.reshape(-1)[idx] = 1.0 / sum_w
    return _Merged(t_out, y_out, v_out, n_groups)




# --------------------------------------------------------------------------------------------
# GP core, batched: a leading batch axis B (nodes x coordinates); padded entries are masked out
# --------------------------------------------------------------------------------------------

_FAR_D2 = 1e30  # squared time distance given to padded pairs: their kernel value underflows to 0


def se_kernel(times_a_s: NDArrayFloat, times_b_s: NDArrayFloat, sf2: NDArrayFloat | float, length_s: NDArrayFloat | float) -> NDArrayFloat:
    """Squared-exponential kernel sf2 * exp(-(a - b)^2 / (2 l^2)).

    times_a_s (..., A), times_b_s (..., B), sf2 and length_s broadcastable to the batch shape (...)
    -> (..., A, B)."""
    ta, tb = np.asarray(times_a_s, dtype=np.float64), np.asarray(times_b_s, dtype=np.float64)
    sf2_a, l_a = np.asarray(sf2, dtype=np.float64), np.asarray(length_s, dtype=np.float64)
    d2 = (ta[..., :, None] - tb[..., None, :]) ** 2
    return sf2_a[..., None, None] * np.exp(-0.5 * d2 / l_a[..., None, None] ** 2)


class _Problem(NamedTuple):
    """A batch of B scalar GP regressions with m (padded) observations each."""

    times_s: NDArrayFloat  # (B, m)
    y: NDArrayFloat  # (B, m) targets, 0 at padding
    noise: NDArrayFloat  # (B, m) observation variances, 1 at padding
    maskf: NDArrayFloat  # (B, m) 1.0 for real entries
    d2: NDArrayFloat  # (B, m, m) squared time differences, _FAR_D2 (or as large) where either entry is padding
    n_real: NDArrayFloat  # (B,)

    def take(self, idx: NDArrayInt) -> _Problem:
        return _Problem(*(a[idx] for a in self))


def _make_problem(times_s: NDArrayFloat, y: NDArrayFloat, noise: NDArrayFloat, maskf: NDArrayFloat) -> _Problem:
    """Padding gets a zero target, unit noise and no kernel coupling (so C has a unit diagonal
    there): it changes no LML, gradient, Hessian or posterior term."""
    real = maskf > 0
    y = np.where(real, y, 0.0)
    noise = np.where(real, noise, 1.0)
    d2 = np.where(real[:, :, None] & real[:, None, :], (times_s[:, :, None] - times_s[:, None, :]) ** 2, _FAR_D2)
    return _Problem(times_s, y, noise, maskf, d2, maskf.sum(axis=1))


def _query_d2(times_s: NDArrayFloat, maskf: NDArrayFloat, query_times_s: NDArrayFloat) -> NDArrayFloat:
    """(B, H, m) squared distances from the query times to the samples, _FAR_D2 at padding."""
    dq = query_times_s[None, :, None] - times_s[:, None, :]
    dq2 = np.multiply(dq, dq, out=dq)
    dq2 += ((1.0 - maskf) * _FAR_D2)[:, None, :]
    return dq2


def _kernel(d2: NDArrayFloat, log_params: NDArrayFloat) -> tuple[NDArrayFloat, NDArrayFloat]:
    """K = sf2 exp(-S / 2) and S = d2 / l^2 for a batch (B, ..., m) of squared distances."""
    shape = (-1,) + (1,) * (d2.ndim - 1)
    s = d2 * np.exp(-2.0 * log_params[:, 0]).reshape(shape)
    k = np.multiply(s, -0.5)
    k += log_params[:, 1].reshape(shape)
    return np.exp(k, out=k), s


def _tri_inv_lower(lower: NDArrayFloat) -> NDArrayFloat:
    """Inverse of a batch (B, m, m) of lower-triangular matrices by forward substitution, one row
    per step."""
    m = lower.shape[1]
    out = np.zeros_like(lower)
    inv_diag = 1.0 / np.diagonal(lower, axis1=1, axis2=2)
    out[:, 0, 0] = inv_diag[:, 0]
    for i in range(1, m):
        out[:, i, :i] = -(lower[:, i, None, :i] @ out[:, :i, :i])[:, 0, :] * inv_diag[:, i, None]
        out[:, i, i] = inv_diag[:, i]
    return out


def _factor(k: NDArrayFloat, noise: NDArrayFloat, y: NDArrayFloat) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """Cholesky L of C = K + diag(noise) (B, m, m) -> log|C| (B,), z = L^-1 y (B, m), U = L^-T (B, m, m)."""
    m = k.shape[1]
    diag = np.arange(m)
    c = k.copy()
    c[:, diag, diag] += noise
    try:
        chol = np.linalg.cholesky(c)
    except np.linalg.LinAlgError:  # only for absurd inputs (noise ~1e-16 of sf2): add a last-resort jitter
        c[:, diag, diag] += 1e-9 * k[:, diag, diag]
        chol = np.linalg.cholesky(c)
    linv = _tri_inv_lower(np.asarray(chol, dtype=np.float64))
    logdet = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
    return logdet, (linv @ y[:, :, None])[:, :, 0], np.swapaxes(linv, 1, 2)


class _Eval(NamedTuple):
    lml: NDArrayFloat  # (B,)
    grad: NDArrayFloat  # (B, 2) d lml / d (log l, log sf2)
    hess: NDArrayFloat  # (B, 2, 2), zeros unless asked for
    linv_t: NDArrayFloat  # (B, m, m) L^-T for the Cholesky factor L of C = K + Sigma
    alpha: NDArrayFloat  # (B, m) (K + Sigma)^-1 y


def _evaluate(prob: _Problem, log_params: NDArrayFloat, level: int = 2) -> _Eval:
    """LML (level 0), + analytic gradient (level 1), + Hessian (level 2) in (log l, log sf2).

    With C = K + Sigma, C_w = dC/dlog sf2 = K and C_u = dC/dlog l = K * S where S = (t - t')^2 / l^2
    (C_ww = K, C_uw = K * S, C_uu = K * S * (S - 2)), the usual identities give, with a = C^-1 y,
    g_i = a^T C_i a / 2 - tr(C^-1 C_i) / 2 and
    H_ij = -a^T C_i C^-1 C_j a + a^T C_ij a / 2 + tr(C^-1 C_i C^-1 C_j) / 2 - tr(C^-1 C_ij) / 2."""
    k, s = _kernel(prob.d2, log_params)
    logdet, z, u = _factor(k, prob.noise, prob.y)
    alpha = (u @ z[:, :, None])[:, :, 0]
    lml = -0.5 * np.einsum("bi,bi->b", z, z) - 0.5 * logdet - _HALF_LOG_2PI * prob.n_real
    b = lml.size
    hess = np.zeros((b, 2, 2))
    if level == 0:
        return _Eval(lml, np.zeros((b, 2)), hess, u, alpha)
    cinv = u @ np.swapaxes(u, 1, 2)
    n_ks = 3 if level >= 2 else 2
    ks = np.empty((b, n_ks) + k.shape[1:])  # C_w = K, C_u = K S (and K S^2 for C_uu = K S^2 - 2 K S)
    ks[:, 0] = k
    np.multiply(k, s, out=ks[:, 1])
    if level >= 2:
        np.multiply(ks[:, 1], s, out=ks[:, 2])
    v = (ks @ alpha[:, None, :, None])[..., 0]  # (B, n_ks, m): K a, K S a, K S^2 a
    quad = np.einsum("bkm,bm->bk", v, alpha)  # a^T K a, a^T K S a, a^T K S^2 a
    # tr(C^-1 K) = tr(I - C^-1 Sigma) over the real entries; tr(C^-1 K S), tr(C^-1 K S^2) directly
    noise_real = prob.noise * prob.maskf
    tr_w = prob.n_real - np.einsum("bi,bi->b", np.diagonal(cinv, axis1=1, axis2=2), noise_real)
    tr = np.einsum("bij,bkij->bk", cinv, ks[:, 1:])
    grad = np.empty((b, 2))
    grad[:, 0] = 0.5 * (quad[:, 1] - tr[:, 0])
    grad[:, 1] = 0.5 * (quad[:, 0] - tr_w)
    if level >= 2:
        # C^-1 K = I_real - C^-1 Sigma (zero at padding): tr((C^-1 K)^2) without a product
        cs = cinv * noise_real[:, None, :]
        pu = cinv @ ks[:, 1]
        tr_ww = prob.n_real - 2.0 * np.einsum("bii->b", cs) + np.einsum("bij,bji->b", cs, cs)
        tr_wu = tr[:, 0] - np.einsum("bij,bji->b", cs, pu)
        tr_uu = np.einsum("bij,bji->b", pu, pu)
        vcv = np.einsum("bkm,bml->bkl", v[:, :2], cinv @ np.swapaxes(v[:, :2], 1, 2))  # a^T C_i C^-1 C_j a
        hess[:, 1, 1] = -vcv[:, 0, 0] + 0.5 * (quad[:, 0] + tr_ww - tr_w)
        hess[:, 0, 1] = hess[:, 1, 0] = -vcv[:, 0, 1] + 0.5 * (quad[:, 1] + tr_wu - tr[:, 0])
        hess[:, 0, 0] = -vcv[:, 1, 1] + 0.5 * (quad[:, 2] - 2.0 * quad[:, 1] + tr_uu - (tr[:, 1] - 2.0 * tr[:, 0]))
    return _Eval(lml, grad, hess, u, alpha)


def _posterior(
    log_params: NDArrayFloat, linv_t: NDArrayFloat, alpha: NDArrayFloat, query_d2: NDArrayFloat
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Posterior mean and variance of the latent f at the query times, (B, H) each, from the
    factor of `_evaluate` and the (B, H, m) squared query distances of `_query_d2`."""
    kq, _ = _kernel(query_d2, log_params)
    mean = (kq @ alpha[:, :, None])[:, :, 0]
    proj = kq @ linv_t  # rows: (L^-1 k*)^T, so diag(K*^T C^-1 K*) = |row|^2
    sf2 = np.exp(log_params[:, 1])
    var = sf2[:, None] - np.einsum("bhm,bhm->bh", proj, proj)
    return mean, np.maximum(var, _MIN_VAR_RATIO * sf2[:, None])


def _batch_inputs(
    times_obs_s: NDArrayFloat, y_obs: NDArrayFloat, noise_var: NDArrayFloat, mask: NDArrayBool | None
) -> tuple[_Problem, tuple[int, ...]]:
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
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """GP posterior of the latent function at fixed hyperparameters.

    times_obs_s, y_obs, noise_var, mask: (..., M) observations (mask: which are real, default all);
    times_query_s: (H,) common query times; sf2, length_s: scalars or (...) per batch entry.
    Returns the posterior mean and variance, (..., H) each:
    mean = K*^T (K + Sigma)^-1 y, var = sf2 - diag(K*^T (K + Sigma)^-1 K*), Sigma = diag(noise_var)."""
    prob, batch = _batch_inputs(times_obs_s, y_obs, noise_var, mask)
    tq = np.asarray(times_query_s, dtype=np.float64).reshape(-1)
    b = prob.y.shape[0]
    log_params = np.stack([np.broadcast_to(np.log(length_s), batch).reshape(b), np.broadcast_to(np.log(sf2), batch).reshape(b)], axis=1)
    ev = _evaluate(prob, log_params, level=0)
    mean, var = _posterior(log_params, ev.linv_t, ev.alpha, _query_d2(prob.times_s, prob.maskf, tq))
    return mean.reshape(*batch, tq.size), var.reshape(*batch, tq.size)


def log_marginal_likelihood(
    times_obs_s: NDArrayFloat,
    y_obs: NDArrayFloat,
    noise_var: NDArrayFloat,
    log_length_s: NDArrayFloat | float,
    log_sf2: NDArrayFloat | float,
    mask: NDArrayBool | None = None,
) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """log p(y | t, l, sf2) = -y^T C^-1 y / 2 - log|C| / 2 - n log(2 pi) / 2, C = K + diag(noise_var).

    Inputs (..., M) as in `gp_posterior`; log_length_s, log_sf2 scalars or (...).
    Returns lml (...), its gradient (..., 2) and Hessian (..., 2, 2) with respect to
    (log l, log sf2), in that order."""
    prob, batch = _batch_inputs(times_obs_s, y_obs, noise_var, mask)
    b = prob.y.shape[0]
    log_l = np.broadcast_to(np.asarray(log_length_s, dtype=np.float64), batch).reshape(b)
    log_params = np.stack([log_l, np.broadcast_to(np.asarray(log_sf2, dtype=np.float64), batch).reshape(b)], axis=1)
    ev = _evaluate(prob, log_params, level=2)
    return ev.lml.reshape(batch), ev.grad.reshape(*batch, 2), ev.hess.reshape(*batch, 2, 2)


# --------------------------------------------------------------------------------------------
# Hyperparameter optimization
# --------------------------------------------------------------------------------------------


def _second_moment(prob: _Problem) -> NDArrayFloat:
    """(B,) mean of y^2 over the real entries (the zero-mean prior's natural sf2 scale)."""
    return np.clip((prob.y**2).sum(axis=1) / np.maximum(prob.n_real, 1.0), SF2_BOUNDS[0], SF2_BOUNDS[1])


def _bordered_lml(c: NDArrayFloat, y: NDArrayFloat, noise: NDArrayFloat) -> NDArrayFloat:
    """LML up to the constant -n log(2 pi) / 2 from one Cholesky of the bordered matrix
    [[C, y], [y^T, c0]] per entry, whose last row holds L^-1 y: no inverse needed.

    c: (..., m + 1, m + 1) with C = K + Sigma filled in [..., :m, :m] (the border is written here);
    y, noise: (..., m) -> (...)."""
    m = y.shape[-1]
    c[..., :m, m] = y
    c[..., m, :m] = y
    # any corner above y^T C^-1 y <= |y|^2 / min(noise) keeps the bordered matrix positive definite
    c[..., m, m] = (y**2).sum(axis=-1) / noise.min(axis=-1) + 1.0
    chol = np.linalg.cholesky(c)
    logdet = 2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)[..., :m]).sum(axis=-1)
    return -0.5 * (chol[..., m, :m] ** 2).sum(axis=-1) - 0.5 * logdet


def _grid_starts(prob: _Problem, n_starts: int) -> NDArrayFloat:
    """Starting points (B, n_starts, 2), see `_grid_starts_batch`, in chunks that bound the memory."""
    b, m = prob.y.shape
    per = max(1, _MAX_BATCH_ELEMENTS // (len(_GRID_LENGTHS_S) * len(_GRID_SF2_FACTORS) * (m + 1) ** 2))
    if b <= per:
        return _grid_starts_batch(prob, n_starts)
    return np.concatenate([_grid_starts_batch(prob.take(np.arange(lo, min(b, lo + per))), n_starts) for lo in range(0, b, per)])


def _grid_starts_batch(prob: _Problem, n_starts: int) -> NDArrayFloat:
    """Starting points (B, n_starts, 2) in (log l, log sf2) from a coarse grid of LML values.

    The grid is _GRID_LENGTHS_S x (_GRID_SF2_FACTORS * mean y^2); per length the best sf2 gives a
    profile over l, whose local maxima (best first, then the best remaining lengths) are the starts,
    so that separate modes of the LML each get a run of the local optimizer. All grid points are
    factorized in one batched call (`_bordered_lml`)."""
    b, m = prob.y.shape
    log_l = np.log(np.asarray(_GRID_LENGTHS_S))
    log_sf2 = np.clip(np.log(_second_moment(prob))[:, None] + np.log(np.asarray(_GRID_SF2_FACTORS))[None, :], _LOG_LO[1], _LOG_HI[1])
    nl, ns = log_l.size, log_sf2.shape[1]
    r = np.exp(-0.5 * prob.d2[:, None] * np.exp(-2.0 * log_l)[None, :, None, None])  # (B, nl, m, m)
    diag = np.arange(m)
    aug = np.empty((b, nl, ns, m + 1, m + 1))
    aug[..., :m, :m] = np.exp(log_sf2)[:, None, :, None, None] * r[:, :, None]
    aug[..., diag, diag] += prob.noise[:, None, None, :]
    lml = _bordered_lml(aug, prob.y[:, None, None, :], prob.noise[:, None, None, :])  # (B, nl, ns)
    best_s = np.argmax(lml, axis=2)
    profile = np.take_along_axis(lml, best_s[..., None], axis=2)[..., 0]  # (B, nl)
    padded = np.pad(profile, ((0, 0), (1, 1)), constant_values=-np.inf)
    peak = (profile >= padded[:, :-2]) & (profile >= padded[:, 2:])
    # local maxima first (best first), then the remaining lengths by value
    rank = np.lexsort((-profile, ~peak), axis=-1)[:, :n_starts]
    rows = np.arange(b)[:, None]
    return np.stack([log_l[rank], log_sf2[rows, best_s[rows, rank]]], axis=2)


# --------------------------------------------------------------------------------------------
# "gp" shortcut for pools without signal: the optimum at the sf2 bound, in closed form
# --------------------------------------------------------------------------------------------


def _lml_single(log_params: NDArrayFloat, t: NDArrayFloat, y: NDArrayFloat, noise: NDArrayFloat) -> tuple[float, NDArrayFloat]:
    """Negative LML and its gradient for one scalar GP (scipy, unbatched): the reference path."""
    length, sf2 = math.exp(log_params[0]), math.exp(log_params[1])
    s = (t[:, None] - t[None, :]) ** 2 / length**2
    k = sf2 * np.exp(-0.5 * s)
    factor = scipy.linalg.cho_factor(k + np.diag(noise), lower=True)
    alpha = scipy.linalg.cho_solve(factor, y)
    cinv = scipy.linalg.cho_solve(factor, np.eye(t.size))
    logdet = 2.0 * np.log(np.diag(factor[0])).sum()
    lml = -0.5 * y @ alpha - 0.5 * logdet - _HALF_LOG_2PI * t.size
    ku = k * s
    grad = np.array([0.5 * alpha @ ku @ alpha - 0.5 * np.sum(cinv * ku), 0.5 * alpha @ k @ alpha - 0.5 * np.sum(cinv * k)])
    return -lml, -grad


def _maximize_exact(t: NDArrayFloat, y: NDArrayFloat, noise: NDArrayFloat) -> NDArrayFloat:
    """Paper's procedure for one (node, coordinate): L-BFGS-B with analytic gradient from the
    deterministic grid starts (`_grid_starts`), best LML wins. Returns (log l, log sf2)."""
    if t.size == 0:
        return np.array([0.0, _LOG_LO[1]])
    prob = _make_problem(t[None, :], y[None, :], noise[None, :], np.ones((1, t.size)))
    best_x, best_f = None, np.inf
    for start in _grid_starts(prob, _N_COLD_STARTS)[0]:
        res = scipy.optimize.minimize(
            _lml_single,
            start,
            args=(t, y, noise),
            jac=True,
            method="L-BFGS-B",
            bounds=list(zip(_LOG_LO, _LOG_HI)),
            options={"ftol": 1e-14, "gtol": 1e-9, "maxiter": 500},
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


_EMPTY_POOL = PooledSamples.empty()
_NO_EGO = np.zeros((0, 1, 2))  # ego arrays of a Category S call (unused by the kernel)


def _normalize(pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """Category S normalization per node and coordinate over the real samples.

    Returns normalized values (N, M, 2), rescaled variances (N, M, 2), mu (N, 2), std (N, 2);
    padding entries come out as 0 (values) and arbitrary positive (variances)."""
    w = pooled.mask.astype(np.float64)
    count = np.maximum(w.sum(axis=1), 1.0)[:, None]
    mu = np.einsum("nm,nmc->nc", w, pooled.mean_xy_m) / count
    centered = (pooled.mean_xy_m - mu[:, None, :]) * w[..., None]
    std = np.maximum(np.sqrt(np.einsum("nmc,nmc->nc", centered, centered) / count), STD_FLOOR_M)
    inv_std = 1.0 / std[:, None, :]
    return centered * inv_std, pooled.var_xy_m2 * inv_std**2, mu, std


class GPFuser:
    """GP late fusion (paper). exact=False is "gp", exact=True is "gp-exact".

    Both fit, per node and coordinate, the model of the module docstring to the pooled samples with
    their variances floored at NOISE_FLOOR (working units) so that the factorization stays well
    conditioned. Hyperparameters start from the local maxima of a coarse (l, sf2) LML grid.

    "gp-exact": for every node and coordinate, at every call and without cache, L-BFGS-B (analytic
    gradient) from each of the _N_COLD_STARTS grid starts; the best LML wins. `fuse_cycle` runs
    `fuse_local` and `fuse_shared`.

    "gp": the same model, solved by compiled kernels (`gp_kernels`, numba; one call per category
    and cycle, every (node, coordinate) an entry of its own; the L residual GP and the S normalized
    GP differ only in their working values). Samples closer in time than merge_tol_s are merged by
    inverse-variance weighting (exact for equal times: shares from peers on the same tick grid land
    on the same times). Hyperparameters are cached per category and node key: K = _N_COLD_STARTS
    modes (log l, log sf2) per coordinate, best first. Caching policy, applied at every cycle to
    every entry; deterministic (it depends only on the sequence of calls, never on timing):
    1. Quiet (no signal): an entry whose cached optimum has sf2 at its lower bound, or a new entry,
       is tested in closed form: at sf2 -> 0, d LML / d sf2 = (u^T R(l) u - sum(1 / noise)) / 2
       (u = y / noise, R the unit kernel), at l = 0.08, 0.5 and 20 s. If that is <= 0 at each
       length, the bound is still the optimum: no factorization, the posterior at sf2's bound to
       first order in sf2 (only where sf2 * sum(1 / noise) <= gp_kernels.QUIET_FIRST_ORDER_TOL; else the
       entry counts as warm). About 55 % of the entries of the recorded cycles are quiet.
    2. New (first sight, or cached at the bound but with signal now): fitted in this cycle from the
       grid starts as in "gp-exact" (projected Newton from each start, at most max_iter
       steps, the best wins; its K modes are cached). With new_from_grid=False they start instead
       from a fixed prior (l = 0.7 s, alternatives 0.17 s and 5.6 s, sf2 = mean square of the
       entry's targets) and are then handled as warm entries: no grid, no long Newton runs, the fit
       completes over the next cycles (cheaper cycles with new nodes, a few mm less parity).
    3. Warm (cached optimum with signal): on every refit_period_cycles-th cycle, re-optimized by at
       most warm_max_iter projected Newton steps (analytic gradient and Hessian) from the cached
       optimum, and the result is cached; on the cycles between,
       the cached optimum is used as it is (one factorization, no derivatives). refit_period_cycles
       = 1 re-optimizes at every cycle. Holding the optimum moves single fused forecasts by a few
       cm on recorded cycles, but not the aggregate: `make_fuser("gp")` (new entries from the prior,
       refit every GP_REFIT_PERIOD_CYCLES = 5 cycles) gives a fused ADE within 0.001 m of gp-exact
       for every vehicle of the default scenario (seed 0), at about half the per-cycle cost of
       re-optimizing every cycle. Every probe_period_cycles-th cycle one cached alternative mode
       per warm entry (in turn) is probed by value and, if higher, optimized too, so that a warm
       start does not stay in a mode that the data left.
    4. An entry whose optimized LML falls below the closed-form LML at the sf2 bound turns quiet.
    Newton stops on a step below step_tol, on a promised LML gain below gp_kernels.GAIN_TOL, or right after a
    step below final_tol (quadratic convergence: the error left is about that step squared). Each
    evaluation is one Cholesky of the entry's m distinct sample times; the posterior comes from
    the last accepted one. Cost grows with m^3. Sample times on the receiver's query grid (within
    gp_kernels.GRID_TOL_S, as in lockstep) take their kernel values from a table over the time lags. `fuse_local` and
    `fuse_shared` are `fuse_cycle` with the other category empty (each counts as one cycle);
    `forget` drops the cache entries of nodes no longer live.

    Fused variances: L returns ego_var * (posterior variance of the correction / sf2), the ego's
    variance scaled by the fraction of residual uncertainty left once the shares are conditioned on
    (<= ego_var; = ego_var where no share informs). S returns the de-normalized posterior variance
    of the latent trajectory.

    After each call, `last_log_params` holds the chosen (N, 2, 2) hyperparameters
    [node, coordinate x/y, (log l_s, log sf2)] in the working units (m^2 for L, normalized for S),
    L nodes first for `fuse_cycle`; for "gp", `last_counts` holds the cycle's numbers of quiet,
    warm and new ("cold") entries.
    """

    def __init__(
        self,
        exact: bool = False,
        merge_tol_s: float = COINCIDENT_TOL_S,
        step_tol: float = 1e-5,
        final_tol: float = 1e-2,
        max_iter: int = 40,
        warm_max_iter: int | None = 2,
        probe_period_cycles: int = 5,
        new_from_grid: bool = True,
        warm_extend_step: float = 1.0,
        refit_period_cycles: int = 1,
    ) -> None:
        if merge_tol_s <= 0.0:
            raise ValueError(f"merge_tol_s must be > 0, got {merge_tol_s}")
        if probe_period_cycles < 1:
            raise ValueError(f"probe_period_cycles must be >= 1, got {probe_period_cycles}")
        if refit_period_cycles < 1:
            raise ValueError(f"refit_period_cycles must be >= 1, got {refit_period_cycles}")
        if warm_max_iter is not None and warm_max_iter < 0:
            raise ValueError(f"warm_max_iter must be >= 0 or None, got {warm_max_iter}")
        if not warm_extend_step > 0.0:
            raise ValueError(f"warm_extend_step must be > 0, got {warm_extend_step}")
        self.exact = exact
        self.name = "gp-exact" if exact else "gp"
        self.merge_tol_s = merge_tol_s
        self.step_tol = step_tol
        self.final_tol = final_tol
        self.max_iter = max_iter
        self.warm_max_iter = warm_max_iter  # None: warm starts iterate to convergence like cold ones
        self.probe_period_cycles = probe_period_cycles
        self.refit_period_cycles = refit_period_cycles  # 1: warm entries take Newton steps every cycle
        self.new_from_grid = new_from_grid
        self.warm_extend_step = warm_extend_step  # a warm entry still stepping further than this goes on, to max_iter
        self.last_log_params: NDArrayFloat = np.zeros((0, 2, 2))
        self.last_counts: dict[str, int] = {"quiet": 0, "warm": 0, "cold": 0}
        self._cache: dict[str, dict[Hashable, NDArrayFloat]] = {"local": {}, "shared": {}}  # key -> (2, K, 2) modes
        self._cycles = 0  # collaboration cycles so far: schedules the mode probe (deterministic)

    @property
    def cycles(self) -> int:
        """Collaboration cycles fused so far (fuse_cycle, fuse_local and fuse_shared calls)."""
        return self._cycles

    def cached_node_keys(self) -> frozenset[Hashable]:
        """Node keys that currently hold a warm start (either category)."""
        return frozenset(self._cache["local"]) | frozenset(self._cache["shared"])

    def cached_log_params(self, category: str, key: Hashable) -> NDArrayFloat | None:
        """The cached optimum (2, 2) [coordinate, (log l, log sf2)] of a node, or None."""
        hit = self._cache[category].get(key)
        return None if hit is None else hit[:, 0].copy()

    def forget(self, live_keys: Collection[Hashable]) -> None:
        live = set(live_keys)
        for cache in self._cache.values():
            for key in [k for k in cache if k not in live]:
                del cache[key]

    def fuse_cycle(
        self,
        query_times_s: NDArrayFloat,
        local_keys: Sequence[Hashable],
        ego_mean_xy_m: NDArrayFloat,
        ego_var_xy_m2: NDArrayFloat,
        local_pooled: PooledSamples,
        shared_keys: Sequence[Hashable],
        shared_pooled: PooledSamples,
    ) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """Both categories of one collaboration cycle (see `Fuser.fuse_cycle`): L mean and variance
        (N_L, H, 2), S mean and variance (N_S, H, 2)."""
        tq, ego_mean, ego_var = _check_cycle_inputs(query_times_s, local_keys, ego_mean_xy_m, ego_var_xy_m2, local_pooled, shared_keys, shared_pooled)
        if not self.exact:
            return self._cycle_fast(tq, local_keys, ego_mean, ego_var, local_pooled, shared_keys, shared_pooled)
        self._cycles += 1
        l_mean, l_var, l_params = self._local_exact(tq, ego_mean, ego_var, local_pooled)
        s_mean, s_var, s_params = self._shared_exact(tq, shared_pooled)
        self.last_log_params = np.concatenate([l_params, s_params])
        return l_mean, l_var, s_mean, s_var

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
        tq, ego_mean, ego_var = _check_local_inputs(node_keys, query_times_s, ego_mean_xy_m, ego_var_xy_m2, pooled)
        if not self.exact:
            return self._cycle_fast(tq, node_keys, ego_mean, ego_var, pooled, (), _EMPTY_POOL)[:2]
        self._cycles += 1
        mean, var, self.last_log_params = self._local_exact(tq, ego_mean, ego_var, pooled)
        return mean, var

    def fuse_shared(
        self, node_keys: Sequence[Hashable], query_times_s: NDArrayFloat, pooled: PooledSamples
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        """Normalized GP on the pool: (N, H, 2) de-normalized posterior mean and variance."""
        tq = _check_query(query_times_s)
        _check_common(node_keys, pooled)
        _check_shared_nonempty(pooled)
        if not self.exact:
            return self._cycle_fast(tq, (), *_empty(tq.size), _EMPTY_POOL, node_keys, pooled)[2:]
        self._cycles += 1
        mean, var, self.last_log_params = self._shared_exact(tq, pooled)
        return mean, var

    # ---- "gp-exact" -------------------------------------------------------------------------

    def _local_exact(
        self, tq: NDArrayFloat, ego_mean: NDArrayFloat, ego_var: NDArrayFloat, pooled: PooledSamples
    ) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        if pooled.n_nodes == 0:
            return (*_empty(tq.size), np.zeros((0, 2, 2)))
        residual = pooled.mean_xy_m - _interp_on_query(tq, ego_mean, pooled.times_s)
        corr, corr_var, params = self._fit_predict_exact(pooled.times_s, residual, pooled.var_xy_m2, pooled.mask, tq)
        ratio = np.clip(corr_var / np.exp(params[..., 1])[:, None, :], _MIN_VAR_RATIO, 1.0)
        return ego_mean + corr, ego_var * ratio, params

    def _shared_exact(self, tq: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        if pooled.n_nodes == 0:
            return (*_empty(tq.size), np.zeros((0, 2, 2)))
        y, noise, mu, std = _normalize(pooled)
        mean_n, var_n, params = self._fit_predict_exact(pooled.times_s, y, noise, pooled.mask, tq)
        return mean_n * std[:, None, :] + mu[:, None, :], var_n * std[:, None, :] ** 2, params

    def _fit_predict_exact(
        self, times_s: NDArrayFloat, y: NDArrayFloat, noise: NDArrayFloat, mask: NDArrayBool, tq: NDArrayFloat
    ) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """Posterior mean and variance (N, H, 2) and hyperparameters (N, 2, 2), one scipy fit per
        node and coordinate."""
        noise = np.maximum(noise, NOISE_FLOOR)
        n, h = times_s.shape[0], tq.size
        mean, var, params = np.zeros((n, h, 2)), np.zeros((n, h, 2)), np.zeros((n, 2, 2))
        for i in range(n):
            t = times_s[i, mask[i]]
            for j in range(2):
                yj, vj = y[i, mask[i], j], noise[i, mask[i], j]
                theta = _maximize_exact(t, yj, vj)
                params[i, j] = theta
                sf2, length = math.exp(theta[1]), math.exp(theta[0])
                if t.size == 0:
                    mean[i, :, j], var[i, :, j] = 0.0, sf2
                    continue
                k = sf2 * np.exp(-0.5 * (t[:, None] - t[None, :]) ** 2 / length**2)
                factor = scipy.linalg.cho_factor(k + np.diag(vj), lower=True)
                kq = sf2 * np.exp(-0.5 * (tq[:, None] - t[None, :]) ** 2 / length**2)
                mean[i, :, j] = kq @ scipy.linalg.cho_solve(factor, yj)
                var[i, :, j] = sf2 - np.sum(kq * scipy.linalg.cho_solve(factor, kq.T).T, axis=1)
        sf2_all = np.exp(params[..., 1])
        return mean, np.maximum(var, _MIN_VAR_RATIO * sf2_all[:, None, :]), params

    # ---- "gp" -------------------------------------------------------------------------------

    def _cycle_fast(
        self,
        tq: NDArrayFloat,
        local_keys: Sequence[Hashable],
        ego_mean: NDArrayFloat,
        ego_var: NDArrayFloat,
        local_pooled: PooledSamples,
        shared_keys: Sequence[Hashable],
        shared_pooled: PooledSamples,
    ) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """Both categories of one cycle (validated inputs), one compiled call per category."""
        self._cycles += 1
        counts = np.zeros(3, dtype=np.int64)
        l_mean, l_var, l_theta = self._fuse_category(tq, "local", local_keys, local_pooled, ego_mean, ego_var, counts)
        s_mean, s_var, s_theta = self._fuse_category(tq, "shared", shared_keys, shared_pooled, _NO_EGO, _NO_EGO, counts)
        self.last_log_params = np.concatenate([l_theta, s_theta])
        self.last_counts = {"quiet": int(counts[gp_kernels.QUIET]), "warm": int(counts[gp_kernels.WARM]), "cold": int(counts[gp_kernels.COLD])}
        return l_mean, l_var, s_mean, s_var

    def _fuse_category(
        self,
        tq: NDArrayFloat,
        category: str,
        keys: Sequence[Hashable],
        pooled: PooledSamples,
        ego_mean: NDArrayFloat,
        ego_var: NDArrayFloat,
        counts: NDArrayInt,
    ) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """The policy of the class docstring on the N nodes of one category (`gp_kernels.fuse_category`):
        fused mean and variance (N, H, 2) and hyperparameters (N, 2, 2); updates the cache."""
        n, h = pooled.n_nodes, tq.size
        if n == 0:
            return (*_empty(h), np.zeros((0, 2, 2)))
        cache = self._cache[category]
        modes = np.zeros((n, 2, _N_COLD_STARTS, 2))
        known = np.zeros(n, dtype=bool)
        for i, key in enumerate(keys):
            hit = cache.get(key)
            if hit is not None:
                modes[i], known[i] = hit, True
        mean, var, theta = np.empty((n, h, 2)), np.empty((n, h, 2)), np.empty((n, 2, 2))
        probe = -1 if self._cycles % self.probe_period_cycles else self._cycles // self.probe_period_cycles
        arr = gp_kernels.kernel_array
        gp_kernels.fuse_category(
            arr(tq), arr(pooled.times_s), arr(pooled.mean_xy_m), arr(pooled.var_xy_m2), arr(pooled.mask, np.bool_), arr(ego_mean), arr(ego_var),
            category == "local", modes, known,
            self._cycles % self.refit_period_cycles != 0, probe, self.new_from_grid, self.max_iter,
            self.max_iter if self.warm_max_iter is None else self.warm_max_iter, self.warm_extend_step, self.step_tol, self.final_tol,
            self.merge_tol_s, mean, var, theta, counts,
        )  # fmt: skip
        for i, key in enumerate(keys):
            cache[key] = modes[i]
        return mean, var, theta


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


class _StatelessFuser:
    """Shared part of the baselines: no cache, and a cycle is just both categories' calls. The
    public methods check their inputs, then run the unchecked `_local` / `_shared` bodies."""

    def forget(self, live_keys: Collection[Hashable]) -> None:
        """Stateless: nothing to drop."""

    def fuse_cycle(
        self,
        query_times_s: NDArrayFloat,
        local_keys: Sequence[Hashable],
        ego_mean_xy_m: NDArrayFloat,
        ego_var_xy_m2: NDArrayFloat,
        local_pooled: PooledSamples,
        shared_keys: Sequence[Hashable],
        shared_pooled: PooledSamples,
    ) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """`fuse_local` and `fuse_shared` (stateless: nothing couples the categories), inputs checked once."""
        tq, ego_mean, ego_var = _check_cycle_inputs(query_times_s, local_keys, ego_mean_xy_m, ego_var_xy_m2, local_pooled, shared_keys, shared_pooled)
        return (*self._local(tq, ego_mean, ego_var, local_pooled), *self._shared(tq, shared_pooled))

    def fuse_local(
        self,
        node_keys: Sequence[Hashable],
        query_times_s: NDArrayFloat,
        ego_mean_xy_m: NDArrayFloat,
        ego_var_xy_m2: NDArrayFloat,
        pooled: PooledSamples,
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        tq, ego_mean, ego_var = _check_local_inputs(node_keys, query_times_s, ego_mean_xy_m, ego_var_xy_m2, pooled)
        return self._local(tq, ego_mean, ego_var, pooled)

    def fuse_shared(
        self, node_keys: Sequence[Hashable], query_times_s: NDArrayFloat, pooled: PooledSamples
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        tq = _check_query(query_times_s)
        _check_common(node_keys, pooled)
        _check_shared_nonempty(pooled)
        return self._shared(tq, pooled)

    def _local(self, tq: NDArrayFloat, ego_mean: NDArrayFloat, ego_var: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
        """`fuse_local` on checked inputs."""
        raise NotImplementedError

    def _shared(self, tq: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
        """`fuse_shared` on checked inputs."""
        raise NotImplementedError


class IVWFuser(_StatelessFuser):
    """Baseline: inverse-variance weighting per query time, no GP.

    Each pooled sample counts as one point and goes to its nearest query time if it lies within half
    a query step of it (DEFAULT_HALF_STEP_S when H = 1). Per query time:
    L: mean = (ego / ego_var + sum y / v) / (1 / ego_var + sum 1 / v), var = 1 / (1 / ego_var + sum 1 / v);
       with no near sample that is the ego itself.
    S: mean = sum(y / v) / sum(1 / v), var = 1 / sum(1 / v) over the near samples; a query time with no
       near sample takes the linear interpolation (clamped at the ends) of the per-time IVW means and
       variances of all pooled samples (samples at one time merged by IVW)."""

    name = "ivw"

    def _local(self, tq: NDArrayFloat, ego_mean: NDArrayFloat, ego_var: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
        if pooled.n_nodes == 0:
            return _empty(tq.size)
        sum_w, sum_wy = _binned_ivw(tq, pooled)
        precision = 1.0 / ego_var + sum_w
        return (ego_mean / ego_var + sum_wy) / precision, 1.0 / precision

    def _shared(self, tq: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
        if pooled.n_nodes == 0:
            return _empty(tq.size)
        sum_w, sum_wy = _binned_ivw(tq, pooled)
        merged = _merge_close(pooled.times_s, pooled.mean_xy_m, pooled.var_xy_m2, pooled.mask, COINCIDENT_TOL_S, plain=False)
        fill_mean = _interp_rows(tq, merged.times_s, merged.values.transpose(0, 2, 1), merged.n_valid)
        fill_var = _interp_rows(tq, merged.times_s, merged.variances.transpose(0, 2, 1), merged.n_valid)
        has = sum_w > 0.0
        safe = np.where(has, sum_w, 1.0)
        return np.where(has, sum_wy / safe, fill_mean), np.where(has, 1.0 / safe, fill_var)


class NoFusionFuser(_StatelessFuser):
    """Baseline without fusion.

    L: the ego mean and variance unchanged.
    S: per node, the pooled samples linearly interpolated in time at the query times (clamped at the
       ends), samples at one time replaced by the plain mean of their values and of their variances;
       the variances are interpolated the same way. No weighting, no GP."""

    name = "none"

    def _local(self, tq: NDArrayFloat, ego_mean: NDArrayFloat, ego_var: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
        return ego_mean.copy(), ego_var.copy()

    def _shared(self, tq: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
        if pooled.n_nodes == 0:
            return _empty(tq.size)
        merged = _merge_close(pooled.times_s, pooled.mean_xy_m, pooled.var_xy_m2, pooled.mask, COINCIDENT_TOL_S, plain=True)
        mean = _interp_rows(tq, merged.times_s, merged.values.transpose(0, 2, 1), merged.n_valid)
        return mean, _interp_rows(tq, merged.times_s, merged.variances.transpose(0, 2, 1), merged.n_valid)


def make_fuser(kind: str) -> Fuser:
    """A fresh fuser of the given kind, one of FUSER_KINDS."""
    if kind == "gp":
        # measured on the default scenario: fused ADE within 0.001 m of gp-exact (see the class docstring)
        return GPFuser(exact=False, refit_period_cycles=GP_REFIT_PERIOD_CYCLES, new_from_grid=False)
    if kind == "gp-exact":
        return GPFuser(exact=True)
    if kind == "ivw":
        return IVWFuser()
    if kind == "none":
        return NoFusionFuser()
    raise ValueError(f"kind must be one of {FUSER_KINDS}, got {kind!r}")
