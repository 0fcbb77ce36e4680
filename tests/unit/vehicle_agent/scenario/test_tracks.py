"""Rows -> dense grids, per-object reductions, finite-difference velocities and held headings."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_agent.scenario.tracks import RowIndex, finite_difference_velocity, heading_from_velocity, object_order, white_noise_std_m


def test_row_index_scatters_reduces_and_finds_duplicates() -> None:
    index = RowIndex(frame=np.array([0, 1, 2, 1, 1]), obj=np.array([0, 0, 0, 1, 0]), n_frames=3, n_objects=2)
    assert index.duplicates().tolist() == [4]
    assert index.valid().tolist() == [[True, False], [True, True], [True, False]]
    clean = RowIndex(frame=index.frame[:4], obj=index.obj[:4], n_frames=3, n_objects=2)
    grid = clean.scatter(np.array([1.0, 2.0, 3.0, 9.0]), fill=-1.0)
    assert grid.tolist() == [[1.0, -1.0], [2.0, 9.0], [3.0, -1.0]]
    assert clean.majority(np.array([2, 1, 2, 0]), 3).tolist() == [2, 0]
    np.testing.assert_allclose(clean.median(np.array([[1.0], [5.0], [3.0], [7.0]])), [[3.0], [7.0]])


def test_object_order_is_by_first_appearance_then_key() -> None:
    assert object_order(np.array([3, 0, 0, 1]), np.array(["d", "b", "a", "c"])).tolist() == [2, 1, 3, 0]


@pytest.mark.parametrize(
    ("valid", "expected_vx"),
    [
        ([True, True, True, True], [1.0, 1.5, 2.5, 3.0]),  # one-sided at the ends, central inside
        ([True, True, False, True], [1.0, 1.0, 0.0, 0.0]),  # a gap splits the run; an isolated frame gets 0
    ],
    ids=["one-run", "gap"],
)
def test_finite_difference_velocity_on_an_irregular_timeline(valid: list[bool], expected_vx: list[float]) -> None:
    # x = 0, 0.1, 0.3, 0.6 m at t = 0, 0.1, 0.2, 0.3 s: speeds 1, 2, 3 m/s between frames.
    timestamps_ns = np.array([0, 100_000_000, 200_000_000, 300_000_000], dtype=np.int64)
    xy = np.zeros((4, 1, 2))
    xy[:, 0, 0] = [0.0, 0.1, 0.3, 0.6]
    velocity = finite_difference_velocity(xy, np.array(valid)[:, None], timestamps_ns)
    np.testing.assert_allclose(velocity[:, 0, 0], expected_vx, atol=1e-12)
    np.testing.assert_allclose(velocity[:, 0, 1], 0.0)


def test_finite_difference_velocity_uses_the_real_frame_times() -> None:
    timestamps_ns = np.array([0, 99_000_000, 201_000_000], dtype=np.int64)  # jittered sweeps
    xy = np.array([0.0, 0.99, 2.01])[:, None, None] * np.array([1.0, 0.0])  # exactly 10 m/s along x
    velocity = finite_difference_velocity(xy, np.ones((3, 1), dtype=bool), timestamps_ns)
    np.testing.assert_allclose(velocity[:, 0, 0], 10.0)


def test_heading_follows_motion_and_is_held_while_standing() -> None:
    velocity = np.zeros((5, 2, 2))
    velocity[1, 0] = (0.0, 1.0)  # object 0 moves north once, stands otherwise
    velocity[3, 0] = (-1.0, 0.0)  # then west
    valid = np.ones((5, 2), dtype=bool)
    valid[4, 1] = False
    heading = heading_from_velocity(velocity, valid, min_speed_mps=0.2)
    np.testing.assert_allclose(heading[:, 0], [0.5 * math.pi, 0.5 * math.pi, 0.5 * math.pi, math.pi, math.pi])
    np.testing.assert_allclose(heading[:, 1], 0.0)  # never moves


@pytest.mark.parametrize("sigma_m", [0.0, 0.05, 0.3])
def test_white_noise_std_is_recovered_on_smooth_motion(sigma_m: float) -> None:
    rng = np.random.default_rng(3)
    t, n = 200, 30
    times_ns = np.arange(t, dtype=np.int64) * 100_000_000 + rng.integers(-300_000, 300_000, t)  # a recording's jitter
    time_s = times_ns / 1e9
    speed = rng.uniform(0.0, 15.0, n)
    heading = rng.uniform(-np.pi, np.pi, n)
    xy = np.stack([np.outer(time_s, speed * np.cos(heading)), np.outer(time_s, speed * np.sin(heading))], axis=-1)
    xy += 0.5 * 1.0 * np.square(time_s)[:, None, None] * np.array([0.3, -0.2])  # a gentle common acceleration
    noisy = xy + rng.normal(scale=sigma_m, size=xy.shape)
    valid = rng.random((t, n)) > 0.1
    estimate = white_noise_std_m(noisy, valid, times_ns)
    assert estimate == pytest.approx(sigma_m, rel=0.05, abs=0.002)


def test_white_noise_std_skips_uneven_steps_and_needs_three_frames() -> None:
    xy = np.zeros((4, 1, 2))
    xy[2, 0, 0] = 1.0  # a jump at a frame whose steps are uneven: not counted
    times_ns = np.array([0, 100, 300, 400], dtype=np.int64)
    valid = np.ones((4, 1), dtype=bool)
    assert white_noise_std_m(xy, valid, times_ns) == 0.0
    assert white_noise_std_m(xy[:2], valid[:2], times_ns[:2]) == 0.0
