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
    if k == 0 or n == 0:
        return Association(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.arange(k, dtype=np.int64))
    dx = share_xy_m[:, None, 0] - node_xy_m[None, :, 0]  # (K, N)
    dy = share_xy_m[:, None, 1] - node_xy_m[None, :, 1]
    distance_sq = dx * dx + dy * dy
    allowed = (distance_sq <= gate.euclidean_m**2) & (share_class[:, None] == node_class[None, :])
    if gate.mahalanobis_sq is not None and allowed.any():
        var_x = np.maximum(share_var_xy_m2[:, None, 0] + node_var_xy_m2[None, :, 0], gate.variance_floor_m2)
        var_y = np.maximum(share_var_xy_m2[:, None, 1] + node_var_xy_m2[None, :, 1], gate.variance_floor_m2)
        allowed &= dx * dx / var_x + dy * dy / var_y <= gate.mahalanobis_sq
    matched_share = np.zeros(k, dtype=bool)
    if not allowed.any():
        return Association(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.arange(k, dtype=np.int64))
    # Only shares and nodes with at least one admissible pair enter the assignment problem.
    share_idx = np.flatnonzero(allowed.any(axis=1))
    node_idx = np.flatnonzero(allowed.any(axis=0))
    sub_allowed = allowed[np.ix_(share_idx, node_idx)]
    rows, cols = linear_sum_assignment(np.where(sub_allowed, np.sqrt(distance_sq[np.ix_(share_idx, node_idx)]), _FORBIDDEN))
    ok = sub_allowed[rows, cols]
    rows, cols = share_idx[rows[ok]].astype(np.int64), node_idx[cols[ok]].astype(np.int64)
    matched_share[rows] = True
    unmatched = np.flatnonzero(~matched_share).astype(np.int64)
    return Association(rows, cols, unmatched)
