"""The agent-level prediction map Pi_i of paper section 3.1, updated by Algorithms 1 and 2.

Category L nodes are the receiver's own tracks (local forecast, pool of shares, fused
forecast); Category S nodes are targets known only from shares. Algorithm 1 (update by
predictor) runs whenever the receiver predicts; Algorithm 2 (update by association) runs for
every aligned packet; pools hold at most one share per sender (the latest) and are reset by
`reset_pools` after each fusion step.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np
from scipy.optimize import linear_sum_assignment

from vehicle_agent.collaboration.alignment import AlignedShares
from vehicle_agent.collaboration.association import associate
from vehicle_agent.config import MapConfig
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.typing import NDArrayFloat


class Category(enum.IntEnum):
    L = 0  # observed locally
    S = 1  # known only from shares


@dataclasses.dataclass
class Share:
    """One sender's aligned forecast of one node (times in seconds after the receiver's t_i)."""

    sender_id: str
    times_s: NDArrayFloat  # (S,)
    mean_xy_m: NDArrayFloat  # (S, 2)
    var_xy_m2: NDArrayFloat  # (S, 2)
    state_xy_m: NDArrayFloat  # (2,)
    state_var_xy_m2: NDArrayFloat  # (2,)


@dataclasses.dataclass
class Node:
    uid: int  # stable map-internal identity (fusion caches key on it)
    category: Category
    track_id: int | None  # the receiver's track id (L nodes, and S nodes once promoted)
    object_class: int
    size_m: NDArrayFloat  # (3,)
    yaw_rad: float
    state_xy_m: NDArrayFloat  # (2,) at the last prediction time
    state_var_xy_m2: NDArrayFloat  # (2,)
    local_mean_xy_m: NDArrayFloat | None = None  # (H, 2) on the receiver's timeline (L only)
    local_var_xy_m2: NDArrayFloat | None = None
    fused_mean_xy_m: NDArrayFloat | None = None  # (H, 2) on the receiver's timeline
    fused_var_xy_m2: NDArrayFloat | None = None
    fused_time_ns: int | None = None  # prediction time the fused forecast is anchored at
    pool: dict[str, Share] = dataclasses.field(default_factory=dict)
    unmatched_cycles: int = 0  # S nodes: consecutive cycles without a matching share


class PredictionMap:
    def __init__(self, config: MapConfig) -> None:
        self.config = config
        self.nodes: dict[int, Node] = {}
        self._next_uid = 0

    def _new_uid(self) -> int:
        self._next_uid += 1
        return self._next_uid

    def nodes_of(self, category: Category) -> list[Node]:
        return [node for node in self.nodes.values() if node.category is category]

    # --- Algorithm 1 ------------------------------------------------------------------------

    def update_by_predictor(self, local: ForecastSet, track_state_var_xy_m2: NDArrayFloat) -> None:
        """Merge the receiver's local forecasts (K targets) into the map.

        track_state_var_xy_m2: (K, 2) position variance of each track's current state.
        """
        by_track = {node.track_id: node for node in self.nodes.values() if node.category is Category.L}
        matched_tracks: set[int] = set()
        unmatched_rows: list[int] = []
        for row, track_id in enumerate(local.target_id.tolist()):
            node = by_track.get(track_id)
            if node is None:
                unmatched_rows.append(row)
            else:
                self._set_local(node, local, row, track_state_var_xy_m2)
                matched_tracks.add(track_id)

        # Unmatched predictions promote the nearest S node within the match threshold.
        s_nodes = self.nodes_of(Category.S)
        if unmatched_rows and s_nodes:
            rows = np.asarray(unmatched_rows)
            s_xy = np.array([node.state_xy_m for node in s_nodes])
            distance = np.linalg.norm(local.state_xy_m[rows][:, None, :] - s_xy[None], axis=2)
            same_class = local.target_class[rows][:, None] == np.array([node.object_class for node in s_nodes])[None]
            allowed = (distance <= self.config.match_threshold_m) & same_class
            if np.any(allowed):
                p_rows, s_cols = linear_sum_assignment(np.where(allowed, distance, 1e9))
                promoted = set()
                for p, s in zip(p_rows.tolist(), s_cols.tolist()):
                    if not allowed[p, s]:
                        continue
                    node = s_nodes[s]
                    node.category = Category.L
                    node.track_id = int(local.target_id[rows[p]])
                    node.unmatched_cycles = 0
                    self._set_local(node, local, int(rows[p]), track_state_var_xy_m2)
                    matched_tracks.add(node.track_id)
                    promoted.add(int(rows[p]))
                unmatched_rows = [row for row in unmatched_rows if row not in promoted]

        # L nodes whose track is gone, and S nodes unmatched for too long, leave the map.
        for uid, node in list(self.nodes.items()):
            if node.category is Category.L and node.track_id not in matched_tracks:
                del self.nodes[uid]
            elif node.category is Category.S and node.unmatched_cycles > self.config.s_expiry_cycles:
                del self.nodes[uid]

        for row in unmatched_rows:
            node = Node(
                uid=self._new_uid(), category=Category.L, track_id=int(local.target_id[row]), object_class=int(local.target_class[row]),
                size_m=local.size_m[row], yaw_rad=float(local.yaw_rad[row]), state_xy_m=local.state_xy_m[row], state_var_xy_m2=track_state_var_xy_m2[row],
            )
            self._set_local(node, local, row, track_state_var_xy_m2)
            self.nodes[node.uid] = node

    @staticmethod
    def _set_local(node: Node, local: ForecastSet, row: int, state_var: NDArrayFloat) -> None:
        node.state_xy_m = local.state_xy_m[row]
        node.state_var_xy_m2 = state_var[row]
        node.size_m = local.size_m[row]
        node.yaw_rad = float(local.yaw_rad[row])
        node.object_class = int(local.target_class[row])
        node.local_mean_xy_m = local.mean_xy_m[row]
        node.local_var_xy_m2 = local.var_xy_m2[row]

    # --- Algorithm 2 ------------------------------------------------------------------------

    def update_by_association(self, shares: AlignedShares, ego_xy_m: NDArrayFloat) -> tuple[int, int]:
        """Pool matched shares, create S nodes for relevant unmatched ones; (matched, created)."""
        nodes = list(self.nodes.values())
        node_xy = np.array([node.state_xy_m for node in nodes]).reshape(-1, 2)
        node_var = np.array([node.state_var_xy_m2 for node in nodes]).reshape(-1, 2)
        node_class = np.array([node.object_class for node in nodes], dtype=np.int64)
        result = associate(node_xy, node_var, node_class, shares.state_xy_m, shares.state_var_xy_m2, shares.target_class, self.config.gate)
        for share_row, node_row in zip(result.share_rows.tolist(), result.node_rows.tolist()):
            node = nodes[node_row]
            node.pool[shares.sender_id] = self._share(shares, share_row)  # the latest share per sender
            node.unmatched_cycles = 0
        created = 0
        distance_to_ego = np.linalg.norm(shares.state_xy_m[result.unmatched_shares] - ego_xy_m, axis=1)
        for share_row, distance in zip(result.unmatched_shares.tolist(), distance_to_ego.tolist()):
            if distance > self.config.relevance_radius_m:
                continue
            node = Node(
                uid=self._new_uid(), category=Category.S, track_id=None, object_class=int(shares.target_class[share_row]),
                size_m=shares.size_m[share_row], yaw_rad=float(shares.yaw_rad[share_row]),
                state_xy_m=shares.state_xy_m[share_row], state_var_xy_m2=shares.state_var_xy_m2[share_row],
            )
            node.pool[shares.sender_id] = self._share(shares, share_row)
            self.nodes[node.uid] = node
            created += 1
        return len(result.share_rows), created

    @staticmethod
    def _share(shares: AlignedShares, row: int) -> Share:
        return Share(shares.sender_id, shares.times_s, shares.mean_xy_m[row], shares.var_xy_m2[row], shares.state_xy_m[row], shares.state_var_xy_m2[row])

    def reset_pools(self) -> None:
        for node in self.nodes.values():
            if node.category is Category.S and not node.pool:
                node.unmatched_cycles += 1
            node.pool = {}
