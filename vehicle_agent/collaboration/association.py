"""Spatial association of aligned shares to prediction-map nodes (paper section 3.1).

A globally optimal one-to-one assignment (Hungarian, scipy) on Euclidean distance between
current states, under a Euclidean gate, an optional Mahalanobis gate that uses both
uncertainties, and class consistency. The output is the matched set M (share -> node) and the
unmatched set U (shares that matched nothing).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numba import njit

from vehicle_agent.compiled import kernel_array
from vehicle_agent.config import AssociationGate
from vehicle_agent.scipy_parts import linear_sum_assignment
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
    # one compiled pass over the K x N pairs (the numpy version was ~15 small array operations
    # per packet); fixed dtypes and layouts so that a single specialization serves every call
    cost, share_idx, node_idx, pairs_only = _admissible_costs(
        kernel_array(share_xy_m), kernel_array(share_var_xy_m2), kernel_array(share_class, np.int64),
        kernel_array(node_xy_m), kernel_array(node_var_xy_m2), kernel_array(node_class, np.int64),
        float(gate.euclidean_m) ** 2, -1.0 if gate.mahalanobis_sq is None else float(gate.mahalanobis_sq), float(gate.variance_floor_m2),
    )  # fmt: skip
    if share_idx.size == 0:
        return Association(none, none, np.arange(k, dtype=np.int64))
    if pairs_only:  # every admissible pair is the only one of its share and of its node: the optimum
        rows, cols = share_idx, node_idx
    else:
        rows, cols = linear_sum_assignment(cost)
        ok = cost[rows, cols] < _FORBIDDEN
        rows, cols = share_idx[rows[ok]], node_idx[cols[ok]]
    matched_share = np.zeros(k, dtype=bool)
    matched_share[rows] = True
    return Association(rows, cols, (~matched_share).nonzero()[0])


@njit(cache=True, nogil=True)
def _admissible_costs(share_xy, share_var, share_class, node_xy, node_var, node_class, euclidean_sq, mahalanobis_sq, variance_floor):
    """Assignment costs of the shares and nodes that have at least one admissible pair (Euclidean
    gate, Mahalanobis gate on the summed variances floored per axis unless mahalanobis_sq < 0,
    same class): (A, B) Euclidean distances, _FORBIDDEN where not admissible, the (A,) share and
    (B,) node indices of its rows and columns, and whether the admissible pairs are disjoint (each
    share and each node in exactly one): then A = B, pair a is (share_idx[a], node_idx[a]) and it
    is the assignment (any other uses a forbidden pair), no solver needed."""
    k, n = share_xy.shape[0], node_xy.shape[0]
    full = np.empty((k, n))
    share_used = np.zeros(k, dtype=np.bool_)
    node_used = np.zeros(n, dtype=np.bool_)
    for i in range(k):
        for j in range(n):
            full[i, j] = _FORBIDDEN
            if share_class[i] != node_class[j]:
                continue
            dx = share_xy[i, 0] - node_xy[j, 0]
            dy = share_xy[i, 1] - node_xy[j, 1]
            distance_sq = dx * dx + dy * dy
            if not distance_sq <= euclidean_sq:
                continue
            if mahalanobis_sq >= 0.0:
                var_x = max(share_var[i, 0] + node_var[j, 0], variance_floor)
                var_y = max(share_var[i, 1] + node_var[j, 1], variance_floor)
                if not dx * dx / var_x + dy * dy / var_y <= mahalanobis_sq:
                    continue
            full[i, j] = math.sqrt(distance_sq)
            share_used[i] = True
            node_used[j] = True
    share_deg = np.zeros(k, dtype=np.int64)
    node_deg = np.zeros(n, dtype=np.int64)
    partner = np.full(k, -1, dtype=np.int64)
    for i in range(k):
        for j in range(n):
            if full[i, j] < _FORBIDDEN:
                share_deg[i] += 1
                node_deg[j] += 1
                partner[i] = j
    disjoint = True
    for i in range(k):
        if share_deg[i] > 1 or (share_deg[i] == 1 and node_deg[partner[i]] != 1):
            disjoint = False
            break
    share_idx = np.flatnonzero(share_used)
    if disjoint:
        return np.empty((0, 0)), share_idx, partner[share_idx], True
    node_idx = np.flatnonzero(node_used)
    cost = np.empty((share_idx.size, node_idx.size))
    for a in range(share_idx.size):
        for b in range(node_idx.size):
            cost[a, b] = full[share_idx[a], node_idx[b]]
    return cost, share_idx, node_idx, False
