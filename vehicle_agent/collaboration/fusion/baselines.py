"""Baseline fusers without a GP: inverse-variance weighting ("ivw") and no fusion ("none").

Both are stateless and see the same inputs as the GP fusers; they exist to measure what the GP
adds.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from vehicle_agent.collaboration.fusion.pooled import LocalNodes, PooledSamples, SharedNodes, check_query
from vehicle_agent.collaboration.fusion.protocol import FusedCycle, FuserBase, empty_result
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

COINCIDENT_TOL_S = 1e-6  # pooled samples closer in time than this count as one time
DEFAULT_HALF_STEP_S = 0.05  # ivw: half query step when there is a single query time


def _interp_rows(query_times_s: NDArrayFloat, times_s: NDArrayFloat, values: NDArrayFloat, n_valid: NDArrayInt) -> NDArrayFloat:
    """Per-node linear interpolation, clamped outside each node's span.

    query_times_s (H,); times_s (N, P) ascending in their first n_valid (N,) >= 1 entries;
    values (N, P, C) -> (N, H, C)."""
    p = times_s.shape[1]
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


class _StatelessFuser(FuserBase):
    """A cycle is just both categories' bodies on the checked inputs."""

    def fuse_cycle(self, query_times_s: NDArrayFloat, local: LocalNodes, shared: SharedNodes) -> FusedCycle:
        tq = check_query(query_times_s)
        local = local.check(tq.size)
        return FusedCycle(*self._local(tq, local), *self._shared(tq, shared.check().pooled))

    def _local(self, tq: NDArrayFloat, local: LocalNodes) -> tuple[NDArrayFloat, NDArrayFloat]:
        raise NotImplementedError

    def _shared(self, tq: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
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

    def _local(self, tq: NDArrayFloat, local: LocalNodes) -> tuple[NDArrayFloat, NDArrayFloat]:
        pooled, ego_mean, ego_var = local.pooled, local.ego_mean_xy_m, local.ego_var_xy_m2
        if pooled.n_nodes == 0:
            return empty_result(tq.size)
        sum_w, sum_wy = _binned_ivw(tq, pooled)
        precision = 1.0 / ego_var + sum_w
        return (ego_mean / ego_var + sum_wy) / precision, 1.0 / precision

    def _shared(self, tq: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
        if pooled.n_nodes == 0:
            return empty_result(tq.size)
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

    def _local(self, tq: NDArrayFloat, local: LocalNodes) -> tuple[NDArrayFloat, NDArrayFloat]:
        return local.ego_mean_xy_m.copy(), local.ego_var_xy_m2.copy()

    def _shared(self, tq: NDArrayFloat, pooled: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
        if pooled.n_nodes == 0:
            return empty_result(tq.size)
        merged = _merge_close(pooled.times_s, pooled.mean_xy_m, pooled.var_xy_m2, pooled.mask, COINCIDENT_TOL_S, plain=True)
        mean = _interp_rows(tq, merged.times_s, merged.values.transpose(0, 2, 1), merged.n_valid)
        return mean, _interp_rows(tq, merged.times_s, merged.variances.transpose(0, 2, 1), merged.n_valid)
