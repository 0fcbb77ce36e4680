"""Lyft L5 zarr adapter, on a tiny zarr v2 group written here in l5kit's layout and on the real scene."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from launcher.scenarios import resolve_scenario
from tests.unit.vehicle_agent.scenario.raw_fixtures import (
    L5_EGO_VELOCITY_MPS,
    L5_EGO_YAW_RAD,
    L5_LABELS,
    L5_T0_NS,
    L5_TRACKS,
    REAL_L5KIT,
    l5_arrays,
    real,
    write_l5kit_zarr,
)
from vehicle_agent.scenario.conversion import RawDataError
from vehicle_agent.scenario.l5kit import (
    RECORDING_VEHICLE_ID,
    RECORDING_VEHICLE_SIZE_M,
    AgentSelection,
    find_zarr_group,
    load_l5kit_scene,
)
from vehicle_agent.scenario.model import ObjectClass
from vehicle_agent.scenario.virtual_ivs import IvSelection

N_FRAMES = 10


@pytest.fixture
def zarr_dir(tmp_path: Path) -> Path:
    write_l5kit_zarr(tmp_path / "scene.zarr")
    return tmp_path


def test_agents_become_objects_with_their_track_ids(zarr_dir: Path) -> None:
    scenario = load_l5kit_scene(zarr_dir)
    assert scenario.name == "l5kit:scene.zarr/0" and scenario.n_frames == N_FRAMES
    np.testing.assert_array_equal(scenario.timestamps_ns, L5_T0_NS + np.arange(N_FRAMES) * 100_000_000)
    # Track 3 (UNKNOWN label) and track 4 (car at probability 0.4 < 0.5) are dropped.
    assert scenario.object_ids.tolist() == [RECORDING_VEHICLE_ID, 1, 2, 5]
    assert scenario.object_class.tolist() == [ObjectClass.CAR, ObjectClass.CAR, ObjectClass.PEDESTRIAN, ObjectClass.BUS]
    times_s = np.arange(N_FRAMES) * 0.1
    for track_id in (1, 2, 5):
        _, _, xy0, velocity, yaw, extent, frames = L5_TRACKS[track_id]
        column = scenario.index_of(track_id)
        seen = np.array(list(frames))
        assert scenario.valid[:, column].tolist() == [f in frames for f in range(N_FRAMES)]
        np.testing.assert_allclose(scenario.xy[seen, column], np.array(xy0) + np.outer(times_s[seen], velocity), atol=1e-9)
        np.testing.assert_allclose(scenario.velocity_mps[seen, column], np.broadcast_to(velocity, (seen.size, 2)), atol=1e-6)  # as recorded
        np.testing.assert_allclose(scenario.yaw_rad[seen, column], yaw, atol=1e-6)
        np.testing.assert_allclose(scenario.size_m[column], extent, atol=1e-6)
        np.testing.assert_allclose(scenario.position_m[seen, column, 2], 0.5 * extent[2], atol=1e-6)  # flat ground


def test_host_vehicle_is_an_object_from_the_frames(zarr_dir: Path) -> None:
    scenario = load_l5kit_scene(zarr_dir)
    host = scenario.index_of(RECORDING_VEHICLE_ID)
    assert scenario.valid[:, host].all()
    np.testing.assert_allclose(scenario.size_m[host], RECORDING_VEHICLE_SIZE_M)
    np.testing.assert_allclose(scenario.yaw_rad[:, host], L5_EGO_YAW_RAD)
    np.testing.assert_allclose(scenario.velocity_mps[:, host], np.broadcast_to(L5_EGO_VELOCITY_MPS, (N_FRAMES, 2)), atol=1e-6)


def test_virtual_ivs_and_label_threshold(zarr_dir: Path) -> None:
    scenario = load_l5kit_scene(zarr_dir)
    assert scenario.iv_ids == (RECORDING_VEHICLE_ID, 1, 5)  # the following car, then the shorter-lived bus; the walker is no vehicle
    assert load_l5kit_scene(zarr_dir, selection=IvSelection(n_ivs=2)).iv_ids == (RECORDING_VEHICLE_ID, 1)
    lenient = load_l5kit_scene(zarr_dir, label_threshold=0.3)
    assert 4 in lenient.object_ids.tolist() and 3 not in lenient.object_ids.tolist()


def test_zarr_group_is_found_inside_a_folder_or_named_directly(zarr_dir: Path) -> None:
    assert find_zarr_group(zarr_dir) == zarr_dir / "scene.zarr"
    assert find_zarr_group(zarr_dir / "scene.zarr") == zarr_dir / "scene.zarr"


def test_host_id_moves_aside_when_a_track_is_zero(tmp_path: Path) -> None:
    scenes, frames, agents = l5_arrays(N_FRAMES)
    agents["track_id"][agents["track_id"] == 2] = 0
    write_l5kit_zarr(tmp_path / "s.zarr", (scenes, frames, agents))
    scenario = load_l5kit_scene(tmp_path)
    assert scenario.iv_ids[0] == 6 and 0 in scenario.object_ids.tolist()


def _rows_of(frames: np.ndarray, agents: np.ndarray, track_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Agent rows of `track_id` and the frame of each."""
    frame = np.repeat(np.arange(frames.shape[0]), np.diff(frames["agent_index_interval"], axis=1)[:, 0])
    rows = np.flatnonzero(agents["track_id"] == track_id)
    return rows, frame[rows]


def _host_xy(frames: np.ndarray, frame: np.ndarray) -> np.ndarray:
    return np.asarray(frames["ego_translation"][frame, :2])


def test_states_50_m_from_the_host_are_dropped_as_l5kit_does(tmp_path: Path) -> None:
    scenes, frames, agents = l5_arrays(N_FRAMES)
    walker, walker_frame = _rows_of(frames, agents, 2)
    far = walker[walker_frame >= 6]
    agents["centroid"][far] = _host_xy(frames, walker_frame[walker_frame >= 6]) + [50.0, 0.0]  # l5kit keeps < 50 m only
    follower, follower_frame = _rows_of(frames, agents, 1)
    agents["centroid"][follower[-1]] = _host_xy(frames, follower_frame[-1:])[0] + [0.0, 80.0]  # an IV, exempt
    write_l5kit_zarr(tmp_path / "s.zarr", (scenes, frames, agents))
    scenario = load_l5kit_scene(tmp_path)
    assert scenario.iv_ids == (RECORDING_VEHICLE_ID, 1, 5)
    assert scenario.valid[:, scenario.index_of(2)].tolist() == [f < 6 for f in range(N_FRAMES)]
    np.testing.assert_allclose(scenario.xy[:6, scenario.index_of(2)], agents["centroid"][walker[:6]], atol=1e-9)
    assert scenario.valid[:, scenario.index_of(1)].all()  # the IV's own track stays whole
    np.testing.assert_allclose(scenario.xy[-1, scenario.index_of(1)], agents["centroid"][follower[-1]], atol=1e-9)
    everything = load_l5kit_scene(tmp_path, agent_selection=None)
    assert everything.valid[:, everything.index_of(2)].all() and everything.iv_ids == scenario.iv_ids


def test_stretches_are_cut_where_the_l5kit_agents_mask_cuts_them(tmp_path: Path) -> None:
    scenes, frames, agents = l5_arrays(N_FRAMES)
    follower, follower_frame = _rows_of(frames, agents, 1)
    agents["extent"][follower[follower_frame >= 4], 0] *= 1.12  # footprint ratio 1.12 >= 1.1 at frame 4: cut
    walker, walker_frame = _rows_of(frames, agents, 2)
    agents["label_probabilities"][walker[walker_frame == 3]] = np.eye(len(L5_LABELS))[1]  # UNKNOWN at 3: a hole
    agents["yaw"][walker[walker_frame >= 7]] += math.radians(31.0)  # a 31 degree turn at frame 7: cut
    bus, bus_frame = _rows_of(frames, agents, 5)
    agents["extent"][bus[bus_frame >= 6], 0] *= 1.05  # ratio 1.05 < 1.1: one stretch
    agents["yaw"][bus[bus_frame >= 8]] += math.radians(29.0)  # 29 degrees < 30: one stretch
    write_l5kit_zarr(tmp_path / "s.zarr", (scenes, frames, agents))
    stretches = AgentSelection(split_stretches=True)

    alone = load_l5kit_scene(tmp_path, selection=IvSelection(n_ivs=1), agent_selection=stretches)
    # First stretches keep their track ids; later ones get fresh ids above every track id, in track order.
    assert sorted(alone.object_ids.tolist()) == [RECORDING_VEHICLE_ID, 1, 2, 5, 6, 7, 8]
    expected = {1: range(4), 6: range(4, 10), 2: range(3), 7: range(4, 7), 8: range(7, 10), 5: range(3, 10)}
    for object_id, frames_seen in expected.items():
        column = alone.index_of(object_id)
        assert alone.valid[:, column].tolist() == [f in frames_seen for f in range(N_FRAMES)], object_id
    np.testing.assert_allclose(alone.size_m[alone.index_of(6), 0], 4.7 * 1.12, atol=1e-5)  # each stretch its own box
    np.testing.assert_allclose(alone.xy[4:, alone.index_of(6)], agents["centroid"][follower[4:]], atol=1e-9)

    with_ivs = load_l5kit_scene(tmp_path, agent_selection=stretches)
    assert with_ivs.iv_ids == (RECORDING_VEHICLE_ID, 1, 5)  # chosen on the whole tracks
    assert with_ivs.valid[:, with_ivs.index_of(1)].all()  # an IV's track is never cut
    assert sorted(with_ivs.object_ids.tolist()) == [RECORDING_VEHICLE_ID, 1, 2, 5, 6, 7]  # the walker's stretches
    default = load_l5kit_scene(tmp_path)
    assert default.valid[:, default.index_of(2)].sum() == 9  # by default nothing is cut (only the UNKNOWN row is gone)


def test_agents_option_picks_the_selection(zarr_dir: Path) -> None:
    default = resolve_scenario(f"l5kit:{zarr_dir}", seed=0)
    for option, selection in (("near", AgentSelection()), ("all", None), ("stretches", AgentSelection(split_stretches=True))):
        chosen = resolve_scenario(f"l5kit:{zarr_dir}?agents={option}", seed=0)
        direct = load_l5kit_scene(zarr_dir, agent_selection=selection)
        assert chosen.object_ids.tolist() == direct.object_ids.tolist() and np.array_equal(chosen.valid, direct.valid)
    assert default.object_ids.tolist() == load_l5kit_scene(zarr_dir).object_ids.tolist()
    with pytest.raises(ValueError, match="agents must be one of near, stretches, all"):
        resolve_scenario(f"l5kit:{zarr_dir}?agents=some", seed=0)


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"max_host_distance_m": 0.0}, "max_host_distance_m must be positive"),
        ({"max_yaw_change_rad": -1.0}, "max_yaw_change_rad must be positive"),
        ({"max_area_ratio": 1.0}, "max_area_ratio must exceed 1"),
    ],
)
def test_bad_agent_selection_is_refused(settings: dict[str, float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        AgentSelection(**settings)  # type: ignore[arg-type]


# --- bad input -----------------------------------------------------------------------------------


def test_missing_or_ambiguous_groups_are_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_l5kit_scene(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="neither a zarr v2 group"):
        load_l5kit_scene(tmp_path)
    write_l5kit_zarr(tmp_path / "a.zarr")
    write_l5kit_zarr(tmp_path / "b.zarr")
    with pytest.raises(RawDataError, match="several zarr groups"):
        load_l5kit_scene(tmp_path)


def test_missing_array_is_named(tmp_path: Path) -> None:
    import zarr

    write_l5kit_zarr(tmp_path / "s.zarr")
    group = zarr.open_group(str(tmp_path / "s.zarr"), mode="a")
    del group["agents"]
    with pytest.raises(RawDataError, match="lacks the array 'agents'"):
        load_l5kit_scene(tmp_path)


def test_missing_field_is_named(tmp_path: Path) -> None:
    scenes, frames, agents = l5_arrays(N_FRAMES)
    without_yaw = np.zeros(agents.shape, dtype=[(n, agents.dtype.fields[n][0]) for n in agents.dtype.names if n != "yaw"])
    for name in without_yaw.dtype.names:
        without_yaw[name] = agents[name]
    write_l5kit_zarr(tmp_path / "s.zarr", (scenes, frames, without_yaw))
    with pytest.raises(RawDataError, match=r"agents lacks column\(s\) yaw"):
        load_l5kit_scene(tmp_path)


@pytest.mark.parametrize(
    ("labels", "message"),
    [(L5_LABELS[:-1], "names 16 labels"), ([*L5_LABELS[:-1], "PERCEPTION_LABEL_UFO"], "unknown l5kit labels .*UFO"), ("CAR", "'labels'")],
    ids=["wrong-length", "unknown-label", "not-a-list"],
)
def test_bad_labels_attribute_is_named(tmp_path: Path, labels: object, message: str) -> None:
    write_l5kit_zarr(tmp_path / "s.zarr", labels=labels)  # type: ignore[arg-type]
    with pytest.raises(RawDataError, match=message):
        load_l5kit_scene(tmp_path)


def test_empty_scene_and_bad_scene_index(tmp_path: Path) -> None:
    scenes, frames, agents = l5_arrays(N_FRAMES)
    write_l5kit_zarr(tmp_path / "s.zarr", (scenes, frames, agents))
    with pytest.raises(RawDataError, match="scene index 3 does not exist"):
        load_l5kit_scene(tmp_path, scene_index=3)
    scenes["frame_index_interval"][0] = (4, 5)
    write_l5kit_zarr(tmp_path / "s.zarr", (scenes, frames, agents))
    with pytest.raises(RawDataError, match="has 1 frame"):
        load_l5kit_scene(tmp_path)


@pytest.mark.parametrize("defect", ["timestamps", "intervals", "duplicate", "nan"])
def test_inconsistent_frames_and_agents_are_named(tmp_path: Path, defect: str) -> None:
    scenes, frames, agents = l5_arrays(N_FRAMES)
    if defect == "timestamps":
        frames["timestamp"][5] = frames["timestamp"][4]
        message = "timestamp is not strictly increasing"
    elif defect == "intervals":
        frames["agent_index_interval"][3, 0] += 1
        message = "agent_index_interval must be contiguous"
    elif defect == "duplicate":
        start = frames["agent_index_interval"][0, 0]
        agents["track_id"][start + 1] = agents["track_id"][start]
        message = "track_id 1 appears twice in frame 0"
    else:
        agents["centroid"][7, 1] = math.nan
        message = "column centroid has 1 non-finite value.* row 7"
    write_l5kit_zarr(tmp_path / "s.zarr", (scenes, frames, agents))
    with pytest.raises(RawDataError, match=message):
        load_l5kit_scene(tmp_path)


def test_not_a_zarr_store_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "s.zarr").mkdir()
    (tmp_path / "s.zarr" / ".zgroup").write_text("not json")
    with pytest.raises(RawDataError, match="not a readable zarr v2 group"):
        load_l5kit_scene(tmp_path)


# --- the real excerpt ------------------------------------------------------------------------------


def test_real_scene_converts() -> None:
    scenario = load_l5kit_scene(real(REAL_L5KIT), agent_selection=None)
    assert scenario.n_frames == 248 and 24.0 < scenario.duration_s < 25.5
    assert len(scenario.iv_ids) == 4 and scenario.iv_ids[0] == RECORDING_VEHICLE_ID
    counts = np.bincount(scenario.object_class, minlength=len(ObjectClass))
    assert counts[ObjectClass.CAR] > 300 and counts[ObjectClass.PEDESTRIAN] > 20 and counts[ObjectClass.CYCLIST] > 5
    host = scenario.index_of(RECORDING_VEHICLE_ID)
    assert 250.0 < np.linalg.norm(np.diff(scenario.xy[:, host], axis=0), axis=1).sum() < 290.0  # the host drives ~268 m
    # Recorded speeds of the following IV agree with its finite-difference speed on average.
    follower = scenario.index_of(scenario.iv_ids[1])
    fd_speed = np.linalg.norm(np.diff(scenario.xy[:, follower], axis=0), axis=1).sum() / scenario.duration_s
    assert np.linalg.norm(scenario.velocity_mps[:, follower], axis=1).mean() == pytest.approx(fd_speed, rel=0.2)


def test_real_scene_keeps_what_l5kit_keeps() -> None:
    everything = load_l5kit_scene(real(REAL_L5KIT), agent_selection=None)
    near = load_l5kit_scene(real(REAL_L5KIT))
    stretches = load_l5kit_scene(real(REAL_L5KIT), agent_selection=AgentSelection(split_stretches=True))
    assert near.iv_ids == everything.iv_ids == stretches.iv_ids  # chosen on the whole tracks
    for scenario in (near, stretches):
        distance_m = np.linalg.norm(scenario.xy - scenario.xy[:, :1], axis=-1)
        assert distance_m[scenario.valid & ~scenario.is_iv[None]].max() < 50.0
        for iv in scenario.iv_ids:  # the IVs' tracks are as recorded
            assert np.array_equal(scenario.valid[:, scenario.index_of(iv)], everything.valid[:, everything.index_of(iv)])
    # Over half the labelled objects are only ever seen 50 m or more away; l5kit's box-jump cuts make many short stretches.
    assert everything.n_objects == 376 and near.n_objects == 167 and stretches.n_objects == 1039
    # The perception tracks' centroids jitter by ~0.1 m per axis (annotated AV2 cuboids: ~0.002 m).
    assert 0.07 < near.reference_noise_m < 0.15 and 0.07 < everything.reference_noise_m < 0.15
