"""Windows from scenarios: resampling onto the model step, contiguous H + F spans, object-wise splits."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle_agent.prediction.windows import Windows, build_windows, resample_scenario, split_by_group, windows_from_scenarios
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, Scenario


def tiny_scenario(n_frames: int = 12, dt_s: float = 0.1, gap_frames: tuple[int, ...] = ()) -> Scenario:
    """Object 0 drives +x at 10 m/s for every frame; object 1 (a pedestrian) walks +y at 1 m/s,
    missing in `gap_frames`."""
    t = np.arange(n_frames) * dt_s
    position = np.zeros((n_frames, 2, 3))
    position[:, 0, 0] = 10.0 * t
    position[:, 1, 1] = 1.0 * t
    valid = np.ones((n_frames, 2), dtype=bool)
    valid[list(gap_frames), 1] = False
    return Scenario(
        name="test:tiny",
        timestamps_ns=np.round(t * NS_PER_S).astype(np.int64),
        object_ids=np.array([5, 9], dtype=np.int64),
        object_class=np.array([ObjectClass.CAR, ObjectClass.PEDESTRIAN], dtype=np.int64),
        size_m=np.tile([4.0, 2.0, 1.5], (2, 1)),
        position_m=position,
        yaw_rad=np.tile([0.0, np.pi / 2], (n_frames, 1)),
        velocity_mps=np.zeros((n_frames, 2, 2)),
        valid=valid,
        iv_ids=(),
    )


def test_resampling_a_10_hz_scenario_onto_0_1_s_changes_nothing() -> None:
    scene = tiny_scenario()
    traj = resample_scenario(scene, 0.1)
    np.testing.assert_allclose(traj.xy_m, scene.xy, atol=1e-9)
    np.testing.assert_array_equal(traj.valid, scene.valid)


def test_a_2_5_hz_scenario_is_interpolated_onto_10_hz() -> None:
    scene = tiny_scenario(n_frames=4, dt_s=0.4)  # 0, 0.4, 0.8, 1.2 s
    traj = resample_scenario(scene, 0.1)
    assert traj.xy_m.shape[0] == 13  # 0.0 .. 1.2 s
    np.testing.assert_allclose(traj.xy_m[:, 0, 0], 10.0 * np.arange(13) * 0.1, atol=1e-9)
    assert traj.valid.all()


def test_a_gap_in_the_annotations_is_not_bridged() -> None:
    scene = tiny_scenario(n_frames=12, gap_frames=(5, 6))
    traj = resample_scenario(scene, 0.1)
    assert not traj.valid[5, 1] and not traj.valid[6, 1] and traj.valid[4, 1] and traj.valid[7, 1]


def test_windows_of_a_tiny_scenario() -> None:
    scene = tiny_scenario(n_frames=12, gap_frames=(6,))
    windows = build_windows(resample_scenario(scene, 0.1), history_steps=3, horizon_steps=2)
    # Object 0: anchors 2..9 (8 windows). Object 1 is split by the gap: frames 0-5 give anchors 2, 3; 7-11 give anchor 9.
    car = windows.object_class == ObjectClass.CAR
    assert car.sum() == 8 and (~car).sum() == 3
    first = np.flatnonzero(car)[0]
    np.testing.assert_allclose(windows.history_xy_m[first, :, 0], [0.0, 1.0, 2.0])
    np.testing.assert_allclose(windows.future_xy_m[first, :, 0], [3.0, 4.0])
    ped = np.flatnonzero(~car)
    np.testing.assert_allclose(windows.history_xy_m[ped[-1], :, 1], [0.7, 0.8, 0.9])
    assert windows.yaw_rad[ped[0]] == pytest.approx(np.pi / 2)
    assert windows.current_speed_mps(0.1)[first] == pytest.approx(10.0)


def test_stride_keeps_every_nth_anchor() -> None:
    windows = build_windows(resample_scenario(tiny_scenario(), 0.1), 3, 2, stride_steps=2)
    assert len(windows) == 2 * 4  # anchors 2, 4, 6, 8 for both objects


def test_a_scenario_too_short_for_one_window_gives_none() -> None:
    windows = build_windows(resample_scenario(tiny_scenario(n_frames=4), 0.1), 3, 2)
    assert len(windows) == 0 and windows.history_xy_m.shape == (0, 3, 2)


def test_concat_keeps_groups_unique_across_sources() -> None:
    windows = windows_from_scenarios([("a", tiny_scenario()), ("b", tiny_scenario())], 0.1, 3, 2)
    assert windows.sources == ("a", "b")
    assert np.unique(windows.group).size == 4
    assert set(windows.source_index.tolist()) == {0, 1}


def test_split_by_group_never_puts_one_object_on_both_sides() -> None:
    parts = [build_windows(resample_scenario(tiny_scenario(), 0.1), 3, 2) for _ in range(10)]
    windows = Windows.concat(parts)
    train, held = split_by_group(windows, 0.3, np.random.default_rng(0))
    assert not (set(windows.group[train]) & set(windows.group[held]))
    assert np.unique(windows.group[held]).size == 6  # 30 % of 20 objects
    with pytest.raises(ValueError, match="fraction"):
        split_by_group(windows, 1.0, np.random.default_rng(0))
