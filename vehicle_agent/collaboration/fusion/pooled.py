"""What a fuser is given: pooled shared samples per node, the ego forecasts of Category L nodes,
and the checks that name whatever is wrong with them.

Times are seconds on the receiver's prediction timeline: 0 is its prediction time t_i, its query
times are typically 0.1 .. 2.0 s. The collaboration layer builds these from arrays it has already
checked while gathering them (`trusted`); everything else is validated on construction.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Hashable, Sequence

import numpy as np

from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt


def _all_finite(arr: NDArrayFloat) -> bool:
    """Whether every entry is finite; one reduction in the common case (a sum of finite values is
    finite unless it overflows, which only then costs the elementwise check)."""
    return bool(np.isfinite(arr.sum())) or bool(np.isfinite(arr).all())


@dataclasses.dataclass(frozen=True, eq=False)
class PooledSamples:
    """Shared forecast samples pooled per node, padded to M samples.

    times_s: (N, M) sample times in seconds on the receiver's prediction timeline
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
        object.__setattr__(self, "times_s", np.ascontiguousarray(times))
        object.__setattr__(self, "mean_xy_m", np.ascontiguousarray(mean))
        object.__setattr__(self, "var_xy_m2", np.ascontiguousarray(var))
        object.__setattr__(self, "mask", np.ascontiguousarray(mask))

    @classmethod
    def trusted(cls, times_s: NDArrayFloat, mean_xy_m: NDArrayFloat, var_xy_m2: NDArrayFloat, mask: NDArrayBool) -> PooledSamples:
        """Wrap arrays that the caller has already checked (C-contiguous float64 (N, M) / (N, M, 2),
        bool mask, finite, real variances > 0) without validating them again."""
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


def check_query(query_times_s: NDArrayFloat) -> NDArrayFloat:
    """The receiver's query times (H,) as float64: non-empty, finite, strictly increasing."""
    tq = np.ascontiguousarray(query_times_s, dtype=np.float64)
    if tq.ndim != 1 or tq.size == 0:
        raise ValueError(f"query_times_s must be a non-empty (H,) array, got shape {tq.shape}")
    if not np.all(np.isfinite(tq)) or np.any(np.diff(tq) <= 0.0):
        raise ValueError("query_times_s must be finite and strictly increasing")
    return tq


def _check_keys(keys: Sequence[Hashable], pooled: PooledSamples, what: str) -> None:
    if not isinstance(pooled, PooledSamples):
        raise TypeError(f"{what}.pooled must be a PooledSamples, got {type(pooled).__name__}")
    if len(keys) != pooled.n_nodes:
        raise ValueError(f"{what}.keys has {len(keys)} entries but {what}.pooled has {pooled.n_nodes} nodes")


def _ego_array(name: str, arr: object, shape: tuple[int, ...], positive: bool) -> NDArrayFloat:
    out = np.ascontiguousarray(arr, dtype=np.float64)
    if out.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {out.shape}")
    if not _all_finite(out) or (positive and out.size and out.min() <= 0.0):
        raise ValueError(f"{name} must be finite{' and > 0' if positive else ''}")
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class LocalNodes:
    """Category L nodes whose KF gate is open, with their ego forecasts on the query times (H,).

    ego_state_xy_m: (N, 2) the receiver's current (filtered) state of each node at t = 0, or None
        (then the ego trajectory before the first query time is the cubic through its first
        forecast samples, extrapolated)
    ego_mean_xy_m / ego_var_xy_m2: (N, H, 2) the ego forecast and its variance on the query times
    """

    keys: Sequence[Hashable]
    ego_state_xy_m: NDArrayFloat | None
    ego_mean_xy_m: NDArrayFloat
    ego_var_xy_m2: NDArrayFloat
    pooled: PooledSamples

    def check(self, n_steps: int) -> LocalNodes:
        """These nodes validated for a cycle of n_steps query times (a new, normalized object)."""
        _check_keys(self.keys, self.pooled, "local")
        n = self.pooled.n_nodes
        mean = _ego_array("local.ego_mean_xy_m", self.ego_mean_xy_m, (n, n_steps, 2), positive=False)
        var = _ego_array("local.ego_var_xy_m2", self.ego_var_xy_m2, (n, n_steps, 2), positive=True)
        state = None if self.ego_state_xy_m is None else _ego_array("local.ego_state_xy_m", self.ego_state_xy_m, (n, 2), positive=False)
        return LocalNodes(self.keys, state, mean, var, self.pooled)

    @classmethod
    def none(cls, n_steps: int) -> LocalNodes:
        return cls((), np.zeros((0, 2)), np.zeros((0, n_steps, 2)), np.ones((0, n_steps, 2)), PooledSamples.empty())


@dataclasses.dataclass(frozen=True, eq=False)
class SharedNodes:
    """Category S nodes: known only from their pools (every node has at least one real sample)."""

    keys: Sequence[Hashable]
    pooled: PooledSamples

    def check(self) -> SharedNodes:
        _check_keys(self.keys, self.pooled, "shared")
        if self.pooled.n_nodes:
            empty = np.flatnonzero(~self.pooled.mask.any(axis=1))
            if empty.size:
                raise ValueError(f"shared.pooled has no real sample for Category S node(s) at index {empty.tolist()}")
        return self

    @classmethod
    def none(cls) -> SharedNodes:
        return cls((), PooledSamples.empty())
