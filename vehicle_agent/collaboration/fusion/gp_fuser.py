"""GP late fusion (paper, "Fusion Mechanism"): the "gp-exact" and "gp" fusers.

Both fit the model of `gp_model` with the global LML search of `gp_search`, exact on any sample
times (any number of senders, rates, horizons, offsets). They differ only in when they search:

- "gp-exact": every node and coordinate at every cycle (the paper: "re-estimated at each fusion
  step").
- "gp": a node searches when it is new (first cycle under its key in its category) and on its
  refit cycles: every refit_period_cycles-th cycle of the fuser, shifted by a phase that a stable
  digest of the node's key gives (so the nodes' searches, the costly part, spread evenly over the
  cycles instead of all landing on one: a frame's cost stays near its mean, which is what keeps a
  realtime vehicle within its frame period). On the cycles between, it keeps the hyperparameters
  (length, signal variance and, for Category L, the kernel) of its last search and only the
  posterior is computed on the new pool (a documented approximation: the hyperparameters are
  those of a pool up to refit_period_cycles - 1 cycles old; the README gives its measured effect
  on fused ADE). A search of "gp" is the same computation as "gp-exact" on the same pool, so the
  two agree exactly for each node on its refit cycles.

Fused outputs. Category S: the de-normalized posterior mean and variance. Category L: ego +
ego std * posterior mean of the correction (which is in units of the ego's std), and ego_var *
(posterior variance / prior variance) of the correction: the ego's variance scaled by the
fraction of residual uncertainty the shares leave (<= ego_var, = ego_var where no share informs).

After each cycle `last` holds, per category, the hyperparameters (N, 2, 3) [node, coordinate,
(log l_s, log sf2, kernel: 0 SE / 1 SE + trend)], the LML of each entry (N, 2) (of its samples in
metres, at the hyperparameters used; NaN for a "gp" node that held its hyperparameters unless
`held_lml` is set, and for a node without samples), whether the node searched (N,) and the number
of working samples (N,) (after dropping and merging).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Collection, Hashable
from typing import NamedTuple

import numpy as np
from numba import njit

from vehicle_agent import compiled
from vehicle_agent.collaboration.fusion import gp_search
from vehicle_agent.collaboration.fusion.gp_linalg import JIT_OPTIONS
from vehicle_agent.collaboration.fusion.gp_model import (
    EGO_VAR_FLOOR_M2,
    LOCAL_TREND,
    LOG_L_LO,
    LOG_LOCAL_SF2_HI,
    LOG_LOCAL_SF2_LO,
    LOG_SF2_HI,
    LOG_SF2_LO,
    MIN_VAR_RATIO,
    working_values,
)
from vehicle_agent.collaboration.fusion.pooled import LocalNodes, SharedNodes, check_query
from vehicle_agent.collaboration.fusion.protocol import FusedCycle, FuserBase
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

GP_REFIT_PERIOD_CYCLES = 5  # "gp": hyperparameters searched every 5th cycle (0.5 s at 10 Hz), and for new nodes


class CategoryInputs(NamedTuple):
    """One category of one cycle, as the compiled kernel reads it."""

    query_s: NDArrayFloat  # (H,)
    times_s: NDArrayFloat  # (N, M) pooled samples (PooledSamples)
    mean_xy_m: NDArrayFloat  # (N, M, 2)
    var_xy_m2: NDArrayFloat  # (N, M, 2)
    mask: NDArrayBool  # (N, M)
    is_local: bool
    ego_nodes_s: NDArrayFloat  # (H + 1,) [0, q_1 .. q_H], or (H,) without the state (L only)
    ego_values_xy_m: NDArrayFloat  # (N, H + 1 or H, 2) the ego trajectory on ego_nodes_s (L only)
    ego_var_xy_m2: NDArrayFloat  # (N, H, 2) (L only)
    search: NDArrayBool  # (N,) which nodes search their hyperparameters this cycle
    theta_in: NDArrayFloat  # (N, 2, 3) the hyperparameters of the nodes that do not
    held_lml: bool  # also compute the LML of nodes that do not search (diagnostics; a searched node always has it)


class CategoryOutputs(NamedTuple):
    mean_xy_m: NDArrayFloat  # (N, H, 2)
    var_xy_m2: NDArrayFloat  # (N, H, 2)
    theta: NDArrayFloat  # (N, 2, 3) used
    lml: NDArrayFloat  # (N, 2)
    n_samples: NDArrayInt  # (N,) working samples
    counts: NDArrayInt  # (4,) forms built low-rank, dense, low-rank attempts that failed, searches


@njit(**JIT_OPTIONS)
def fuse_category(inp, out):
    """Every node of one category: working values, search (where asked), posterior, fused output."""
    n_nodes, m_all = inp.times_s.shape
    h = inp.query_s.size
    m = max(m_all, 1)
    sc = gp_search.new_scratch(m, h)
    merge_const = np.zeros(2)
    t = np.empty(m)
    y = np.empty((2, m))
    v = np.empty((2, m))
    scale = np.empty((2, 2))
    post_mean = np.empty(h)
    post_var = np.empty(h)
    prior = np.empty(h)
    lml = np.empty(2)
    order = np.empty(m, dtype=np.int64)
    buffer = np.empty(2 * m, dtype=np.int64)  # a sorted copy of the order and the sort's scratch
    want_trend = inp.is_local and LOCAL_TREND
    u_lo, u_hi = (LOG_LOCAL_SF2_LO, LOG_LOCAL_SF2_HI) if inp.is_local else (LOG_SF2_LO, LOG_SF2_HI)
    grid = gp_search.GRID_LOG_L_LOCAL if inp.is_local else gp_search.GRID_LOG_L
    for node in range(n_nodes):
        n = working_values(
            node,
            inp.times_s,
            inp.mean_xy_m,
            inp.var_xy_m2,
            inp.mask,
            inp.is_local,
            inp.ego_nodes_s,
            inp.ego_values_xy_m,
            inp.ego_var_xy_m2,
            t,
            y,
            v,
            scale,
            merge_const,
            order,
            buffer,
        )
        out.n_samples[node] = n
        theta = out.theta[node]
        if inp.search[node] and n > 0:
            gp_search.search_node(t, n, y, v, merge_const, want_trend, u_lo, u_hi, sc, theta, lml, out.counts, grid)
        elif n > 0:
            for c in range(2):
                for j in range(3):
                    theta[c, j] = inp.theta_in[node, c, j]
        else:  # nothing to fit: the prior (L: no correction)
            for c in range(2):
                theta[c, 0], theta[c, 1], theta[c, 2] = LOG_L_LO, u_lo, 0.0
        rank = -2
        for c in range(2):
            trend = theta[c, 2] > 0.5
            v_min = np.inf
            for i in range(n):
                v_min = min(v_min, v[c, i])
            # y shares x's factor at the same length when it is as valid for y's noise and signal
            if n > 0 and (c == 0 or theta[c, 0] != theta[0, 0] or rank < 0 or not gp_search.low_rank_accurate(theta[c, 1], n, v_min)):
                rank = gp_search.posterior_factor(t, n, theta[c, 0], theta[c, 1], v_min, inp.query_s, sc)
            want_lml = inp.held_lml or inp.search[node]
            lml_c = gp_search.posterior(
                t, n, y[c], v[c], theta[c, 0], theta[c, 1], trend, inp.query_s, rank, post_mean, post_var, prior, sc, want_lml
            )
            out.lml[node, c] = lml_c + merge_const[c] if n > 0 and want_lml else np.nan
            if inp.is_local:
                # the ego at the query times: its own forecast (the nodes after the state, if any)
                first = inp.ego_nodes_s.size - h
                for q in range(h):
                    ratio = min(max(post_var[q] / prior[q], MIN_VAR_RATIO), 1.0)
                    std = math.sqrt(max(inp.ego_var_xy_m2[node, q, c], EGO_VAR_FLOOR_M2))
                    out.mean_xy_m[node, q, c] = inp.ego_values_xy_m[node, first + q, c] + post_mean[q] * std
                    out.var_xy_m2[node, q, c] = inp.ego_var_xy_m2[node, q, c] * ratio
            else:
                mu, std = scale[c, 0], scale[c, 1]
                for q in range(h):
                    out.mean_xy_m[node, q, c] = post_mean[q] * std + mu
                    out.var_xy_m2[node, q, c] = post_var[q] * std * std


class CategoryResult(NamedTuple):
    theta: NDArrayFloat  # (N, 2, 3)
    lml: NDArrayFloat  # (N, 2)
    searched: NDArrayBool  # (N,)
    n_samples: NDArrayInt  # (N,)


_NO_CATEGORY = CategoryResult(np.zeros((0, 2, 3)), np.zeros((0, 2)), np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64))


class GPFuser(FuserBase):
    """ "gp-exact" (exact=True) or "gp" (see the module docstring)."""

    def __init__(self, exact: bool = False, refit_period_cycles: int = GP_REFIT_PERIOD_CYCLES) -> None:
        if refit_period_cycles < 1:
            raise ValueError(f"refit_period_cycles must be >= 1, got {refit_period_cycles}")
        self.exact = exact
        self.name = "gp-exact" if exact else "gp"
        self.refit_period_cycles = 1 if exact else refit_period_cycles
        self.held_lml = False  # set True to have `last` report the LML of held nodes too (costs their log-noise sums)
        self._cache: dict[str, dict[Hashable, NDArrayFloat]] = {"local": {}, "shared": {}}  # key -> (2, 3) hyperparameters
        self._cycles = 0
        self.last: dict[str, CategoryResult] = {"local": _NO_CATEGORY, "shared": _NO_CATEGORY}

    @property
    def cycles(self) -> int:
        """Collaboration cycles fused so far (fuse_cycle, fuse_local and fuse_shared calls)."""
        return self._cycles

    def cached_node_keys(self) -> frozenset[Hashable]:
        return frozenset(self._cache["local"]) | frozenset(self._cache["shared"])

    def forget(self, live_keys: Collection[Hashable]) -> None:
        live = set(live_keys)
        for cache in self._cache.values():
            for key in [k for k in cache if k not in live]:
                del cache[key]

    def fuse_cycle(self, query_times_s: NDArrayFloat, local: LocalNodes, shared: SharedNodes) -> FusedCycle:
        tq = check_query(query_times_s)
        local = local.check(tq.size)
        shared = shared.check()
        return self.fuse_checked(tq, local, shared)

    def fuse_checked(self, tq: NDArrayFloat, local: LocalNodes, shared: SharedNodes) -> FusedCycle:
        """`fuse_cycle` on inputs the caller has checked (the collaboration layer's)."""
        self._cycles += 1
        h = tq.size
        if local.ego_state_xy_m is None:
            nodes, values = tq, local.ego_mean_xy_m
        else:
            nodes = np.concatenate([[0.0], tq])
            values = np.concatenate([local.ego_state_xy_m[:, None, :], local.ego_mean_xy_m], axis=1)
        l_mean, l_var = self._category("local", local.keys, tq, local.pooled, True, nodes, values, local.ego_var_xy_m2)
        no_ego = np.zeros((0, h, 2))
        s_mean, s_var = self._category("shared", shared.keys, tq, shared.pooled, False, tq, no_ego, no_ego)
        return FusedCycle(l_mean, l_var, s_mean, s_var)

    def refit_phase(self, key: Hashable) -> int:
        """The cycle offset of node `key`'s refits: it searches on the fuser's cycles c with
        (c + phase) % refit_period_cycles == 0 (a digest of its repr, the same in every process)."""
        return zlib.crc32(repr(key).encode()) % self.refit_period_cycles

    def _category(self, category, keys, tq, pooled, is_local, ego_nodes, ego_values, ego_var) -> tuple[NDArrayFloat, NDArrayFloat]:
        n, h = pooled.n_nodes, tq.size
        if n == 0:
            self.last[category] = _NO_CATEGORY
            return np.zeros((0, h, 2)), np.ones((0, h, 2))
        cache = self._cache[category]
        search = np.ones(n, dtype=bool)
        theta_in = np.zeros((n, 2, 3))
        if self.refit_period_cycles > 1:
            for i, key in enumerate(keys):
                hit = cache.get(key)
                if hit is not None and (self._cycles + self.refit_phase(key)) % self.refit_period_cycles != 0:
                    search[i] = False
                    theta_in[i] = hit
        inputs = CategoryInputs(
            tq, pooled.times_s, pooled.mean_xy_m, pooled.var_xy_m2, pooled.mask, is_local, np.ascontiguousarray(ego_nodes),
            np.ascontiguousarray(ego_values), np.ascontiguousarray(ego_var), search, theta_in, self.held_lml,
        )  # fmt: skip
        out = CategoryOutputs(
            np.empty((n, h, 2)),
            np.empty((n, h, 2)),
            np.empty((n, 2, 3)),
            np.empty((n, 2)),
            np.empty(n, dtype=np.int64),
            np.zeros(4, dtype=np.int64),
        )
        fuse_category(inputs, out)
        for i, key in enumerate(keys):
            if search[i] and out.n_samples[i] > 0:
                cache[key] = out.theta[i].copy()
        self.last[category] = CategoryResult(out.theta, out.lml, search & (out.n_samples > 0), out.n_samples)
        return out.mean_xy_m, out.var_xy_m2


@compiled.warm_up_step("gp-fusion")
def warm_up_kernels() -> None:
    """Load (or compile) the GP kernels with the argument types of a real cycle: one L node and one
    S node, searched and held."""
    query = np.array([0.1, 0.2, 0.3])
    track = np.stack([query, 0.5 * query], axis=1)
    from vehicle_agent.collaboration.fusion.pooled import PooledSamples

    pool = PooledSamples.from_lists([query], [track + 0.1], [np.full((3, 2), 0.2)])
    fuser = GPFuser(exact=False, refit_period_cycles=2)
    for _ in range(2):
        fuser.fuse_cycle(query, LocalNodes([0], np.zeros((1, 2)), track[None], np.full((1, 3, 2), 0.5), pool), SharedNodes([1], pool))
