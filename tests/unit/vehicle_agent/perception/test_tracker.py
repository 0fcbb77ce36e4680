"""GroundTruthIdTracker: association by id, tracklet lifetime, and the fusion gate's signals."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

from vehicle_agent.config import TrackerConfig
from vehicle_agent.perception.detections import Detections
from vehicle_agent.perception.tracker import HISTORY_FRAMES, GroundTruthIdTracker, TrackBank

FRAME_NS = 100_000_000  # 10 Hz


def _detections(
    ids: Sequence[int],
    xy: Sequence[Sequence[float]] | None = None,
    *,
    size: Sequence[float] = (4.0, 2.0, 1.5),
    yaw: float = 0.0,
    object_class: int = 0,
) -> Detections:
    n = len(ids)
    return Detections(
        object_id=np.asarray(ids, dtype=np.int64),
        object_class=np.full(n, object_class, dtype=np.int64),
        xy_m=np.asarray(xy, dtype=np.float64).reshape(n, 2) if xy is not None else np.zeros((n, 2)),
        size_m=np.tile(np.asarray(size, dtype=np.float64), (n, 1)),
        yaw_rad=np.full(n, yaw),
        occlusion=np.zeros(n),
    )


def _empty() -> Detections:
    return _detections([])


def _row(tracks: TrackBank, track_id: int) -> int:
    rows = np.flatnonzero(tracks.track_id == track_id)
    assert rows.size == 1, f"track {track_id} appears {rows.size} times"
    return int(rows[0])


def test_empty_frame_without_tracks() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig())
    tracks = tracker.step(_empty(), 0)
    assert len(tracks) == 0
    assert tracks.cov_trace_median.shape == (0,)
    assert tracks.cov_trace.shape == (0,)


def test_new_id_creates_track_at_detection() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig())
    tracks = tracker.step(_detections([42], [[3.0, -1.0]], object_class=2, yaw=0.4), 0)
    assert tracks.track_id.tolist() == [42]
    assert tracks.object_class.tolist() == [2]
    np.testing.assert_array_equal(tracks.state[0], [3.0, -1.0, 0.0, 0.0, 0.0, 0.0])
    assert tracks.hits[0] == 1 and tracks.streak[0] == 0 and tracks.age_frames[0] == 0
    assert tracks.yaw_rad[0] == pytest.approx(0.4)
    assert tracks.last_update_ns[0] == 0


def test_same_id_updates_without_duplicating() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig())
    tracker.step(_detections([5], [[0.0, 0.0]]), 0)
    tracks = tracker.step(_detections([5], [[1.0, 0.0]]), FRAME_NS)
    assert tracks.track_id.tolist() == [5]
    assert tracks.hits[0] == 2 and tracks.age_frames[0] == 1
    assert 0.0 < tracks.state[0, 0] <= 1.0  # moved toward the new detection
    assert tracks.last_update_ns[0] == FRAME_NS


@pytest.mark.parametrize("order", [[10, 20, 30], [30, 10, 20], [20, 30, 10]], ids=["sorted", "rotated", "shuffled"])
def test_detections_associate_by_id_in_any_order(order: list[int]) -> None:
    # Each target sits at x = its id; a mix-up would pull a track far from its own id.
    tracker = GroundTruthIdTracker(TrackerConfig())
    tracker.step(_detections([30, 20, 10], [[30.0, 0.0], [20.0, 0.0], [10.0, 0.0]]), 0)
    for frame in range(1, 4):
        tracks = tracker.step(_detections(order, [[float(i), 0.0] for i in order]), frame * FRAME_NS)
    assert sorted(tracks.track_id.tolist()) == [10, 20, 30]
    for track_id in (10, 20, 30):
        row = _row(tracks, track_id)
        assert tracks.state[row, 0] == pytest.approx(track_id, abs=1e-6)
        assert tracks.hits[row] == 4


def test_new_and_known_ids_in_one_frame() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig())
    tracker.step(_detections([7], [[0.0, 0.0]]), 0)
    tracks = tracker.step(_detections([9, 7, 3], [[9.0, 0.0], [0.0, 0.0], [3.0, 0.0]]), FRAME_NS)
    assert sorted(tracks.track_id.tolist()) == [3, 7, 9]
    assert tracks.hits[_row(tracks, 7)] == 2
    assert tracks.hits[_row(tracks, 3)] == 1 and tracks.hits[_row(tracks, 9)] == 1
    assert tracks.state[_row(tracks, 9), 0] == 9.0 and tracks.state[_row(tracks, 3), 0] == 3.0


def test_missing_detection_coasts_and_counts_streak() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig())
    for frame in range(10):  # 5 m/s along x
        tracker.step(_detections([1], [[0.5 * frame, 0.0]]), frame * FRAME_NS)
    before = tracker.tracks.state[0].copy()
    tracks = tracker.step(_empty(), 10 * FRAME_NS)
    assert tracks.streak[0] == 1 and tracks.hits[0] == 10
    # Coasting is the pure prediction: the position advances by the estimated velocity.
    expected_x = before[0] + before[2] * 0.1 + 0.5 * before[4] * 0.01
    assert tracks.state[0, 0] == pytest.approx(expected_x, rel=1e-12)
    tracks = tracker.step(_empty(), 11 * FRAME_NS)
    assert tracks.streak[0] == 2
    tracks = tracker.step(_detections([1], [[5.5, 0.0]]), 12 * FRAME_NS)
    assert tracks.streak[0] == 0  # a detection resets the streak


@pytest.mark.parametrize("lifetime", [0, 1, 5], ids=["lifetime0", "lifetime1", "lifetime5"])
def test_track_removed_once_streak_exceeds_lifetime(lifetime: int) -> None:
    tracker = GroundTruthIdTracker(TrackerConfig(lifetime_frames=lifetime))
    tracker.step(_detections([1], [[0.0, 0.0]]), 0)
    # It survives exactly `lifetime` missed frames ...
    for miss in range(1, lifetime + 1):
        tracks = tracker.step(_empty(), miss * FRAME_NS)
        assert tracks.track_id.tolist() == [1]
        assert tracks.streak[0] == miss
    # ... and is gone at the next one.
    tracks = tracker.step(_empty(), (lifetime + 1) * FRAME_NS)
    assert len(tracks) == 0


def test_reappearing_id_after_removal_starts_fresh_track() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig(lifetime_frames=1))
    for frame in range(5):
        tracker.step(_detections([4], [[1.0 * frame, 0.0]]), frame * FRAME_NS)
    tracker.step(_empty(), 5 * FRAME_NS)
    assert len(tracker.step(_empty(), 6 * FRAME_NS)) == 0
    tracks = tracker.step(_detections([4], [[50.0, 50.0]]), 7 * FRAME_NS)
    assert tracks.track_id.tolist() == [4]
    assert tracks.hits[0] == 1 and tracks.age_frames[0] == 0 and tracks.streak[0] == 0
    np.testing.assert_array_equal(tracks.state[0], [50.0, 50.0, 0.0, 0.0, 0.0, 0.0])
    assert tracks.history_valid[0] == 1
    assert np.isnan(tracks.cov_trace_history[0, :-1]).all()


def test_other_tracks_survive_when_one_is_removed() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig(lifetime_frames=0))
    tracker.step(_detections([1, 2], [[0.0, 0.0], [5.0, 0.0]]), 0)
    tracks = tracker.step(_detections([2], [[5.0, 0.0]]), FRAME_NS)
    assert tracks.track_id.tolist() == [2]
    assert tracks.hits[0] == 2


def test_constant_velocity_target_velocity_converges() -> None:
    rng = np.random.default_rng(2)
    cfg = TrackerConfig()
    tracker = GroundTruthIdTracker(cfg)
    velocity = np.array([8.0, -3.0])
    start = np.array([10.0, 20.0])
    for frame in range(21):  # ~2 s at 10 Hz
        t_s = 0.1 * frame
        z = start + velocity * t_s + rng.normal(scale=cfg.measurement_std_m, size=2)
        tracks = tracker.step(_detections([1], [z]), frame * FRAME_NS)
    np.testing.assert_allclose(tracks.state[0, 2:4], velocity, atol=0.4)
    np.testing.assert_allclose(tracks.state[0, :2], start + velocity * 2.0, atol=0.1)


def test_covariance_trace_grows_while_coasting_and_median_lags() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig(lifetime_frames=10))
    for frame in range(30):  # settle the filter
        tracker.step(_detections([1], [[1.0 * frame, 0.0]]), frame * FRAME_NS)
    traces = [float(tracker.tracks.cov_trace[0])]
    for miss in range(1, 7):
        tracks = tracker.step(_empty(), (30 + miss) * FRAME_NS)
        traces.append(float(tracks.cov_trace[0]))
    assert np.all(np.diff(traces) > 0)
    # The running median still reflects the settled phase: the gate sees u / median(u) > 1.
    ratio = tracks.cov_trace[0] / tracks.cov_trace_median[0]
    assert ratio > 1.5
    assert tracks.cov_trace_median[0] < traces[-1]


def test_cov_trace_history_records_current_trace_newest_last() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig(cov_trace_history=3))
    for frame in range(5):
        tracks = tracker.step(_detections([1], [[0.0, 0.0]]), frame * FRAME_NS)
        assert tracks.cov_trace_history[0, -1] == pytest.approx(tracks.cov_trace[0])
    assert not np.isnan(tracks.cov_trace_history).any()
    assert tracks.cov_trace_history.shape == (1, 3)


def test_size_is_an_exponential_moving_average() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig(size_ema_alpha=0.25))
    tracker.step(_detections([1], [[0.0, 0.0]], size=(4.0, 2.0, 1.0)), 0)
    tracks = tracker.step(_detections([1], [[0.0, 0.0]], size=(8.0, 2.0, 3.0)), FRAME_NS)
    # 0.75 * old + 0.25 * new
    np.testing.assert_allclose(tracks.size_m[0], [5.0, 2.0, 1.5])
    tracks = tracker.step(_detections([1], [[0.0, 0.0]], size=(8.0, 2.0, 3.0)), 2 * FRAME_NS)
    np.testing.assert_allclose(tracks.size_m[0], [5.75, 2.0, 1.875])
    tracks = tracker.step(_empty(), 3 * FRAME_NS)  # no detection: size is kept
    np.testing.assert_allclose(tracks.size_m[0], [5.75, 2.0, 1.875])


def test_yaw_follows_velocity_while_coasting() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig())
    # Moving along +y at 5 m/s but the detector reports yaw 0: coasting switches to the motion.
    for frame in range(15):
        tracker.step(_detections([1], [[0.0, 0.5 * frame]], yaw=0.0), frame * FRAME_NS)
    assert tracker.tracks.yaw_rad[0] == 0.0
    tracks = tracker.step(_empty(), 15 * FRAME_NS)
    vx, vy = tracks.state[0, 2:4]
    assert tracks.yaw_rad[0] == pytest.approx(np.arctan2(vy, vx))
    assert tracks.yaw_rad[0] == pytest.approx(np.pi / 2, abs=0.05)


def test_yaw_kept_while_coasting_slowly() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig())
    for frame in range(5):  # stationary target, detector heading 1.0 rad
        tracker.step(_detections([1], [[2.0, 2.0]], yaw=1.0), frame * FRAME_NS)
    tracks = tracker.step(_empty(), 5 * FRAME_NS)
    assert tracks.yaw_rad[0] == pytest.approx(1.0)


def test_history_holds_last_positions_newest_last() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig(measurement_std_m=1e-3))
    n_frames = HISTORY_FRAMES + 7
    for frame in range(n_frames):
        tracks = tracker.step(_detections([1], [[float(frame), 0.0]]), frame * FRAME_NS)
        assert tracks.history_valid[0] == min(frame + 1, HISTORY_FRAMES)
        np.testing.assert_array_equal(tracks.history_xy_m[0, -1], tracks.state[0, :2])
    # Tight measurements: the history is the detections of the last HISTORY_FRAMES frames.
    expected = np.arange(n_frames - HISTORY_FRAMES, n_frames, dtype=float)
    np.testing.assert_allclose(tracks.history_xy_m[0, :, 0], expected, atol=0.01)


def test_history_of_young_track_is_right_aligned() -> None:
    tracker = GroundTruthIdTracker(TrackerConfig())
    tracker.step(_detections([1], [[3.0, 4.0]]), 0)
    tracks = tracker.step(_detections([1], [[3.0, 4.0]]), FRAME_NS)
    assert tracks.history_valid[0] == 2
    np.testing.assert_allclose(tracks.history_xy_m[0, -2:], [[3.0, 4.0], [3.0, 4.0]], atol=1e-9)
    np.testing.assert_array_equal(tracks.history_xy_m[0, :-2], 0.0)


def test_record_history_shifts_like_np_roll_and_copy_is_a_full_select() -> None:
    from vehicle_agent.perception.tracker import record_history

    rng = np.random.default_rng(2)
    bank = TrackBank.empty(4)
    bank = TrackBank.concat(bank, bank)  # still empty: nothing to record
    record_history(bank)
    k = 5
    bank = TrackBank(
        track_id=np.arange(k), object_class=np.zeros(k, dtype=np.int64), state=rng.normal(size=(k, 6)),
        covariance=rng.normal(size=(k, 6, 6)), last_update_ns=np.zeros(k, dtype=np.int64), size_m=np.ones((k, 3)),
        yaw_rad=np.zeros(k), hits=np.ones(k, dtype=np.int64), age_frames=np.zeros(k, dtype=np.int64),
        streak=np.zeros(k, dtype=np.int64), cov_trace_history=rng.normal(size=(k, 4)),
        history_xy_m=rng.normal(size=(k, HISTORY_FRAMES, 2)), history_valid=np.zeros(k, dtype=np.int64),
    )  # fmt: skip
    trace, xy = np.roll(bank.cov_trace_history, -1, axis=1), np.roll(bank.history_xy_m, -1, axis=1)
    trace[:, -1], xy[:, -1] = bank.cov_trace, bank.state[:, :2]
    copied = bank.copy()
    record_history(bank)
    np.testing.assert_array_equal(bank.cov_trace_history, trace)
    np.testing.assert_array_equal(bank.history_xy_m, xy)
    full = bank.select(np.arange(k))
    assert not np.array_equal(copied.history_xy_m, bank.history_xy_m)  # the copy did not move with the bank
    for name in ("state", "covariance", "cov_trace_history", "history_xy_m", "track_id"):
        np.testing.assert_array_equal(getattr(bank.copy(), name), getattr(full, name))
