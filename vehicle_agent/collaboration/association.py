"""Spatial association of aligned shares to prediction-map nodes (paper section 3.1).

A globally optimal one-to-one assignment (Hungarian, scipy) on Euclidean distance between
current states, under a Euclidean gate, an optional Mahalanobis gate that uses both
uncertainties, and class consistency. The output is the matched set M (share -> node) and the
unmatched set U (shares that matched nothing).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import linear_sum_assignment

from vehicle_agent.config import AssociationGate
from vehicle_agent.typing import NDArrayFloat, NDArrayInt

_FORBIDDEN = 1e9


@dataclasses.dataclass(frozen=True, eq=False)
class Association:
    share_rows: NDArrayInt  # (P,) matched shares (M) ...
    node_rows: NDArrayInt  # (P,) ... and their nodes
    unmatched_shares: NDArrayInt  # (U,)


def associate(
    node_xy_m: NDArrayFloat,
    node_var_xy_m2: NDArrayFloat,
    node_class: NDArrayInt,
    share_xy_m: NDArrayFloat,
    share_var_xy_m2: NDArrayFloat,
    share_class: NDArrayInt,
    gate: AssociationGate,
) -> Association:
    """Match (K,) shares to (N,) nodes one-to-one; shapes (N, 2), (N, 2), (N,), (K, 2), (K, 2), (K,)."""
    k, n = share_xy_m.shape[0], node_xy_m.shape[0]
    none = np.zeros(0, dtype=np.int64)
    if k == 0 or n == 0:
        return Association(none, none, np.arange(k, dtype=np.int64))
    # per coordinate on (K, N): broadcasting over a trailing axis of 2 is several times slower
    dx = share_xy_m[:, 0, None] - node_xy_m[None, :, 0]
    dy = share_xy_m[:, 1, None] - node_xy_m[None, :, 1]
    distance_sq = dx * dx + dy * dy
    share_rows, node_rows = np.nonzero((distance_sq <= gate.euclidean_m**2) & (share_class[:, None] == node_class[None, :]))
    if gate.mahalanobis_sq is not None and share_rows.size:
        # only the pairs inside the Euclidean gate: a handful out of K x N
        var = np.maximum(share_var_xy_m2[share_rows] + node_var_xy_m2[node_rows], gate.variance_floor_m2)
        gx, gy = dx[share_rows, node_rows], dy[share_rows, node_rows]
        inside = gx * gx / var[:, 0] + gy * gy / var[:, 1] <= gate.mahalanobis_sq
        share_rows, node_rows = share_rows[inside], node_rows[inside]
    if share_rows.size == 0:
        return Association(none, none, np.arange(k, dtype=np.int64))
    # Only shares and nodes with at least one admissible pair enter the assignment problem.
    share_used, node_used = np.zeros(k, dtype=bool), np.zeros(n, dtype=bool)
    share_used[share_rows], node_used[node_rows] = True, True
    share_idx, node_idx = np.flatnonzero(share_used), np.flatnonzero(node_used)
    cost = np.full((share_idx.size, node_idx.size), _FORBIDDEN)
    cost[np.cumsum(share_used)[share_rows] - 1, np.cumsum(node_used)[node_rows] - 1] = np.sqrt(distance_sq[share_rows, node_rows])
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] < _FORBIDDEN
    rows, cols = share_idx[rows[ok]], node_idx[cols[ok]]
    matched_share = np.zeros(k, dtype=bool)
    matched_share[rows] = True
    return Association(rows.astype(np.int64), cols.astype(np.int64), np.flatnonzero(~matched_share))
