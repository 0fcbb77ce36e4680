"""MultiObjectTracker: gating, Hungarian assignment, track lifecycle, velocity bootstrap and the
fusion gate's bookkeeping, from positions and classes alone."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

from vehicle_agent.config import TrackerConfig, TrackerKind
from vehicle_agent.perception.detections import UNKNOWN_ID, Detections
from vehicle_agent.perception.mot import MultiObjectTracker, assign, association_costs, euclidean_gates_m
from vehicle_agent.scenario.model import ObjectClass

FRAME_NS = 100_000_000  # 10 Hz
CAR, PEDESTRIAN, CYCLIST, TRUCK = int(ObjectClass.CAR), int(ObjectClass.PEDESTRIAN), int(ObjectClass.CYCLIST), int(ObjectClass.TRUCK)


def _config(**overrides: object) -> TrackerConfig:
    return TrackerConfig(kind=TrackerKind.MOT, **overrides)  # type: ignore[arg-type]


def _detections(xy: Sequence[Sequence[float]], classes: Sequence[int] | None = None, ids: Sequence[int] | None = None) -> Detections:
    n = len(xy)
    return Detections(
        object_id=np.asarray(ids if ids is not None else [UNKNOWN_ID] * n, dtype=np.int64),
        object_class=np.asarray(classes if classes is not None else [CAR] * n, dtype=np.int64),
        xy_m=np.asarray(xy, dtype=np.float64).reshape(n, 2),
        size_m=np.tile([4.5, 1.9, 1.5], (n, 1)),
        yaw_rad=np.zeros(n),
        occlusion=np.full(n, np.nan),
    )


def _run(tracker: MultiObjectTracker, frames: Sequence[Sequence[Sequence[float]]], start_frame: int = 0) -> None:
    for k, xy in enumerate(frames):
        tracker.step(_detections(xy), (start_frame + k) * FRAME_NS)


def _track_at(tracker: MultiObjectTracker, xy: Sequence[float], tol_m: float = 0.5) -> int:
    """Id of the one confirmed track within `tol_m` of `xy`."""
    distance = np.linalg.norm(tracker.tracks.state[:, :2] - np.asarray(xy), axis=1)
    rows = np.flatnonzero(distance <= tol_m)
    assert rows.size == 1, f"{rows.size} confirmed tracks near {xy}: {tracker.tracks.state[:, :2]}"
    return int(tracker.tracks.track_id[rows[0]])


# --- lifecycle ---------------------------------------------------------------------------------


@pytest.mark.parametrize("min_hits", [1, 2, 3, 5], ids=["hits1", "hits2", "hits3", "hits5"])
def test_tentative_track_is_confirmed_and_output_at_min_hits(min_hits: int) -> None:
    tracker = MultiObjectTracker(_config(min_hits=min_hits))
    for frame in range(min_hits + 2):
        tracks = tracker.step(_detections([[0.5 * frame, 0.0]]), frame * FRAME_NS)
        confirmed = frame + 1 >= min_hits
        assert len(tracker.bank) == 1
        assert len(tracks) == (1 if confirmed else 0), f"frame {frame}"
        assert tracker.tracks is tracks
    assert tracks.hits.tolist() == [min_hits + 2]


def test_tentative_track_dies_at_its_first_miss_and_tolerance_is_configurable() -> None:
    tracker = MultiObjectTracker(_config(min_hits=3))
    _run(tracker, [[[0.0, 0.0]], [[0.0, 0.0]], []])
    assert len(tracker.bank) == 0
    tracker = MultiObjectTracker(_config(min_hits=3, tentative_lifetime_frames=1))
    _run(tracker, [[[0.0, 0.0]], [[0.0, 0.0]], [], [[0.0, 0.0]]])
    assert len(tracker.bank) == 1 and tracker.bank.hits.tolist() == [3]
    assert len(tracker.tracks) == 1  # confirmed at its third hit despite the gap


@pytest.mark.parametrize("lifetime", [0, 1, 4], ids=["lifetime0", "lifetime1", "lifetime4"])
def test_confirmed_track_is_pruned_once_its_misses_exceed_the_lifetime(lifetime: int) -> None:
    tracker = MultiObjectTracker(_config(min_hits=2, lifetime_frames=lifetime))
    _run(tracker, [[[3.0, 1.0]]] * 3)
    track_id = int(tracker.tracks.track_id[0])
    for miss in range(1, lifetime + 1):
        tracks = tracker.step(_detections([]), (2 + miss) * FRAME_NS)
        assert tracks.track_id.tolist() == [track_id] and tracks.streak.tolist() == [miss]
    assert len(tracker.step(_detections([]), (3 + lifetime) * FRAME_NS)) == 0
    assert len(tracker.bank) == 0


def test_track_ids_are_unique_and_never_reused() -> None:
    tracker = MultiObjectTracker(_config(min_hits=1, lifetime_frames=0))
    tracker.step(_detections([[0.0, 0.0], [20.0, 0.0]]), 0)
    first = set(tracker.tracks.track_id.tolist())
    tracker.step(_detections([]), FRAME_NS)
    tracker.step(_detections([[0.0, 0.0], [20.0, 0.0]]), 2 * FRAME_NS)
    second = set(tracker.tracks.track_id.tolist())
    assert len(first) == 2 and len(second) == 2 and not first & second


def test_empty_frames_with_and_without_tracks() -> None:
    tracker = MultiObjectTracker(_config())
    assert len(tracker.step(_detections([]), 0)) == 0
    assert tracker.tracks.cov_trace_median.shape == (0,)
    tracker.step(_detections([[1.0, 1.0]]), FRAME_NS)
    assert len(tracker.step(_detections([]), 2 * FRAME_NS)) == 0


# --- association -------------------------------------------------------------------------------


def test_detection_of_another_class_never_updates_a_track() -> None:
    tracker = MultiObjectTracker(_config(min_hits=2, lifetime_frames=3))
    _run(tracker, [[[0.0, 0.0]]] * 3)
    car_track = int(tracker.tracks.track_id[0])
    # A pedestrian exactly where the car is: the car coasts, the pedestrian starts its own track.
    tracks = tracker.step(_detections([[0.0, 0.0]], [PEDESTRIAN]), 3 * FRAME_NS)
    assert tracks.track_id.tolist() == [car_track] and tracks.streak.tolist() == [1] and tracks.hits.tolist() == [3]
    assert sorted(tracker.bank.object_class.tolist()) == [CAR, PEDESTRIAN]


@pytest.mark.parametrize(
    ("object_class", "confirmed", "expected_m"),
    [(CAR, False, 3.0), (CAR, True, 4.0), (TRUCK, True, 4.0), (PEDESTRIAN, False, 1.5), (PEDESTRIAN, True, 2.0), (CYCLIST, True, 2.0)],
    ids=["car-tentative", "car-confirmed", "truck-confirmed", "pedestrian-tentative", "pedestrian-confirmed", "cyclist-confirmed"],
)
def test_euclidean_gate_depends_on_class_group_and_track_state(object_class: int, confirmed: bool, expected_m: float) -> None:
    gate = euclidean_gates_m(np.array([object_class]), np.array([confirmed]), _config())
    assert gate.tolist() == [expected_m]


@pytest.mark.parametrize(("offset_m", "associated"), [(3.9, True), (4.1, False)], ids=["inside-gate", "outside-gate"])
def test_euclidean_gate_decides_when_nis_would_accept(offset_m: float, associated: bool) -> None:
    # A loose NIS gate leaves the decision to the confirmed-car gate of 4 m.
    tracker = MultiObjectTracker(_config(min_hits=2, nis_gate=1e9))
    _run(tracker, [[[0.0, 0.0]]] * 3)
    tracker.step(_detections([[offset_m, 0.0]]), 3 * FRAME_NS)
    assert len(tracker.bank) == (1 if associated else 2)


def test_nis_gate_rejects_a_detection_the_filter_deems_implausible() -> None:
    # A long stationary history makes the filter confident: 1 m away is far beyond chi2(2) 0.999.
    tracker = MultiObjectTracker(_config(min_hits=2, measurement_std_m=0.05))
    _run(tracker, [[[0.0, 0.0]]] * 20)
    track_id = int(tracker.tracks.track_id[0])
    tracks = tracker.step(_detections([[1.0, 0.0]]), 20 * FRAME_NS)
    assert tracks.track_id.tolist() == [track_id] and tracks.streak.tolist() == [1]
    assert len(tracker.bank) == 2  # the detection started a tentative track
    # With noisier measurements assumed, the same offset is plausible.
    loose = MultiObjectTracker(_config(min_hits=2, measurement_std_m=0.5))
    _run(loose, [[[0.0, 0.0]]] * 20)
    assert loose.step(_detections([[1.0, 0.0]]), 20 * FRAME_NS).streak.tolist() == [0]


def test_association_costs_are_the_normalized_innovation_squared() -> None:
    cov = np.array([[[0.5, 0.1], [0.1, 0.3]]])
    cost, admissible = association_costs(
        np.array([[1.0, 2.0]]),
        cov,
        np.array([CAR]),
        np.array([10.0]),
        np.array([[1.5, 1.0], [1.0, 2.0]]),
        np.array([CAR, PEDESTRIAN]),
        0.2,
        13.8,
    )
    s = cov[0] + 0.04 * np.eye(2)
    innovation = np.array([0.5, -1.0])
    assert cost[0, 0] == pytest.approx(innovation @ np.linalg.solve(s, innovation))
    assert cost[0, 1] == pytest.approx(0.0)
    assert admissible.tolist() == [[True, False]]  # the pedestrian fails the class check


def test_hungarian_picks_the_globally_best_assignment() -> None:
    # Greedy nearest-first would take (0, 0) at cost 1 and then pay 100 for (1, 1).
    cost = np.array([[1.0, 2.0], [1.5, 100.0]])
    rows, cols = assign(cost, np.ones((2, 2), dtype=bool))
    assert sorted(zip(rows.tolist(), cols.tolist(), strict=True)) == [(0, 1), (1, 0)]


def test_assignment_prefers_more_admissible_pairs_and_drops_inadmissible_ones() -> None:
    cost = np.array([[0.1, 9.0], [5.0, 7.0], [0.2, 0.3]])
    admissible = np.array([[True, True], [False, False], [True, False]])
    rows, cols = assign(cost, admissible)
    # Track 2 takes detection 0 so that track 0 can take detection 1; track 1 has no admissible pair.
    assert sorted(zip(rows.tolist(), cols.tolist(), strict=True)) == [(0, 1), (2, 0)]
    rows, cols = assign(cost, np.zeros((3, 2), dtype=bool))
    assert rows.size == 0 and cols.size == 0


def test_tracker_resolves_an_ambiguous_frame_globally() -> None:
    # Two settled stationary targets 2 m apart; a frame where both detections moved by 1 m so
    # that detection 0 is nearest to both tracks. A global assignment keeps one per track.
    tracker = MultiObjectTracker(_config(min_hits=2, measurement_std_m=0.6, nis_gate=1e9))
    _run(tracker, [[[0.0, 0.0], [2.0, 0.0]]] * 5)
    left, right = _track_at(tracker, [0.0, 0.0]), _track_at(tracker, [2.0, 0.0])
    tracks = tracker.step(_detections([[1.0, 0.0], [3.0, 0.0]]), 5 * FRAME_NS)
    assert len(tracker.bank) == 2 and tracks.streak.tolist() == [0, 0]
    assert tracks.state[tracks.track_id.tolist().index(left), 0] < tracks.state[tracks.track_id.tolist().index(right), 0]


def test_detection_ids_are_never_read() -> None:
    # The same geometry with ground-truth-like ids that swap every frame gives the same tracks.
    frames = [[[0.5 * k, 0.0], [10.0, 0.2 * k]] for k in range(8)]
    plain, labelled = MultiObjectTracker(_config()), MultiObjectTracker(_config())
    for k, xy in enumerate(frames):
        a = plain.step(_detections(xy), k * FRAME_NS)
        b = labelled.step(_detections(xy, ids=[7, 9] if k % 2 else [9, 7]), k * FRAME_NS)
    assert a.track_id.tolist() == b.track_id.tolist()
    np.testing.assert_array_equal(a.state, b.state)


def test_two_crossing_targets_keep_their_identities() -> None:
    rng = np.random.default_rng(5)
    tracker = MultiObjectTracker(_config(min_hits=2, measurement_std_m=0.1))

    # A drives east along y = 0, B north along x = 0.3; they pass the origin 0.1 s apart.
    def positions(t_s: float) -> list[list[float]]:
        return [[-20.0 + 10.0 * t_s, 0.0], [0.3, -19.0 + 10.0 * t_s]]

    ids_before: tuple[int, int] | None = None
    for frame in range(41):
        t_s = 0.1 * frame
        truth = np.asarray(positions(t_s))
        tracker.step(_detections(truth + rng.normal(scale=0.1, size=truth.shape)), frame * FRAME_NS)
        if frame == 10:
            ids_before = (_track_at(tracker, truth[0]), _track_at(tracker, truth[1]))
    assert ids_before is not None
    truth = np.asarray(positions(4.0))
    assert (_track_at(tracker, truth[0]), _track_at(tracker, truth[1])) == ids_before
    assert len(tracker.bank) == 2  # no spurious tracks on the way
    a_row = tracker.tracks.track_id.tolist().index(ids_before[0])
    np.testing.assert_allclose(tracker.tracks.state[a_row, 2:4], [10.0, 0.0], atol=1.0)


# --- velocity bootstrap ------------------------------------------------------------------------


def test_velocity_is_bootstrapped_from_the_previous_frame() -> None:
    # 25 m/s: the zero-velocity tentative track of frame 0 cannot take the frame-1 detection
    # (NIS), so a new track starts there with the velocity of the two detections.
    tracker = MultiObjectTracker(_config(min_hits=2))
    tracker.step(_detections([[0.0, 0.0]]), 0)
    tracker.step(_detections([[2.5, 0.0]]), FRAME_NS)
    assert len(tracker.bank) == 1  # the first track died at its miss
    np.testing.assert_allclose(tracker.bank.state[0, 2:4], [25.0, 0.0])
    # Its velocity variance is that of a difference of two measurements, 2 R / dt^2.
    assert tracker.bank.covariance[0, 2, 2] == pytest.approx(min(2 * 0.2**2 / 0.01, 25.0))
    tracks = tracker.step(_detections([[5.0, 0.0]]), 2 * FRAME_NS)
    assert len(tracks) == 1 and tracks.streak.tolist() == [0]  # followed at once


def test_without_bootstrap_a_new_track_starts_at_rest() -> None:
    tracker = MultiObjectTracker(_config(min_hits=2, bootstrap_velocity=False))
    tracker.step(_detections([[0.0, 0.0]]), 0)
    tracker.step(_detections([[2.5, 0.0]]), FRAME_NS)
    np.testing.assert_array_equal(tracker.bank.state[-1, 2:4], [0.0, 0.0])
    assert tracker.bank.covariance[-1, 2, 2] == pytest.approx(25.0)


@pytest.mark.parametrize(
    ("previous_class", "previous_xy", "expected_v"),
    [(CAR, [0.0, 0.0], [25.0, 0.0]), (PEDESTRIAN, [0.0, 0.0], [0.0, 0.0]), (CAR, [-0.5, 0.0], [0.0, 0.0])],
    ids=["same-class", "other-class", "implausible-speed"],
)
def test_bootstrap_needs_a_same_class_detection_at_a_plausible_speed(
    previous_class: int, previous_xy: list[float], expected_v: list[float]
) -> None:
    tracker = MultiObjectTracker(_config(min_hits=2, bootstrap_max_speed_mps=28.0))
    tracker.step(_detections([previous_xy], [previous_class]), 0)
    tracker.step(_detections([[2.5, 0.0]]), FRAME_NS)
    np.testing.assert_allclose(tracker.bank.state[tracker.bank.object_class == CAR][-1, 2:4], expected_v)


def test_bootstrap_ignores_detections_claimed_by_confirmed_tracks() -> None:
    tracker = MultiObjectTracker(_config(min_hits=2))
    _run(tracker, [[[0.0, 0.0]]] * 3)  # a confirmed parked car at the origin
    tracker.step(_detections([[0.0, 0.0], [1.0, 3.5]]), 3 * FRAME_NS)  # a newcomer 3.6 m away
    newcomer = tracker.bank.state[tracker.bank.hits == 1]
    np.testing.assert_array_equal(newcomer[:, 2:4], [[0.0, 0.0]])


# --- fusion-gate bookkeeping -------------------------------------------------------------------


def test_streak_and_covariance_median_while_coasting() -> None:
    tracker = MultiObjectTracker(_config(min_hits=2, lifetime_frames=10))
    _run(tracker, [[[1.0 * k, 0.0]] for k in range(30)])
    traces = [float(tracker.tracks.cov_trace[0])]
    for miss in range(1, 7):
        tracks = tracker.step(_detections([]), (29 + miss) * FRAME_NS)
        assert tracks.streak.tolist() == [miss]
        traces.append(float(tracks.cov_trace[0]))
    assert np.all(np.diff(traces) > 0)
    assert tracks.cov_trace[0] / tracks.cov_trace_median[0] > 1.5
    assert tracks.cov_trace_history[0, -1] == pytest.approx(tracks.cov_trace[0])
    np.testing.assert_array_equal(tracks.history_xy_m[0, -1], tracks.state[0, :2])
    tracks = tracker.step(_detections([[36.0, 0.0]]), 36 * FRAME_NS)
    assert tracks.streak.tolist() == [0]


def test_many_targets_are_tracked_in_one_vectorized_pass() -> None:
    rng = np.random.default_rng(11)
    start = np.column_stack([np.arange(60) * 6.0, rng.uniform(-50, 50, 60)])
    velocity = rng.uniform(-8, 8, (60, 2))
    tracker = MultiObjectTracker(_config(min_hits=3, measurement_std_m=0.1))
    for frame in range(20):
        truth = start + velocity * 0.1 * frame
        tracks = tracker.step(_detections(truth + rng.normal(scale=0.05, size=truth.shape)), frame * FRAME_NS)
    assert len(tracks) == 60 and len(tracker.bank) == 60
    order = np.argsort(tracks.track_id)
    np.testing.assert_allclose(tracks.state[order, :2], truth, atol=0.3)
