"""The agent-level prediction map Pi_i of paper section 3.1, updated by Algorithms 1 and 2.

Category L nodes are the receiver's own tracks (local forecast, pool of shares, fused
forecast); Category S nodes are targets known only from shares. Algorithm 1 (update by
predictor) runs whenever the receiver predicts; Algorithm 2 (update by association) runs for
every aligned packet; pools hold at most one share per sender (the latest) and are reset by
`reset_pools` after each fusion step.

The map is a table of node rows (struct of arrays, `NodeTable`) so that every step of a cycle is
a handful of numpy operations whatever the number of nodes; pools are kept per packet (which
rows a packet's shares matched) and gathered into padded fusion inputs by `gather_pools`.
`nodes` / `nodes_of` build read-only `Node` snapshots for inspection and tests.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import operator
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
from numba import njit

from vehicle_agent.collaboration.alignment import AlignedShares
from vehicle_agent.collaboration.association import associate
from vehicle_agent.collaboration.fusion import PooledSamples
from vehicle_agent.compiled import kernel_array
from vehicle_agent.config import MapConfig
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.scipy_parts import linear_sum_assignment
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

NO_TRACK = -1  # track_id of S nodes that no local track has claimed


class Category(enum.IntEnum):
    L = 0  # observed locally
    S = 1  # known only from shares


@dataclasses.dataclass(frozen=True)
class Share:
    """One sender's aligned forecast of one node (times in seconds after the receiver's t_i)."""

    sender_id: str
    times_s: NDArrayFloat  # (S,)
    mean_xy_m: NDArrayFloat  # (S, 2)
    var_xy_m2: NDArrayFloat  # (S, 2)
    state_xy_m: NDArrayFloat  # (2,)
    state_var_xy_m2: NDArrayFloat  # (2,)


@dataclasses.dataclass(frozen=True)
class Node:
    """Snapshot of one map row (see `PredictionMap.nodes`); changing it changes nothing in the map."""

    uid: int  # stable map-internal identity (fusion caches key on it)
    category: Category
    track_id: int | None  # the receiver's track id (L nodes, and S nodes once promoted)
    object_class: int
    size_m: NDArrayFloat  # (3,)
    yaw_rad: float
    state_xy_m: NDArrayFloat  # (2,) at the last prediction time
    state_var_xy_m2: NDArrayFloat  # (2,)
    local_mean_xy_m: NDArrayFloat | None  # (H, 2) on the receiver's timeline (L only)
    local_var_xy_m2: NDArrayFloat | None
    fused_mean_xy_m: NDArrayFloat | None  # (H, 2) on the receiver's timeline
    fused_var_xy_m2: NDArrayFloat | None
    fused_time_ns: int | None  # prediction time the fused forecast is anchored at
    pool: dict[str, Share]
    unmatched_cycles: int  # S nodes: consecutive cycles without a matching share


@dataclasses.dataclass
class NodeTable:
    """K node rows; (K, H, 2) forecast arrays on the receiver's timeline of H steps."""

    uid: NDArrayInt
    category: npt.NDArray[np.int8]
    track_id: NDArrayInt  # NO_TRACK where none
    object_class: NDArrayInt
    size_m: NDArrayFloat  # (K, 3)
    yaw_rad: NDArrayFloat
    state_xy_m: NDArrayFloat  # (K, 2)
    state_var_xy_m2: NDArrayFloat  # (K, 2)
    has_local: NDArrayBool
    local_mean_xy_m: NDArrayFloat  # (K, H, 2), zeros where not has_local
    local_var_xy_m2: NDArrayFloat
    has_fused: NDArrayBool
    fused_mean_xy_m: NDArrayFloat  # (K, H, 2), zeros where not has_fused
    fused_var_xy_m2: NDArrayFloat
    fused_time_ns: NDArrayInt
    unmatched_cycles: NDArrayInt
    pooled: NDArrayBool  # received at least one share this cycle

    @classmethod
    def empty(cls, n_steps: int) -> NodeTable:
        return cls.blank(0, n_steps)

    @classmethod
    def blank(cls, k: int, n_steps: int) -> NodeTable:
        """k rows of defaults (S category, no track, no forecasts)."""
        return cls(
            uid=np.zeros(k, dtype=np.int64),
            category=np.full(k, int(Category.S), dtype=np.int8),
            track_id=np.full(k, NO_TRACK, dtype=np.int64),
            object_class=np.zeros(k, dtype=np.int64),
            size_m=np.zeros((k, 3)),
            yaw_rad=np.zeros(k),
            state_xy_m=np.zeros((k, 2)),
            state_var_xy_m2=np.ones((k, 2)),
            has_local=np.zeros(k, dtype=bool),
            local_mean_xy_m=np.zeros((k, n_steps, 2)),
            local_var_xy_m2=np.ones((k, n_steps, 2)),
            has_fused=np.zeros(k, dtype=bool),
            fused_mean_xy_m=np.zeros((k, n_steps, 2)),
            fused_var_xy_m2=np.ones((k, n_steps, 2)),
            fused_time_ns=np.zeros(k, dtype=np.int64),
            unmatched_cycles=np.zeros(k, dtype=np.int64),
            pooled=np.zeros(k, dtype=bool),
        )

    def __len__(self) -> int:
        return int(self.uid.shape[0])

    def take(self, rows: NDArrayInt | NDArrayBool) -> NodeTable:
        return NodeTable(*(array[rows] for array in _NODE_FIELDS(self)))

    def extend(self, other: NodeTable) -> NodeTable:
        return NodeTable(*(np.concatenate([mine, theirs]) for mine, theirs in zip(_NODE_FIELDS(self), _NODE_FIELDS(other))))


_NODE_FIELDS = operator.attrgetter(*(f.name for f in dataclasses.fields(NodeTable)))  # every array, in field order


@dataclasses.dataclass(frozen=True, eq=False)
class PoolEntry:
    """The shares of one packet that went into pools: share rows -> node rows of the table."""

    shares: AlignedShares
    share_rows: NDArrayInt  # (P,)
    node_rows: NDArrayInt  # (P,), kept valid by `update_by_predictor` when rows are removed


@dataclasses.dataclass(frozen=True, eq=False)
class GatheredPools:
    """Pooled shares of N requested rows, padded to M samples (one column block per sender,
    senders in sorted id order so the layout is deterministic)."""

    times_s: NDArrayFloat  # (N, M)
    mean_xy_m: NDArrayFloat  # (N, M, 2)
    var_xy_m2: NDArrayFloat  # (N, M, 2), 1 at padding
    mask: NDArrayBool  # (N, M)
    n_senders: NDArrayInt  # (N,)
    state_xy_m: NDArrayFloat  # (N, 2) inverse-variance combination of the shares' current states
    state_var_xy_m2: NDArrayFloat  # (N, 2) its variance (inf where no share)


@dataclasses.dataclass(frozen=True, eq=False)
class FusionInputs:
    """What one fusion step needs from the map (`PredictionMap.gather_fusion_inputs`)."""

    local: PooledSamples  # (N_L, M): the local rows' pools
    shared: GatheredPools  # (N_S, M): the shared rows' pools, current states, senders
    shared_pooled: PooledSamples  # the same pools as fuser input
    shared_variance_floor: NDArrayFloat  # (N_S, 2) smallest pooled variance per axis / number of senders (0 if none)


def _pooled_samples(times: NDArrayFloat, mean: NDArrayFloat, var: NDArrayFloat, mask: NDArrayBool, valid: bool) -> PooledSamples:
    """Fuser input; arrays that `_gather` found finite with positive real variances skip the
    re-validation (a pass of its own per array), anything else is validated as usual and raises."""
    return PooledSamples.trusted(times, mean, var, mask) if valid else PooledSamples(times, mean, var, mask)


class PredictionMap:
    def __init__(self, config: MapConfig) -> None:
        self.config = config
        self.rows = NodeTable.empty(0)
        self.n_steps = 0
        self._next_uid = 0
        self.removals = 0  # updates that removed rows so far (uids are never reused)
        self.s_nodes_expired = 0  # S nodes that went unmatched for longer than s_expiry_cycles (Algorithm 2)
        self._entries: list[PoolEntry] = []

    def _new_uids(self, count: int) -> NDArrayInt:
        uids = np.arange(self._next_uid + 1, self._next_uid + 1 + count, dtype=np.int64)
        self._next_uid += count
        return uids

    def __len__(self) -> int:
        return len(self.rows)

    # --- inspection -------------------------------------------------------------------------

    @property
    def nodes(self) -> dict[int, Node]:
        """Snapshots of every node by uid, in row order."""
        pools = self._pools_by_uid()
        return {node.uid: node for node in (self._snapshot(row, pools) for row in range(len(self.rows)))}

    def nodes_of(self, category: Category) -> list[Node]:
        return [node for node in self.nodes.values() if node.category is category]

    def _snapshot(self, row: int, pools: dict[int, dict[str, Share]]) -> Node:
        r = self.rows
        uid = int(r.uid[row])
        return Node(
            uid=uid,
            category=Category(int(r.category[row])),
            track_id=None if r.track_id[row] == NO_TRACK else int(r.track_id[row]),
            object_class=int(r.object_class[row]),
            size_m=r.size_m[row].copy(),
            yaw_rad=float(r.yaw_rad[row]),
            state_xy_m=r.state_xy_m[row].copy(),
            state_var_xy_m2=r.state_var_xy_m2[row].copy(),
            local_mean_xy_m=r.local_mean_xy_m[row].copy() if r.has_local[row] else None,
            local_var_xy_m2=r.local_var_xy_m2[row].copy() if r.has_local[row] else None,
            fused_mean_xy_m=r.fused_mean_xy_m[row].copy() if r.has_fused[row] else None,
            fused_var_xy_m2=r.fused_var_xy_m2[row].copy() if r.has_fused[row] else None,
            fused_time_ns=int(r.fused_time_ns[row]) if r.has_fused[row] else None,
            pool=pools.get(uid, {}),
            unmatched_cycles=int(r.unmatched_cycles[row]),
        )

    def _pools_by_uid(self) -> dict[int, dict[str, Share]]:
        pools: dict[int, dict[str, Share]] = {}
        for entry in self._entries:  # later packets overwrite: the latest share per sender
            s = entry.shares
            for share_row, uid in zip(entry.share_rows.tolist(), self.rows.uid[entry.node_rows].tolist()):
                pools.setdefault(uid, {})[s.sender_id] = Share(
                    s.sender_id,
                    s.times_s,
                    s.mean_xy_m[share_row],
                    s.var_xy_m2[share_row],
                    s.state_xy_m[share_row],
                    s.state_var_xy_m2[share_row],
                )
        return pools

    # --- Algorithm 1 ------------------------------------------------------------------------

    def update_by_predictor(self, local: ForecastSet, track_state_var_xy_m2: NDArrayFloat) -> None:
        """Merge the receiver's local forecasts (K targets) into the map.

        track_state_var_xy_m2: (K, 2) position variance of each track's current state.
        """
        if local.n_steps != self.n_steps:
            self._set_horizon(local.n_steps)
        r = self.rows
        # Match by track id: row of the L node of each local target, -1 when none.
        node_row = _match_by_track(r.category, r.track_id, kernel_array(local.target_id, np.int64), int(Category.L))

        # Unmatched predictions promote the nearest S node within the match threshold.
        unmatched = (node_row < 0).nonzero()[0]  # ndarray.nonzero of 1-D masks: np.flatnonzero without its Python calls
        s_rows = (r.category != int(Category.L)).nonzero()[0] if unmatched.size else unmatched
        if unmatched.size and s_rows.size:
            distance = np.linalg.norm(local.state_xy_m[unmatched][:, None, :] - r.state_xy_m[s_rows][None], axis=2)
            allowed = (distance <= self.config.match_threshold_m) & (local.target_class[unmatched][:, None] == r.object_class[s_rows][None])
            if allowed.any():
                p_rows, s_cols = linear_sum_assignment(np.where(allowed, distance, 1e9))
                ok = allowed[p_rows, s_cols]
                promoted_rows = s_rows[s_cols[ok]]
                node_row[unmatched[p_rows[ok]]] = promoted_rows
                r.category[promoted_rows] = int(Category.L)
                r.unmatched_cycles[promoted_rows] = 0
                unmatched = (node_row < 0).nonzero()[0]

        # every prediction matched (the usual cycle): all of node_row, without selecting it
        matched = (node_row >= 0).nonzero()[0] if unmatched.size else np.arange(node_row.size)
        matched_rows = node_row[matched] if unmatched.size else node_row
        self._write_local(matched_rows, local, matched, track_state_var_xy_m2)

        # L nodes whose track is gone, and S nodes unmatched for too long, leave the map.
        is_s = r.category == int(Category.S)
        keep = is_s & (r.unmatched_cycles <= self.config.s_expiry_cycles)  # S nodes not expired ...
        self.s_nodes_expired += int(np.count_nonzero(is_s)) - int(np.count_nonzero(keep))  # e.g. those of a peer that left
        keep[matched_rows] = True  # ... and the L nodes of this prediction (all L by now: promoted ones too)
        if not keep.all():
            self.rows = r.take(keep)
            self.removals += 1
            if self._entries:  # pools gathered before this update follow their rows
                new_row = np.cumsum(keep) - 1
                self._entries = [
                    PoolEntry(e.shares, e.share_rows[keep[e.node_rows]], new_row[e.node_rows[keep[e.node_rows]]]) for e in self._entries
                ]

        if unmatched.size:
            new = NodeTable.blank(unmatched.size, self.n_steps)
            new.uid[:] = self._new_uids(unmatched.size)
            new.category[:] = int(Category.L)
            start = len(self.rows)
            self.rows = self.rows.extend(new)
            self._write_local(np.arange(start, start + unmatched.size), local, unmatched, track_state_var_xy_m2)

    def _write_local(self, rows: NDArrayInt, local: ForecastSet, local_rows: NDArrayInt, state_var: NDArrayFloat) -> None:
        r = self.rows
        _write_rows(
            kernel_array(rows, np.int64), kernel_array(local_rows, np.int64),
            (r.track_id, r.object_class, r.yaw_rad, r.has_local),
            (kernel_array(local.target_id, np.int64), kernel_array(local.target_class, np.int64), kernel_array(local.yaw_rad)),
            (r.size_m, r.state_xy_m, r.state_var_xy_m2),
            (kernel_array(local.size_m), kernel_array(local.state_xy_m), kernel_array(state_var)),
            (r.local_mean_xy_m, r.local_var_xy_m2), (kernel_array(local.mean_xy_m), kernel_array(local.var_xy_m2)),
        )  # fmt: skip

    def _set_horizon(self, n_steps: int) -> None:
        """A new receiver horizon: forecasts on the old timeline no longer apply."""
        r = self.rows
        k = len(r)
        r.local_mean_xy_m, r.local_var_xy_m2 = np.zeros((k, n_steps, 2)), np.ones((k, n_steps, 2))
        r.fused_mean_xy_m, r.fused_var_xy_m2 = np.zeros((k, n_steps, 2)), np.ones((k, n_steps, 2))
        r.has_local[:] = False
        r.has_fused[:] = False
        self.n_steps = n_steps

    # --- Algorithm 2 ------------------------------------------------------------------------

    def update_by_association(self, shares: AlignedShares, ego_xy_m: NDArrayFloat) -> tuple[int, int]:
        """Pool matched shares, create S nodes for relevant unmatched ones; (matched, created)."""
        r = self.rows
        result = associate(
            r.state_xy_m,
            r.state_var_xy_m2,
            r.object_class,
            shares.state_xy_m,
            shares.state_var_xy_m2,
            shares.target_class,
            self.config.gate,
        )
        share_rows, node_rows = result.share_rows, result.node_rows
        if node_rows.size:
            r.unmatched_cycles[node_rows] = 0
            r.pooled[node_rows] = True
        unmatched = result.unmatched_shares
        relevant = unmatched
        if unmatched.size:
            gap = shares.state_xy_m[unmatched] - ego_xy_m
            relevant = unmatched[gap[:, 0] ** 2 + gap[:, 1] ** 2 <= self.config.relevance_radius_m**2]
        if relevant.size:
            new = NodeTable.blank(relevant.size, self.n_steps)
            new.uid[:] = self._new_uids(relevant.size)
            new.object_class[:] = shares.target_class[relevant]
            new.size_m[:] = shares.size_m[relevant]
            new.yaw_rad[:] = shares.yaw_rad[relevant]
            new.state_xy_m[:] = shares.state_xy_m[relevant]
            new.state_var_xy_m2[:] = shares.state_var_xy_m2[relevant]
            new.pooled[:] = True
            share_rows = np.concatenate([share_rows, relevant])
            node_rows = np.concatenate([node_rows, np.arange(len(r), len(r) + relevant.size)])
            self.rows = r.extend(new)
        if share_rows.size:
            self._entries.append(PoolEntry(shares, share_rows, node_rows))
        return int(result.share_rows.size), int(relevant.size)

    def gather_pools(self, rows: NDArrayInt) -> GatheredPools:
        """The pools of the given rows as padded arrays, the latest share per sender and row."""
        return self.gather_fusion_inputs(np.zeros(0, dtype=np.int64), rows).shared

    def gather_fusion_inputs(self, local_rows: NDArrayInt, shared_rows: NDArrayInt) -> FusionInputs:
        """The pools of local_rows and of shared_rows as `gather_pools` lays them out (one column
        block per sender, the same blocks for both), in one compiled pass over the pooled shares."""
        entries = self._entries
        senders = sorted({entry.shares.sender_id for entry in entries})
        code = {sender: c for c, sender in enumerate(senders)}
        f64, i64 = np.float64, np.int64
        if entries:
            n_pairs = [entry.node_rows.size for entry in entries]
            shares = PooledShares(
                np.array([code[entry.shares.sender_id] for entry in entries], dtype=i64),
                np.array([entry.shares.times_s.size for entry in entries], dtype=i64),
                np.array([entry.shares.n_targets for entry in entries], dtype=i64),
                np.concatenate([entry.shares.times_s for entry in entries], dtype=f64),
                np.concatenate([entry.shares.mean_xy_m.reshape(-1) for entry in entries], dtype=f64),
                np.concatenate([entry.shares.var_xy_m2.reshape(-1) for entry in entries], dtype=f64),
                np.concatenate([entry.shares.state_xy_m for entry in entries], dtype=f64),
                np.concatenate([entry.shares.state_var_xy_m2 for entry in entries], dtype=f64),
                np.repeat(np.arange(len(entries), dtype=i64), n_pairs),
                np.concatenate([entry.share_rows for entry in entries], dtype=i64),
                np.concatenate([entry.node_rows for entry in entries], dtype=i64),
            )
        else:
            shares = _NO_SHARES
        request = GatherRequest(len(self.rows), kernel_array(local_rows, i64), kernel_array(shared_rows, i64), len(senders))
        times_l, mean_l, var_l, mask_l, times_s, mean_s, var_s, mask_s, n_senders, state, state_var, floor, valid = _gather(request, shares)
        return FusionInputs(
            local=_pooled_samples(times_l, mean_l, var_l, mask_l, valid),
            shared=GatheredPools(times_s, mean_s, var_s, mask_s, n_senders, state, state_var),
            shared_pooled=_pooled_samples(times_s, mean_s, var_s, mask_s, valid),
            shared_variance_floor=floor,
        )

    def pooled_senders(self) -> list[tuple[str, NDArrayInt]]:
        """Per packet pooled this cycle, in arrival order: its sender and the rows its shares went to."""
        return [(entry.shares.sender_id, entry.node_rows) for entry in self._entries]

    def reset_pools(self) -> None:
        r = self.rows
        r.unmatched_cycles += (r.category == int(Category.S)) & ~r.pooled  # +1 where unpooled S, no fancy index
        r.pooled[:] = False
        self._entries = []


class PooledShares(NamedTuple):
    """The shares pooled this cycle, flattened per entry (one packet's aligned shares) for `_gather`:
    per entry e (E,) its sender code, samples S_e and targets K_e; the entries' times (sum S_e,),
    means and variances (sum K_e S_e 2,) and current states (sum K_e, 2) one after the other; per
    pooled share (P,) its entry, its row in the entry and its node row, in entry order."""

    entry_sender: NDArrayInt
    entry_steps: NDArrayInt
    entry_targets: NDArrayInt
    times_s: NDArrayFloat
    mean_xy_m: NDArrayFloat
    var_xy_m2: NDArrayFloat
    state_xy_m: NDArrayFloat
    state_var_xy_m2: NDArrayFloat
    pair_entry: NDArrayInt
    pair_share: NDArrayInt
    pair_node: NDArrayInt


_NO_SHARES = PooledShares(
    *(np.zeros(0, dtype=np.int64),) * 3,
    np.zeros(0),
    np.zeros(0),
    np.zeros(0),
    np.zeros((0, 2)),
    np.zeros((0, 2)),
    *(np.zeros(0, dtype=np.int64),) * 3,
)


class GatherRequest(NamedTuple):
    n_table: int  # rows in the node table
    local_rows: NDArrayInt  # (N_L,) rows fused as Category L
    shared_rows: NDArrayInt  # (N_S,) rows fused as Category S
    n_senders: int


@njit(cache=True, nogil=True)
def _gather(request, shares):
    """`PredictionMap.gather_fusion_inputs` on the flattened shares: the latest share per (row,
    sender) is used, a later entry overwrites. Returns the local pools, the shared pools, per shared
    row the number of senders, the inverse-variance state and its variance (inf where no share) and
    the variance floor, and whether every value is finite with positive real variances."""
    local_rows, shared_rows, n_senders = request.local_rows, request.shared_rows, request.n_senders
    e_sender, e_steps, e_targets = shares.entry_sender, shares.entry_steps, shares.entry_targets
    times, mean, var, state, state_var = shares.times_s, shares.mean_xy_m, shares.var_xy_m2, shares.state_xy_m, shares.state_var_xy_m2
    pair_entry, pair_share, pair_node = shares.pair_entry, shares.pair_share, shares.pair_node
    nl, ns = local_rows.size, shared_rows.size
    n = nl + ns
    n_entries = e_sender.size
    pos_of_row = np.full(request.n_table, -1, dtype=np.int64)
    for i in range(nl):
        pos_of_row[local_rows[i]] = i
    for i in range(ns):
        pos_of_row[shared_rows[i]] = nl + i
    latest = np.full((n, max(n_senders, 1)), -1, dtype=np.int64)
    for p in range(pair_entry.size):
        pos = pos_of_row[pair_node[p]]
        if pos >= 0:
            latest[pos, e_sender[pair_entry[p]]] = pair_entry[p]
    # column blocks: per sender the widest of its entries that still contribute a share
    width = np.zeros(max(n_senders, 1), dtype=np.int64)
    for p in range(pair_entry.size):
        pos = pos_of_row[pair_node[p]]
        e = pair_entry[p]
        if pos >= 0 and latest[pos, e_sender[e]] == e:
            width[e_sender[e]] = max(width[e_sender[e]], e_steps[e])
    offset = np.zeros(width.size + 1, dtype=np.int64)
    for c in range(width.size):
        offset[c + 1] = offset[c] + width[c]
    m = offset[width.size] if n_senders else 0
    t_off = np.zeros(n_entries + 1, dtype=np.int64)
    s_off = np.zeros(n_entries + 1, dtype=np.int64)
    k_off = np.zeros(n_entries + 1, dtype=np.int64)
    for e in range(n_entries):
        t_off[e + 1] = t_off[e] + e_steps[e]
        s_off[e + 1] = s_off[e] + e_targets[e] * e_steps[e] * 2
        k_off[e + 1] = k_off[e] + e_targets[e]
    times_l, mean_l, var_l, mask_l = np.zeros((nl, m)), np.zeros((nl, m, 2)), np.ones((nl, m, 2)), np.zeros((nl, m), dtype=np.bool_)
    times_s, mean_s, var_s, mask_s = np.zeros((ns, m)), np.zeros((ns, m, 2)), np.ones((ns, m, 2)), np.zeros((ns, m), dtype=np.bool_)
    weight_sum = np.zeros((n, 2))
    weighted = np.zeros((n, 2))
    valid = True
    for p in range(pair_entry.size):
        pos = pos_of_row[pair_node[p]]
        e = pair_entry[p]
        if pos < 0 or latest[pos, e_sender[e]] != e:
            continue
        steps = e_steps[e]
        col = offset[e_sender[e]]
        base = s_off[e] + pair_share[p] * steps * 2
        local = pos < nl
        r = pos if local else pos - nl
        tt, mm, vv, mk = (times_l, mean_l, var_l, mask_l) if local else (times_s, mean_s, var_s, mask_s)
        for j in range(steps):
            t = times[t_off[e] + j]
            mx, my = mean[base + 2 * j], mean[base + 2 * j + 1]
            vx, vy = var[base + 2 * j], var[base + 2 * j + 1]
            valid &= (
                math.isfinite(t) and math.isfinite(mx) and math.isfinite(my) and vx > 0.0 and vy > 0.0 and vx < math.inf and vy < math.inf
            )
            tt[r, col + j], mm[r, col + j, 0], mm[r, col + j, 1], vv[r, col + j, 0], vv[r, col + j, 1] = t, mx, my, vx, vy
            mk[r, col + j] = True
        share = k_off[e] + pair_share[p]
        for a in range(2):
            w = 1.0 / max(state_var[share, a], 1e-9)
            weight_sum[pos, a] += w  # positions are unique within one packet (one-to-one association)
            weighted[pos, a] += w * state[share, a]
    n_senders_s = np.zeros(ns, dtype=np.int64)
    state_s, state_var_s, floor_s = np.zeros((ns, 2)), np.empty((ns, 2)), np.empty((ns, 2))
    for r in range(ns):
        pos = nl + r
        for c in range(latest.shape[1]):
            if latest[pos, c] >= 0:
                n_senders_s[r] += 1
        for a in range(2):
            has = weight_sum[pos, a] > 0.0
            safe = weight_sum[pos, a] if has else 1.0
            state_s[r, a] = weighted[pos, a] / safe if has else 0.0
            state_var_s[r, a] = 1.0 / safe if has else math.inf
            smallest = math.inf
            for j in range(m):
                if mask_s[r, j]:
                    smallest = min(smallest, var_s[r, j, a])
            f = smallest / max(n_senders_s[r], 1)
            floor_s[r, a] = f if math.isfinite(f) else 0.0
    return times_l, mean_l, var_l, mask_l, times_s, mean_s, var_s, mask_s, n_senders_s, state_s, state_var_s, floor_s, valid


@njit(cache=True, nogil=True)
def _match_by_track(category, track_id, target_id, l_category):
    """(K,) row of the Category L node of each local target by track id (the first such row), -1 if none."""
    node_row = np.full(target_id.size, -1, dtype=np.int64)
    for i in range(target_id.size):
        for row in range(category.size):
            if category[row] == l_category and track_id[row] == target_id[i]:
                node_row[i] = row
                break
    return node_row


@njit(cache=True, nogil=True)
def _write_rows(rows, src_rows, flat_dst, flat_src, pair_dst, pair_src, track_dst, track_src):
    """Copy the local targets src_rows into the node rows `rows` (`PredictionMap._write_local`):
    flat_dst = (track_id, object_class, yaw_rad, has_local) from flat_src = (target_id,
    target_class, yaw_rad); pair_dst / pair_src (size, state, state variance) per row; track_dst /
    track_src (local forecast mean, variance) (H, 2) per row."""
    track_id, object_class, yaw, has_local = flat_dst
    target_id, target_class, target_yaw = flat_src
    for q in range(rows.size):
        row, src = rows[q], src_rows[q]
        track_id[row] = target_id[src]
        object_class[row] = target_class[src]
        yaw[row] = target_yaw[src]
        has_local[row] = True
        for a in range(3):
            dst_arr, src_arr = pair_dst[a], pair_src[a]
            for c in range(dst_arr.shape[1]):
                dst_arr[row, c] = src_arr[src, c]
        for a in range(2):
            dst_arr, src_arr = track_dst[a], track_src[a]
            for h in range(dst_arr.shape[1]):
                for c in range(2):
                    dst_arr[row, h, c] = src_arr[src, h, c]


def warm_up_kernels() -> None:
    """Compile or load this module's kernels with the argument types of a real cycle (part of the
    "collaboration" warm-up step, see `vehicle_agent.compiled`)."""
    table = NodeTable.blank(1, 1)
    one = np.zeros(1, dtype=np.int64)
    _match_by_track(table.category, table.track_id, one, int(Category.L))
    _write_rows(
        one, one, (table.track_id, table.object_class, table.yaw_rad, table.has_local), (one, one, np.zeros(1)),
        (table.size_m, table.state_xy_m, table.state_var_xy_m2), (np.zeros((1, 3)), np.zeros((1, 2)), np.zeros((1, 2))),
        (table.local_mean_xy_m, table.local_var_xy_m2), (np.zeros((1, 1, 2)), np.zeros((1, 1, 2))),
    )  # fmt: skip
    PredictionMap(MapConfig()).gather_fusion_inputs(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
