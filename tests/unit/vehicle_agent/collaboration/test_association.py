"""Spatial association of shares to map nodes: Hungarian optimality, gates, class consistency."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle_agent.collaboration.association import Association, associate
from vehicle_agent.config import AssociationGate
from vehicle_agent.scenario.model import ObjectClass

CAR = int(ObjectClass.CAR)
PEDESTRIAN = int(ObjectClass.PEDESTRIAN)
EUCLIDEAN_ONLY = AssociationGate(euclidean_m=3.0, mahalanobis_sq=None)


def _xy(*points: tuple[float, float]) -> np.ndarray:
    return np.array(points, dtype=np.float64).reshape(-1, 2)


def _run(
    node_xy: np.ndarray,
    share_xy: np.ndarray,
    gate: AssociationGate = EUCLIDEAN_ONLY,
    node_var: np.ndarray | None = None,
    share_var: np.ndarray | None = None,
    node_class: list[int] | None = None,
    share_class: list[int] | None = None,
) -> Association:
    n, k = node_xy.shape[0], share_xy.shape[0]
    return associate(
        node_xy,
        np.zeros((n, 2)) if node_var is None else node_var,
        np.array([CAR] * n if node_class is None else node_class, dtype=np.int64),
        share_xy,
        np.zeros((k, 2)) if share_var is None else share_var,
        np.array([CAR] * k if share_class is None else share_class, dtype=np.int64),
        gate,
    )


def _pairs(result: Association) -> dict[int, int]:
    return dict(zip(result.share_rows.tolist(), result.node_rows.tolist()))


@pytest.mark.parametrize(
    ("euclidean_m", "expected_total_m"),
    [(3.0, 2.4), (2.0, 2.4)],
    ids=["all-pairs-gated-in", "greedy-second-pair-gated-out"],
)
def test_hungarian_beats_greedy_nearest_first(euclidean_m: float, expected_total_m: float) -> None:
    # 1-D layout: shares a=0.0, b=1.0; nodes y=2.5 (row 0), x=0.9 (row 1).
    # Greedy takes the nearest pair b-x (0.1) first, leaving a-y (2.5): total 2.6, or with a 2 m
    # gate only one match. The optimum is a-x (0.9) + b-y (1.5) = 2.4, both inside either gate.
    nodes = _xy((2.5, 0.0), (0.9, 0.0))
    shares = _xy((0.0, 0.0), (1.0, 0.0))
    result = _run(nodes, shares, gate=AssociationGate(euclidean_m=euclidean_m, mahalanobis_sq=None))

    assert _pairs(result) == {0: 1, 1: 0}
    assert result.unmatched_shares.size == 0
    total = np.linalg.norm(shares[result.share_rows] - nodes[result.node_rows], axis=1).sum()
    assert total == pytest.approx(expected_total_m)


def test_hungarian_one_to_one_when_shares_crowd_one_node() -> None:
    # Two shares both nearest to node 0: only the nearer takes it; the other goes to node 1.
    nodes = _xy((0.0, 0.0), (2.0, 0.0))
    shares = _xy((0.2, 0.0), (0.5, 0.0))
    assert _pairs(_run(nodes, shares)) == {0: 0, 1: 1}


@pytest.mark.parametrize(
    ("distance_m", "matched"),
    [(2.99, True), (3.0, True), (3.01, False)],
    ids=["just-inside", "on-the-gate", "just-outside"],
)
def test_euclidean_gate(distance_m: float, matched: bool) -> None:
    result = _run(_xy((10.0, 5.0)), _xy((10.0 + distance_m, 5.0)))
    assert _pairs(result) == ({0: 0} if matched else {})
    np.testing.assert_array_equal(result.unmatched_shares, [] if matched else [0])


@pytest.mark.parametrize(
    ("share_var", "node_var", "matched"),
    [
        ((0.5, 0.5), (0.5, 0.5), True),  # d^2 = 4 / 1.0 = 4
        ((0.1, 0.1), (0.1, 0.1), False),  # d^2 = 4 / 0.2 = 20
        ((0.25, 0.25), (0.05, 0.05), True),  # d^2 = 4 / 0.3 = 13.3: needs both variances
        ((0.25, 0.25), (0.0, 0.0), False),  # d^2 = 4 / 0.25 = 16: the share's alone is not enough
        ((0.0, 0.0), (0.25, 0.25), False),  # ... nor the node's alone
        ((0.0, 0.5), (0.0, 0.5), False),  # variance on the wrong axis: d^2 = 4 / floor 0.1 = 40
        ((0.5, 0.0), (0.5, 0.0), True),  # variance along the offset: d^2 = 4 / 1.0
    ],
    ids=["large-combined", "small-combined", "sum-admits", "share-only", "node-only", "wrong-axis", "along-offset"],
)
def test_mahalanobis_gate_uses_both_uncertainties(share_var: tuple[float, float], node_var: tuple[float, float], matched: bool) -> None:
    gate = AssociationGate(euclidean_m=3.0, mahalanobis_sq=13.8, variance_floor_m2=0.1)
    result = _run(_xy((0.0, 0.0)), _xy((2.0, 0.0)), gate=gate, node_var=_xy(node_var), share_var=_xy(share_var))
    assert _pairs(result) == ({0: 0} if matched else {})


@pytest.mark.parametrize(
    ("floor_m2", "variance_each_m2", "matched"),
    [(0.1, 0.0, True), (0.05, 0.0, False), (0.1, 0.04, True), (0.0, 0.04, False)],
    ids=["floor-0.1-zero-var", "floor-0.05-zero-var", "floor-lifts-small-sum", "no-floor-small-sum"],
)
def test_mahalanobis_variance_floor(floor_m2: float, variance_each_m2: float, matched: bool) -> None:
    # Zero variances, 1 m offset: floor 0.1 gives d^2 = 10 <= 13.8, floor 0.05 gives 20.
    # Combined 0.04 + 0.04 = 0.08 < floor, 1.1 m offset: 1.21 / 0.1 = 12.1 with the floor,
    # 1.21 / 0.08 = 15.1 without it (the floor bounds the sum, not each variance).
    gate = AssociationGate(euclidean_m=3.0, mahalanobis_sq=13.8, variance_floor_m2=floor_m2)
    offset_m = 1.0 if variance_each_m2 == 0.0 else 1.1
    var = _xy((variance_each_m2, variance_each_m2))
    result = _run(_xy((0.0, 0.0)), _xy((offset_m, 0.0)), gate=gate, node_var=var, share_var=var)
    assert _pairs(result) == ({0: 0} if matched else {})


def test_mahalanobis_disabled_with_none() -> None:
    # Zero variances and a 2.9 m offset would fail any Mahalanobis gate; with None only the
    # Euclidean gate applies.
    result = _run(_xy((0.0, 0.0)), _xy((2.9, 0.0)), gate=AssociationGate(euclidean_m=3.0, mahalanobis_sq=None, variance_floor_m2=0.0))
    assert _pairs(result) == {0: 0}
    strict = _run(_xy((0.0, 0.0)), _xy((2.9, 0.0)), gate=AssociationGate(euclidean_m=3.0, mahalanobis_sq=13.8, variance_floor_m2=0.1))
    assert _pairs(strict) == {}


def test_mahalanobis_gate_does_not_widen_euclidean_gate() -> None:
    # Huge variances admit any offset under Mahalanobis, but 3.5 m is beyond the 3 m gate.
    big = _xy((100.0, 100.0))
    result = _run(_xy((0.0, 0.0)), _xy((3.5, 0.0)), gate=AssociationGate(euclidean_m=3.0, mahalanobis_sq=13.8), node_var=big, share_var=big)
    assert _pairs(result) == {}


def test_class_consistency_skips_a_nearer_node_of_another_class() -> None:
    # A pedestrian node 0.1 m away and a car node 1 m away: the car share matches the car node.
    nodes = _xy((0.1, 0.0), (1.0, 0.0))
    result = _run(nodes, _xy((0.0, 0.0)), node_class=[PEDESTRIAN, CAR], share_class=[CAR])
    assert _pairs(result) == {0: 1}


def test_class_consistency_leaves_share_unmatched_without_same_class_node() -> None:
    result = _run(_xy((0.1, 0.0)), _xy((0.0, 0.0)), node_class=[PEDESTRIAN], share_class=[CAR])
    assert _pairs(result) == {}
    np.testing.assert_array_equal(result.unmatched_shares, [0])


def test_outputs_matched_and_unmatched_sets() -> None:
    # Shares: 0 near node 1, 1 far from everything, 2 near node 0; node 2 gets nothing.
    nodes = _xy((0.0, 0.0), (20.0, 0.0), (40.0, 0.0))
    shares = _xy((20.5, 0.0), (100.0, 0.0), (0.0, 0.5))
    result = _run(nodes, shares)

    assert result.share_rows.dtype == np.int64 and result.node_rows.dtype == np.int64 and result.unmatched_shares.dtype == np.int64
    assert _pairs(result) == {0: 1, 2: 0}
    np.testing.assert_array_equal(result.unmatched_shares, [1])
    # M and U partition the shares.
    assert sorted(result.share_rows.tolist() + result.unmatched_shares.tolist()) == [0, 1, 2]


def test_more_shares_than_nodes_leaves_the_worse_unmatched() -> None:
    result = _run(_xy((0.0, 0.0)), _xy((1.0, 0.0), (0.5, 0.0)))
    assert _pairs(result) == {1: 0}
    np.testing.assert_array_equal(result.unmatched_shares, [0])


@pytest.mark.parametrize(("n_nodes", "n_shares"), [(0, 0), (0, 3), (2, 0)], ids=["both-empty", "no-nodes", "no-shares"])
def test_empty_inputs(n_nodes: int, n_shares: int) -> None:
    nodes = _xy(*[(float(i), 0.0) for i in range(n_nodes)])
    shares = _xy(*[(float(i), 0.0) for i in range(n_shares)])
    result = _run(nodes, shares)
    assert result.share_rows.size == 0 and result.node_rows.size == 0
    np.testing.assert_array_equal(result.unmatched_shares, np.arange(n_shares))
    assert result.unmatched_shares.dtype == np.int64
