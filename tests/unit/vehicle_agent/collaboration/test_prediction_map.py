"""Every transition of the prediction map under Algorithm 1 (predictor) and Algorithm 2 (association)."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle_agent.collaboration.alignment import AlignedShares
from vehicle_agent.collaboration.prediction_map import Category, Node, PredictionMap
from vehicle_agent.config import AssociationGate, MapConfig
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.scenario.model import ObjectClass

CAR = int(ObjectClass.CAR)
PEDESTRIAN = int(ObjectClass.PEDESTRIAN)
N_STEPS = 3
STEP_S = 0.1
TIMES_S = STEP_S * np.arange(1, N_STEPS + 1)
VELOCITY = np.array([5.0, 0.0])
EGO = np.array([0.0, 0.0])
# Euclidean-only gate so that association outcomes depend on distances stated in each test.
CONFIG = MapConfig(
    match_threshold_m=2.0, relevance_radius_m=50.0, s_expiry_cycles=2, gate=AssociationGate(euclidean_m=3.0, mahalanobis_sq=None)
)

Target = tuple[int, tuple[float, float], int]  # (id, xy, class)


def _local(*targets: Target, velocity: np.ndarray = VELOCITY) -> tuple[ForecastSet, np.ndarray]:
    """Constant-velocity local forecasts of `targets` and their (K, 2) track state variances."""
    k = len(targets)
    xy = np.array([t[1] for t in targets], dtype=np.float64).reshape(k, 2)
    forecasts = ForecastSet(
        prediction_time_ns=0,
        step_s=STEP_S,
        target_id=np.array([t[0] for t in targets], dtype=np.int64),
        target_class=np.array([t[2] for t in targets], dtype=np.int64),
        size_m=np.tile([4.5, 1.8, 1.5], (k, 1)),
        state_xy_m=xy,
        velocity_mps=np.tile(velocity, (k, 1)),
        yaw_rad=np.zeros(k),
        mean_xy_m=xy[:, None, :] + TIMES_S[None, :, None] * velocity,
        var_xy_m2=np.tile((0.05 * np.arange(1, N_STEPS + 1))[None, :, None], (k, 1, 2)),
    )
    return forecasts, np.full((k, 2), 0.02)


def _update_local(pmap: PredictionMap, *targets: Target) -> None:
    pmap.update_by_predictor(*_local(*targets))


def _shares(sender: str, *targets: Target, sequence: int = 0) -> AlignedShares:
    """An aligned packet from `sender` of CV forecasts of `targets` on the receiver's timeline."""
    k = len(targets)
    xy = np.array([t[1] for t in targets], dtype=np.float64).reshape(k, 2)
    return AlignedShares(
        sender_id=sender,
        sequence=sequence,
        target_id=np.array([t[0] for t in targets], dtype=np.int64),
        target_class=np.array([t[2] for t in targets], dtype=np.int64),
        size_m=np.tile([4.0, 1.7, 1.4], (k, 1)),
        yaw_rad=np.full(k, 0.5),
        state_xy_m=xy,
        state_var_xy_m2=np.full((k, 2), 0.1),
        times_s=TIMES_S.copy(),
        mean_xy_m=xy[:, None, :] + TIMES_S[None, :, None] * VELOCITY,
        var_xy_m2=np.full((k, N_STEPS, 2), 0.3),
    )


def _only(pmap: PredictionMap, category: Category) -> Node:
    nodes = pmap.nodes_of(category)
    assert len(nodes) == 1, f"expected one {category.name} node, got {len(nodes)}"
    return nodes[0]


def _s_node_at(pmap: PredictionMap, xy: tuple[float, float], object_class: int = CAR) -> Node:
    pmap.update_by_association(_shares("iv_9", (500, xy, object_class)), EGO)
    return _only(pmap, Category.S)


# --- Algorithm 1: Category L -----------------------------------------------------------------


def test_l_create_from_new_track() -> None:
    pmap = PredictionMap(CONFIG)
    local, var = _local((7, (10.0, 2.0), CAR))
    pmap.update_by_predictor(local, var)

    node = _only(pmap, Category.L)
    assert len(pmap.nodes) == 1 and pmap.nodes[node.uid].uid == node.uid
    assert node.track_id == 7 and node.object_class == CAR
    np.testing.assert_array_equal(node.state_xy_m, [10.0, 2.0])
    np.testing.assert_array_equal(node.state_var_xy_m2, [0.02, 0.02])
    np.testing.assert_array_equal(node.local_mean_xy_m, local.mean_xy_m[0])
    np.testing.assert_array_equal(node.local_var_xy_m2, local.var_xy_m2[0])
    assert node.pool == {} and node.fused_mean_xy_m is None


def test_l_update_keeps_uid_and_replaces_state_and_forecast() -> None:
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (7, (10.0, 2.0), CAR))
    uid = _only(pmap, Category.L).uid

    local, var = _local((7, (10.5, 2.0), CAR), velocity=np.array([4.0, 1.0]))
    var[0] = [0.3, 0.4]
    pmap.update_by_predictor(local, var)

    node = _only(pmap, Category.L)
    assert node.uid == uid and len(pmap.nodes) == 1
    np.testing.assert_array_equal(node.state_xy_m, [10.5, 2.0])
    np.testing.assert_array_equal(node.state_var_xy_m2, [0.3, 0.4])
    np.testing.assert_allclose(node.local_mean_xy_m, [[10.9, 2.1], [11.3, 2.2], [11.7, 2.3]])


def test_l_remove_when_track_missing() -> None:
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (7, (10.0, 2.0), CAR), (8, (20.0, 2.0), CAR))
    uid_8 = next(n.uid for n in pmap.nodes.values() if n.track_id == 8)

    _update_local(pmap, (8, (20.5, 2.0), CAR))

    assert [(n.uid, n.track_id) for n in pmap.nodes.values()] == [(uid_8, 8)]


def test_l_remove_all_on_empty_local_forecasts() -> None:
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (7, (10.0, 2.0), CAR))
    pmap.update_by_predictor(ForecastSet.empty(0, STEP_S, N_STEPS), np.zeros((0, 2)))
    assert pmap.nodes == {}


def test_uids_are_never_reused() -> None:
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (7, (10.0, 2.0), CAR))
    first = _only(pmap, Category.L).uid
    _update_local(pmap, (8, (10.0, 2.0), CAR))  # track 7 gone, track 8 new at the same place
    assert _only(pmap, Category.L).uid != first


# --- Algorithm 2: Category S creation --------------------------------------------------------


@pytest.mark.parametrize(
    ("ego", "share_xy", "created"),
    [
        ((0.0, 0.0), (30.0, 40.0), True),  # exactly 50 m
        ((0.0, 0.0), (30.0, 40.1), False),
        ((100.0, 0.0), (130.0, 0.0), True),
        ((100.0, 0.0), (30.0, 0.0), False),
    ],
    ids=["on-radius", "just-beyond", "near-moved-ego", "far-from-moved-ego"],
)
def test_s_create_only_within_relevance_radius(ego: tuple[float, float], share_xy: tuple[float, float], created: bool) -> None:
    pmap = PredictionMap(CONFIG)
    shares = _shares("iv_1", (31, share_xy, CAR))
    result = pmap.update_by_association(shares, np.array(ego))

    assert result == (0, 1 if created else 0)
    if not created:
        assert pmap.nodes == {}
        return
    node = _only(pmap, Category.S)
    assert node.track_id is None and node.object_class == CAR and node.local_mean_xy_m is None
    np.testing.assert_array_equal(node.state_xy_m, share_xy)
    np.testing.assert_array_equal(node.state_var_xy_m2, [0.1, 0.1])
    np.testing.assert_array_equal(node.size_m, [4.0, 1.7, 1.4])
    assert node.yaw_rad == 0.5
    assert list(node.pool) == ["iv_1"]
    share = node.pool["iv_1"]
    assert share.sender_id == "iv_1"
    np.testing.assert_array_equal(share.times_s, TIMES_S)
    np.testing.assert_array_equal(share.mean_xy_m, shares.mean_xy_m[0])
    np.testing.assert_array_equal(share.var_xy_m2, shares.var_xy_m2[0])
    np.testing.assert_array_equal(share.state_xy_m, share_xy)


def test_share_of_another_class_creates_s_node_beside_l_node() -> None:
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (7, (10.0, 2.0), CAR))
    assert pmap.update_by_association(_shares("iv_1", (31, (10.2, 2.0), PEDESTRIAN)), EGO) == (0, 1)
    assert _only(pmap, Category.L).pool == {}
    assert _only(pmap, Category.S).object_class == PEDESTRIAN


# --- Algorithm 1: Category S promotion -------------------------------------------------------


def test_s_promote_by_near_same_class_track() -> None:
    pmap = PredictionMap(CONFIG)
    s_node = _s_node_at(pmap, (10.0, 0.0))
    pmap.reset_pools()

    local, _ = _local((5, (11.0, 0.0), CAR))
    _update_local(pmap, (5, (11.0, 0.0), CAR))

    node = _only(pmap, Category.L)
    assert len(pmap.nodes) == 1
    assert node.uid == s_node.uid and node.track_id == 5 and node.unmatched_cycles == 0
    np.testing.assert_array_equal(node.state_xy_m, [11.0, 0.0])
    np.testing.assert_array_equal(node.state_var_xy_m2, [0.02, 0.02])
    np.testing.assert_array_equal(node.local_mean_xy_m, local.mean_xy_m[0])
    np.testing.assert_array_equal(node.size_m, [4.5, 1.8, 1.5])  # the local box replaces the shared one

    # The promoted node now follows its track like any L node.
    _update_local(pmap, (5, (11.5, 0.0), CAR))
    assert _only(pmap, Category.L).uid == s_node.uid


@pytest.mark.parametrize(
    ("track_xy", "track_class"),
    [((12.01, 0.0), CAR), ((10.5, 0.0), PEDESTRIAN)],
    ids=["beyond-match-threshold", "other-class"],
)
def test_s_not_promoted_creates_new_l_node(track_xy: tuple[float, float], track_class: int) -> None:
    pmap = PredictionMap(CONFIG)
    s_node = _s_node_at(pmap, (10.0, 0.0))
    pmap.reset_pools()

    _update_local(pmap, (5, track_xy, track_class))

    assert len(pmap.nodes) == 2
    assert _only(pmap, Category.S).uid == s_node.uid
    l_node = _only(pmap, Category.L)
    assert l_node.uid != s_node.uid and l_node.track_id == 5


def test_s_promote_on_the_match_threshold() -> None:
    pmap = PredictionMap(CONFIG)
    s_node = _s_node_at(pmap, (10.0, 0.0))
    _update_local(pmap, (5, (12.0, 0.0), CAR))  # exactly 2.0 m: within the threshold
    assert _only(pmap, Category.L).uid == s_node.uid and pmap.nodes_of(Category.S) == []


def test_s_promote_picks_nearest_s_node() -> None:
    pmap = PredictionMap(CONFIG)
    pmap.update_by_association(_shares("iv_1", (1, (10.0, 0.0), CAR), (2, (11.5, 0.0), CAR)), EGO)
    far, near = sorted(pmap.nodes_of(Category.S), key=lambda n: n.state_xy_m[0])

    _update_local(pmap, (5, (11.2, 0.0), CAR))

    assert _only(pmap, Category.L).uid == near.uid
    assert _only(pmap, Category.S).uid == far.uid


def test_existing_track_does_not_promote_s_node() -> None:
    # Promotion is only for predictions without a node: a known track near an S node leaves it S.
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (5, (20.0, 0.0), CAR))
    l_uid = _only(pmap, Category.L).uid
    s_node = _s_node_at(pmap, (23.5, 0.0))  # beyond the 3 m gate: not associated to the L node

    _update_local(pmap, (5, (22.5, 0.0), CAR))  # track moved to 1 m from the S node

    assert _only(pmap, Category.L).uid == l_uid
    assert _only(pmap, Category.S).uid == s_node.uid


# --- Algorithm 1: Category S expiry ----------------------------------------------------------


def _empty_predict(pmap: PredictionMap) -> None:
    pmap.update_by_predictor(ForecastSet.empty(0, STEP_S, N_STEPS), np.zeros((0, 2)))


@pytest.mark.parametrize("expiry_cycles", [0, 1, 2, 4], ids=["expiry-0", "expiry-1", "expiry-2", "expiry-4"])
def test_s_expire_after_more_than_s_expiry_cycles(expiry_cycles: int) -> None:
    pmap = PredictionMap(MapConfig(s_expiry_cycles=expiry_cycles, gate=CONFIG.gate))
    uid = _s_node_at(pmap, (10.0, 0.0)).uid
    pmap.reset_pools()  # the creation cycle had a share: it does not count
    assert pmap.nodes[uid].unmatched_cycles == 0

    for cycle in range(1, expiry_cycles + 1):
        _empty_predict(pmap)
        assert uid in pmap.nodes, f"removed after only {cycle - 1} unmatched cycles"
        pmap.reset_pools()
        assert pmap.nodes[uid].unmatched_cycles == cycle

    _empty_predict(pmap)
    assert uid in pmap.nodes  # exactly s_expiry_cycles unmatched cycles: kept
    pmap.reset_pools()
    assert uid in pmap.nodes  # the counter passed the limit, but only the predictor removes
    _empty_predict(pmap)
    assert uid not in pmap.nodes


def test_s_matching_share_resets_the_unmatched_count() -> None:
    pmap = PredictionMap(CONFIG)  # s_expiry_cycles = 2
    uid = _s_node_at(pmap, (10.0, 0.0)).uid
    pmap.reset_pools()
    for _ in range(2):
        _empty_predict(pmap)
        pmap.reset_pools()
    assert pmap.nodes[uid].unmatched_cycles == 2

    _empty_predict(pmap)
    assert pmap.update_by_association(_shares("iv_2", (3, (10.5, 0.0), CAR)), EGO) == (1, 0)
    assert pmap.nodes[uid].unmatched_cycles == 0
    pmap.reset_pools()
    _empty_predict(pmap)
    assert pmap.nodes[uid].unmatched_cycles == 0 and uid in pmap.nodes


def test_l_nodes_never_expire_by_unmatched_cycles() -> None:
    pmap = PredictionMap(MapConfig(s_expiry_cycles=0, gate=CONFIG.gate))
    _update_local(pmap, (7, (10.0, 2.0), CAR))
    uid = _only(pmap, Category.L).uid
    for _ in range(3):
        pmap.reset_pools()
        _update_local(pmap, (7, (10.0, 2.0), CAR))
    assert _only(pmap, Category.L).uid == uid


# --- Algorithm 2: pools ----------------------------------------------------------------------


def test_share_matching_l_node_goes_to_its_pool() -> None:
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (7, (10.0, 2.0), CAR))
    shares = _shares("iv_1", (31, (10.4, 2.3), CAR))

    assert pmap.update_by_association(shares, EGO) == (1, 0)

    node = _only(pmap, Category.L)
    assert len(pmap.nodes) == 1 and list(node.pool) == ["iv_1"]
    np.testing.assert_array_equal(node.pool["iv_1"].state_xy_m, [10.4, 2.3])
    np.testing.assert_array_equal(node.pool["iv_1"].mean_xy_m, shares.mean_xy_m[0])
    np.testing.assert_array_equal(node.state_xy_m, [10.0, 2.0])  # the local state is not touched


def test_same_sender_twice_in_one_cycle_keeps_only_its_latest_share() -> None:
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (7, (10.0, 2.0), CAR))
    pmap.update_by_association(_shares("iv_1", (31, (10.2, 2.0), CAR), sequence=1), EGO)
    second = _shares("iv_1", (31, (10.6, 2.0), CAR), sequence=2)
    pmap.update_by_association(second, EGO)

    pool = _only(pmap, Category.L).pool
    assert list(pool) == ["iv_1"]
    np.testing.assert_array_equal(pool["iv_1"].state_xy_m, [10.6, 2.0])
    np.testing.assert_array_equal(pool["iv_1"].mean_xy_m, second.mean_xy_m[0])


def test_two_senders_both_land_in_the_pool() -> None:
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (7, (10.0, 2.0), CAR))
    pmap.update_by_association(_shares("iv_1", (31, (10.2, 2.0), CAR)), EGO)
    pmap.update_by_association(_shares("iv_2", (4, (9.7, 2.1), CAR)), EGO)

    pool = _only(pmap, Category.L).pool
    assert sorted(pool) == ["iv_1", "iv_2"]
    np.testing.assert_array_equal(pool["iv_1"].state_xy_m, [10.2, 2.0])
    np.testing.assert_array_equal(pool["iv_2"].state_xy_m, [9.7, 2.1])


def test_reset_pools_empties_every_pool() -> None:
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (7, (10.0, 2.0), CAR))
    pmap.update_by_association(_shares("iv_1", (31, (10.2, 2.0), CAR), (32, (30.0, 0.0), CAR)), EGO)
    pmap.update_by_association(_shares("iv_2", (4, (30.3, 0.0), CAR)), EGO)
    assert all(node.pool for node in pmap.nodes.values()) and len(pmap.nodes) == 2

    pmap.reset_pools()

    assert len(pmap.nodes) == 2
    assert all(node.pool == {} for node in pmap.nodes.values())


def test_two_senders_same_unseen_target_create_one_s_node() -> None:
    pmap = PredictionMap(CONFIG)
    assert pmap.update_by_association(_shares("iv_1", (31, (25.0, 5.0), CAR)), EGO) == (0, 1)
    uid = _only(pmap, Category.S).uid
    assert pmap.update_by_association(_shares("iv_2", (4, (25.4, 5.2), CAR)), EGO) == (1, 0)

    node = _only(pmap, Category.S)
    assert node.uid == uid and len(pmap.nodes) == 1
    assert sorted(node.pool) == ["iv_1", "iv_2"]
    np.testing.assert_array_equal(node.state_xy_m, [25.0, 5.0])  # created from the first share


def test_shares_of_one_packet_split_between_l_pool_and_new_s_nodes() -> None:
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (7, (10.0, 2.0), CAR))
    shares = _shares("iv_1", (31, (10.3, 2.0), CAR), (32, (30.0, 0.0), CAR), (33, (80.0, 0.0), CAR))

    assert pmap.update_by_association(shares, EGO) == (1, 1)  # the third is beyond 50 m

    assert list(_only(pmap, Category.L).pool) == ["iv_1"]
    np.testing.assert_array_equal(_only(pmap, Category.S).state_xy_m, [30.0, 0.0])


def test_pools_follow_their_nodes_when_rows_are_removed_before_reset() -> None:
    # Pools gathered before an update by predictor that removes rows stay with their own nodes.
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (7, (10.0, 2.0), CAR), (8, (30.0, 2.0), CAR))
    pmap.update_by_association(_shares("iv_1", (31, (30.2, 2.0), CAR)), EGO)

    _update_local(pmap, (8, (30.1, 2.0), CAR))  # track 7 (row 0) leaves: track 8 moves up a row

    node = _only(pmap, Category.L)
    assert node.track_id == 8 and list(node.pool) == ["iv_1"]
    np.testing.assert_array_equal(node.pool["iv_1"].state_xy_m, [30.2, 2.0])
    pools = pmap.gather_pools(np.array([0]))
    assert pools.mask.sum() == N_STEPS and pools.n_senders.tolist() == [1]
    np.testing.assert_allclose(pools.state_xy_m, [[30.2, 2.0]])


def test_gather_pools_keeps_the_latest_share_per_sender_and_a_block_per_sender() -> None:
    pmap = PredictionMap(CONFIG)
    _update_local(pmap, (7, (10.0, 2.0), CAR), (8, (30.0, 2.0), CAR))
    pmap.update_by_association(_shares("iv_1", (31, (10.2, 2.0), CAR), (32, (30.2, 2.0), CAR), sequence=1), EGO)
    pmap.update_by_association(_shares("iv_2", (4, (9.9, 2.0), CAR)), EGO)
    latest = _shares("iv_1", (31, (10.4, 2.0), CAR), sequence=2)  # iv_1 again, only target 31
    pmap.update_by_association(latest, EGO)

    pools = pmap.gather_pools(np.array([1, 0]))  # requested order: track 8, then track 7
    assert pools.times_s.shape == (2, 2 * N_STEPS)  # one block of N_STEPS per sender, sorted ids
    assert pools.n_senders.tolist() == [1, 2]
    np.testing.assert_array_equal(pools.mask[0], [True] * N_STEPS + [False] * N_STEPS)  # iv_1's first packet
    np.testing.assert_array_equal(pools.mean_xy_m[1, :N_STEPS], latest.mean_xy_m[0])  # iv_1's latest
    # current state: inverse-variance mean of the shares' states (equal variances: plain mean)
    np.testing.assert_allclose(pools.state_xy_m[1], [(10.4 + 9.9) / 2, 2.0])
    np.testing.assert_allclose(pools.state_var_xy_m2[1], [0.05, 0.05])
