"""Input frame of the learned predictors and the integration of their step displacements."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle_agent.prediction.encoding import (
    class_one_hot,
    encode_history,
    history_heading_rad,
    integrate_displacements,
    rotate_xy,
    to_world,
)


def test_history_is_relative_to_the_current_position_and_rotated_to_the_heading() -> None:
    # Moving north-east at 1 m per step along the diagonal, ending at (10, 20).
    steps = np.arange(-3, 1)[:, None] * np.array([1.0, 1.0]) / np.sqrt(2)
    history = (np.array([10.0, 20.0]) + steps)[None]
    valid = np.ones((1, 4), dtype=bool)
    relative, origin, heading = encode_history(history, valid, np.array([0.0]), rotate=True)
    np.testing.assert_allclose(origin, [[10.0, 20.0]])
    assert heading[0] == pytest.approx(np.pi / 4)
    # In the heading frame the object came from straight behind.
    np.testing.assert_allclose(relative[0], [[-3.0, 0.0], [-2.0, 0.0], [-1.0, 0.0], [0.0, 0.0]], atol=1e-12)


def test_translation_only_keeps_world_axes() -> None:
    history = np.array([[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]])
    relative, _origin, heading = encode_history(history, np.ones((1, 3), dtype=bool), np.array([0.3]), rotate=False)
    assert heading[0] == 0.0
    np.testing.assert_allclose(relative[0], [[-2.0, -2.0], [-1.0, -1.0], [0.0, 0.0]])


def test_padded_rows_are_zero_and_a_standing_track_takes_the_box_yaw() -> None:
    history = np.array([[[99.0, 99.0], [5.0, 5.0], [5.1, 5.0]]])  # first row is padding
    valid = np.array([[False, True, True]])
    relative, _, heading = encode_history(history, valid, np.array([1.2]), rotate=True)
    np.testing.assert_array_equal(relative[0, 0], [0.0, 0.0])
    assert heading[0] == pytest.approx(1.2)  # 0.1 m of travel is below MIN_TRAVEL_M


def test_heading_uses_the_oldest_valid_row() -> None:
    relative = np.array([[[0.0, 0.0], [0.0, -2.0], [0.0, 0.0]]])  # came from 2 m south: heading north
    valid = np.array([[False, True, True]])
    assert history_heading_rad(relative, valid, np.array([0.0]))[0] == pytest.approx(np.pi / 2)


def test_integration_against_a_hand_computation() -> None:
    mean_step = np.array([[[1.0, 0.0], [2.0, 0.5], [3.0, -0.5]]])
    var_step = np.array([[[0.1, 0.2], [0.3, 0.2], [0.5, 0.1]]])
    mean, var = integrate_displacements(mean_step, var_step)
    np.testing.assert_allclose(mean[0], [[1.0, 0.0], [3.0, 0.5], [6.0, 0.0]])
    np.testing.assert_allclose(var[0], [[0.1, 0.2], [0.4, 0.4], [0.9, 0.5]])  # independent steps: variances add


def test_to_world_rotates_means_and_keeps_the_marginals_of_the_rotated_covariance() -> None:
    heading = np.array([np.pi / 2])  # model x points to world +y
    mean, var = to_world(np.array([[[2.0, 0.0]]]), np.array([[[4.0, 1.0]]]), np.array([[10.0, 0.0]]), heading)
    np.testing.assert_allclose(mean[0, 0], [10.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(var[0, 0], [1.0, 4.0], atol=1e-12)
    # At 45 degrees both marginals are the average of the two variances.
    _, var45 = to_world(np.zeros((1, 1, 2)), np.array([[[4.0, 1.0]]]), np.zeros((1, 2)), np.array([np.pi / 4]))
    np.testing.assert_allclose(var45[0, 0], [2.5, 2.5])


def test_rotation_round_trip() -> None:
    rng = np.random.default_rng(0)
    xy = rng.normal(size=(5, 7, 2))
    angle = rng.uniform(-np.pi, np.pi, size=5)
    np.testing.assert_allclose(rotate_xy(rotate_xy(xy, angle), -angle), xy, atol=1e-12)


def test_class_one_hot_ignores_unknown_classes() -> None:
    np.testing.assert_array_equal(class_one_hot(np.array([0, 2, 9]), 3), [[1, 0, 0], [0, 0, 1], [0, 0, 0]])
