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

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from vehicle_agent.collaboration.alignment import AlignedShares
from vehicle_agent.collaboration.association import associate
from vehicle_agent.config import MapConfig
from vehicle_agent.prediction.forecast import ForecastSet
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
        return NodeTable(**{f.name: getattr(self, f.name)[rows] for f in dataclasses.fields(self)})

    def extend(self, other: NodeTable) -> NodeTable:
        return NodeTable(**{f.name: np.concatenate([getattr(self, f.name), getattr(other, f.name)]) for f in dataclasses.fields(self)})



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

    def take(self, rows: slice | NDArrayInt) -> GatheredPools:
        return GatheredPools(**{f.name: getattr(self, f.name)[rows] for f in dataclasses.fields(self)})


class PredictionMap:
    def __init__(self, config: MapConfig) -> None:
        self.config = config
        self.rows = NodeTable.empty(0)
        self.n_steps = 0
        self._next_uid = 0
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
                    s.sender_id, s.times_s, s.mean_xy_m[share_row], s.var_xy_m2[share_row], s.state_xy_m[share_row], s.state_var_xy_m2[share_row]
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
        k = local.n_targets
        is_l = r.category == int(Category.L)
        # Match by track id: row of the L node of each local target, -1 when none.
        node_row = np.full(k, -1, dtype=np.int64)
        l_rows = np.flatnonzero(is_l)
        if k and l_rows.size:
            order = np.argsort(r.track_id[l_rows], kind="stable")
            sorted_ids = r.track_id[l_rows][order]
            pos = np.minimum(np.searchsorted(sorted_ids, local.target_id), sorted_ids.size - 1)
            hit = sorted_ids[pos] == local.target_id
            node_row[hit] = l_rows[order[pos[hit]]]

        # Unmatched predictions promote the nearest S node within the match threshold.
        unmatched = np.flatnonzero(node_row < 0)
        s_rows = np.flatnonzero(~is_l)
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
                unmatched = np.flatnonzero(node_row < 0)

        matched = np.flatnonzero(node_row >= 0)
        self._write_local(node_row[matched], local, matched, track_state_var_xy_m2)

        # L nodes whose track is gone, and S nodes unmatched for too long, leave the map.
        keep = np.ones(len(r), dtype=bool)
        keep[r.category == int(Category.L)] = False
        keep[node_row[matched]] = True
        keep &= ~((r.category == int(Category.S)) & (r.unmatched_cycles > self.config.s_expiry_cycles))
        if not keep.all():
            self.rows = r.take(keep)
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
        r.track_id[rows] = local.target_id[local_rows]
        r.object_class[rows] = local.target_class[local_rows]
        r.size_m[rows] = local.size_m[local_rows]
        r.yaw_rad[rows] = local.yaw_rad[local_rows]
        r.state_xy_m[rows] = local.state_xy_m[local_rows]
        r.state_var_xy_m2[rows] = state_var[local_rows]
        r.has_local[rows] = True
        r.local_mean_xy_m[rows] = local.mean_xy_m[local_rows]
        r.local_var_xy_m2[rows] = local.var_xy_m2[local_rows]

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
        result = associate(r.state_xy_m, r.state_var_xy_m2, r.object_class, shares.state_xy_m, shares.state_var_xy_m2, shares.target_class, self.config.gate)
        r.unmatched_cycles[result.node_rows] = 0
        r.pooled[result.node_rows] = True
        share_rows, node_rows = [result.share_rows], [result.node_rows]
        unmatched = result.unmatched_shares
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
            node_rows.append(np.arange(len(r), len(r) + relevant.size))
            self.rows = r.extend(new)
            share_rows.append(relevant)
        if result.share_rows.size or relevant.size:
            self._entries.append(PoolEntry(shares, np.concatenate(share_rows), np.concatenate(node_rows)))
        return int(result.share_rows.size), int(relevant.size)

    def gather_pools(self, rows: NDArrayInt) -> GatheredPools:
        """The pools of the given rows as padded arrays, the latest share per sender and row."""
        n = rows.size
        position_of_row = np.full(len(self.rows), -1, dtype=np.int64)
        position_of_row[rows] = np.arange(n)
        senders = sorted({entry.shares.sender_id for entry in self._entries})
        code = {sender: c for c, sender in enumerate(senders)}
        used = []  # (entry, code, positions, share rows) with every row's superseded shares left out
        latest = np.full((n, len(senders)), -1, dtype=np.int64)
        for index, entry in enumerate(self._entries):
            pos = position_of_row[entry.node_rows]
            latest[pos[pos >= 0], code[entry.shares.sender_id]] = index  # a later packet overwrites
        for index, entry in enumerate(self._entries):
            c = code[entry.shares.sender_id]
            pos = position_of_row[entry.node_rows]
            use = pos >= 0
            use[use] = latest[pos[use], c] == index
            if use.any():
                used.append((entry, c, pos[use], entry.share_rows[use]))
        width = np.zeros(len(senders), dtype=np.int64)
        for entry, c, _, _ in used:
            width[c] = max(width[c], entry.shares.times_s.size)
        offset = [0, *np.cumsum(width).tolist()]
        m = offset[-1]
        times, mean, var, mask = np.zeros((n, m)), np.zeros((n, m, 2)), np.ones((n, m, 2)), np.zeros((n, m), dtype=bool)
        weight_sum, weighted = np.zeros((n, 2)), np.zeros((n, 2))
        for entry, c, pos, share_rows in used:
            s = entry.shares
            cols = slice(offset[c], offset[c] + s.times_s.size)
            times[pos, cols] = s.times_s
            mean[pos, cols] = s.mean_xy_m[share_rows]
            var[pos, cols] = s.var_xy_m2[share_rows]
            mask[pos, cols] = True
            w = 1.0 / np.maximum(s.state_var_xy_m2[share_rows], 1e-9)
            weight_sum[pos] += w  # positions are unique within one packet (one-to-one association)
            weighted[pos] += w * s.state_xy_m[share_rows]
        has = weight_sum > 0.0
        safe = np.where(has, weight_sum, 1.0)
        return GatheredPools(times, mean, var, mask, (latest >= 0).sum(axis=1), np.where(has, weighted / safe, 0.0), np.where(has, 1.0 / safe, np.inf))

    def reset_pools(self) -> None:
        r = self.rows
        r.unmatched_cycles[(r.category == int(Category.S)) & ~r.pooled] += 1
        r.pooled[:] = False
        self._entries = []

