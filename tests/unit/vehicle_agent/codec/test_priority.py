"""The budget rule: nearest the nearest peer first, staleness credit, no starvation."""

from __future__ import annotations

import numpy as np

from vehicle_agent.codec.priority import STALENESS_CREDIT_M, LeftOutTracker, priority_order
from vehicle_agent.prediction.forecast import ForecastSet


def _at(xy: list[tuple[float, float]], ids: list[int] | None = None) -> ForecastSet:
    n = len(xy)
    state = np.array(xy, dtype=np.float64).reshape(n, 2)
    return ForecastSet(
        prediction_time_ns=0,
        step_s=0.1,
        target_id=np.array(ids if ids is not None else range(n), dtype=np.int64),
        target_class=np.zeros(n, dtype=np.int64),
        size_m=np.ones((n, 3)),
        state_xy_m=state,
        velocity_mps=np.zeros((n, 2)),
        yaw_rad=np.zeros(n),
        mean_xy_m=np.repeat(state[:, None, :], 3, axis=1),
        var_xy_m2=np.ones((n, 3, 2)),
    )


def test_nearest_to_the_nearest_peer_first() -> None:
    forecasts = _at([(100, 0), (0, 5), (52, 0), (-30, 0)])
    peers = np.array([[0.0, 0.0], [50.0, 0.0]])
    np.testing.assert_array_equal(priority_order(forecasts, peers), [2, 1, 3, 0])


def test_staleness_counts_as_metres_nearer() -> None:
    forecasts = _at([(10, 0), (35, 0)])
    peers = np.zeros((1, 2))
    np.testing.assert_array_equal(priority_order(forecasts, peers, np.array([0, 2])), [0, 1])  # 35 - 20 = 15 > 10
    np.testing.assert_array_equal(priority_order(forecasts, peers, np.array([0, 3])), [1, 0])  # 35 - 30 = 5 < 10
    assert STALENESS_CREDIT_M == 10.0


def test_without_peers_the_sender_is_the_reference_then_staleness_alone() -> None:
    forecasts = _at([(10, 0), (2, 0), (5, 0)])
    np.testing.assert_array_equal(priority_order(forecasts, np.zeros((0, 2)), sender_xy_m=np.array([0.0, 0.0])), [1, 2, 0])
    np.testing.assert_array_equal(priority_order(forecasts, np.zeros((0, 2)), np.array([0, 4, 1])), [1, 2, 0])
    np.testing.assert_array_equal(priority_order(forecasts, np.zeros((0, 2))), [0, 1, 2])  # stable ties
    assert priority_order(_at([]), np.zeros((0, 2))).shape == (0,)


def test_tracker_counts_by_id_and_forgets_absent_ids() -> None:
    tracker = LeftOutTracker()
    ids = np.array([7, 3, 9])
    np.testing.assert_array_equal(tracker.packets_since_sent(ids), [0, 0, 0])
    tracker.record(ids, np.array([1]))
    np.testing.assert_array_equal(tracker.packets_since_sent(np.array([9, 7, 3, 11])), [1, 1, 0, 0])
    tracker.record(np.array([9, 3]), np.array([1]))  # 7 gone; 9 left out again; 3 sent
    np.testing.assert_array_equal(tracker.packets_since_sent(np.array([7, 9, 3])), [0, 2, 0])


def test_no_target_starves_under_a_tight_budget() -> None:
    rng = np.random.default_rng(0)
    xy = [(float(d), 0.0) for d in rng.uniform(0, 200, size=30)]
    forecasts, peers, tracker = _at(xy, ids=list(range(100, 130))), np.zeros((1, 2)), LeftOutTracker()
    last_sent = {i: 0 for i in range(30)}
    longest_wait = 0
    for packet in range(1, 200):
        order = priority_order(forecasts, peers, tracker.packets_since_sent(forecasts.target_id))
        included = np.sort(order[:5])  # room for 5 of 30 targets per packet
        tracker.record(forecasts.target_id, included)
        for i in included:
            longest_wait = max(longest_wait, packet - last_sent[int(i)])
            last_sent[int(i)] = packet
    # Whoever waited 20 packets (200 m of credit) outranks anyone just sent; the queue of those
    # drains 5 a packet, so no wait exceeds 20 + 30 / 5 packets.
    assert longest_wait <= 26
    assert all(packet >= 199 - 26 for packet in last_sent.values())


def test_distances_are_the_euclidean_norms() -> None:
    rng = np.random.default_rng(3)
    forecasts, peers = _at([tuple(p) for p in rng.normal(0.0, 40.0, (25, 2))]), rng.normal(0.0, 40.0, (3, 2))
    state = forecasts.state_xy_m
    nearest_m = np.min(np.linalg.norm(state[:, None, :] - peers[None], axis=2), axis=1)
    np.testing.assert_array_equal(priority_order(forecasts, peers), np.argsort(nearest_m, kind="stable"))
    to_sender_m = np.linalg.norm(state - peers[:1], axis=1)
    np.testing.assert_array_equal(priority_order(forecasts, np.zeros((0, 2)), sender_xy_m=peers[0]), np.argsort(to_sender_m, kind="stable"))


def test_record_with_the_counts_already_asked_for_is_the_same() -> None:
    asked, fresh = LeftOutTracker(), LeftOutTracker()
    rng = np.random.default_rng(4)
    for _ in range(20):
        ids = rng.choice(40, size=int(rng.integers(1, 15)), replace=False)
        included = rng.choice(ids.size, size=int(rng.integers(0, ids.size + 1)), replace=False)
        waited = asked.packets_since_sent(ids)
        np.testing.assert_array_equal(waited, fresh.packets_since_sent(ids))
        before = waited.copy()
        asked.record(ids, included, waited)
        fresh.record(ids, included)
        np.testing.assert_array_equal(waited, before)  # the caller's counts are not changed in place
    np.testing.assert_array_equal(asked.packets_since_sent(np.arange(40)), fresh.packets_since_sent(np.arange(40)))
