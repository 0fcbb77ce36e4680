"""Argoverse 2 sensor-log adapter, on a tiny log written here in the real Feather format and on the real excerpt."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tests.unit.vehicle_agent.scenario.raw_fixtures import (
    AV2_EGO_SPEED_MPS,
    AV2_EGO_YAW_RAD,
    AV2_TRACKS,
    REAL_AV2_LOG,
    av2_ego_pose,
    av2_sweep_times_ns,
    av2_tables,
    real,
    write_av2_log,
    write_feather,
)
from vehicle_agent.scenario.av2 import (
    RECORDING_VEHICLE_CENTER_AHEAD_OF_ORIGIN_M,
    RECORDING_VEHICLE_ID,
    RECORDING_VEHICLE_SIZE_M,
    load_av2_sensor_log,
)
from vehicle_agent.scenario.conversion import RawDataError
from vehicle_agent.scenario.model import ObjectClass, Scenario
from vehicle_agent.scenario.virtual_ivs import IvSelection

N_FRAMES = 12


def _find(scenario: Scenario, uuid: str) -> int:
    """Column of the track whose first valid city position matches the fixture's truth."""
    _, _, xy0, velocity, _, first = AV2_TRACKS[uuid]
    t_s = (av2_sweep_times_ns(N_FRAMES)[first] - av2_sweep_times_ns(N_FRAMES)[0]) / 1e9
    expected = np.array(xy0) + np.array(velocity) * t_s
    hits = np.flatnonzero(scenario.valid[first] & (np.linalg.norm(scenario.xy[first] - expected, axis=1) < 1e-6))
    assert hits.size == 1, f"{uuid} not found exactly once"
    return int(hits[0])


@pytest.fixture
def log_dir(tmp_path: Path) -> Path:
    return write_av2_log(tmp_path / "log-0001", N_FRAMES)


def test_cuboids_are_moved_into_the_city_frame(log_dir: Path) -> None:
    scenario = load_av2_sensor_log(log_dir)
    assert scenario.name == "av2:log-0001" and scenario.n_frames == N_FRAMES
    np.testing.assert_array_equal(scenario.timestamps_ns, av2_sweep_times_ns(N_FRAMES))
    times_s = (scenario.timestamps_ns - scenario.timestamps_ns[0]) / 1e9
    for uuid, (category, size, xy0, velocity, yaw, first) in AV2_TRACKS.items():
        if category == "BOLLARD":
            continue
        column = _find(scenario, uuid)
        frames = np.arange(first, N_FRAMES)
        assert scenario.valid[:, column].tolist() == [f >= first for f in range(N_FRAMES)]
        np.testing.assert_allclose(scenario.xy[frames, column], np.array(xy0) + np.outer(times_s[frames], velocity), atol=1e-9)
        np.testing.assert_allclose(scenario.position_m[frames, column, 2], 10.0 + 0.5 * size[2], atol=1e-9)
        np.testing.assert_allclose(np.angle(np.exp(1j * (scenario.yaw_rad[frames, column] - yaw))), 0.0, atol=1e-9)
        np.testing.assert_allclose(scenario.size_m[column], size)
        # No velocities in AV2: central differences of constant-velocity tracks recover them exactly.
        np.testing.assert_allclose(scenario.velocity_mps[frames, column], np.broadcast_to(velocity, (frames.size, 2)), atol=1e-6)


def test_categories_map_onto_object_classes_and_clutter_is_dropped(log_dir: Path) -> None:
    scenario = load_av2_sensor_log(log_dir)
    assert scenario.n_objects == len(AV2_TRACKS)  # 5 tracks + the recording vehicle - the bollard
    assert scenario.object_class[_find(scenario, "c1111111-mover")] == ObjectClass.CAR
    assert scenario.object_class[_find(scenario, "p2222222-walker")] == ObjectClass.PEDESTRIAN
    assert scenario.object_class[_find(scenario, "t4444444-trailer")] == ObjectClass.TRUCK
    assert scenario.object_ids.tolist() == list(range(scenario.n_objects))


def test_recording_vehicle_is_object_zero_from_its_poses(log_dir: Path) -> None:
    scenario = load_av2_sensor_log(log_dir)
    ego = scenario.index_of(RECORDING_VEHICLE_ID)
    origin, yaw = av2_ego_pose(scenario.timestamps_ns)
    ahead = RECORDING_VEHICLE_CENTER_AHEAD_OF_ORIGIN_M * np.array([math.cos(yaw), math.sin(yaw)])
    assert scenario.valid[:, ego].all() and scenario.object_class[ego] == ObjectClass.CAR
    np.testing.assert_allclose(scenario.xy[:, ego], origin[:, :2] + ahead, atol=1e-9)
    np.testing.assert_allclose(scenario.yaw_rad[:, ego], AV2_EGO_YAW_RAD)
    np.testing.assert_allclose(scenario.size_m[ego], RECORDING_VEHICLE_SIZE_M)
    np.testing.assert_allclose(scenario.velocity_mps[:, ego], np.broadcast_to([0.0, AV2_EGO_SPEED_MPS], (N_FRAMES, 2)), atol=1e-6)


def test_virtual_ivs_are_nearby_driven_vehicles(log_dir: Path) -> None:
    scenario = load_av2_sensor_log(log_dir)
    parked, mover = _find(scenario, "c0000000-parked"), _find(scenario, "c1111111-mover")
    # The trailer is towed, the far car never near, the walker no vehicle: only 3 IVs although 4 are asked for.
    assert scenario.iv_ids[0] == RECORDING_VEHICLE_ID
    assert set(scenario.iv_ids) == {RECORDING_VEHICLE_ID, int(scenario.object_ids[parked]), int(scenario.object_ids[mover])}
    assert len(load_av2_sensor_log(log_dir, IvSelection(n_ivs=2)).iv_ids) == 2
    assert load_av2_sensor_log(log_dir, IvSelection(n_ivs=1)).iv_ids == (RECORDING_VEHICLE_ID,)


def test_log_of_clutter_only_keeps_the_recording_vehicle(log_dir: Path) -> None:
    annotations, _ = av2_tables(N_FRAMES)
    bollard = np.asarray(annotations["category"]) == "BOLLARD"
    _rewrite(log_dir, {name: np.asarray(values)[bollard] for name, values in annotations.items()})
    scenario = load_av2_sensor_log(log_dir)
    assert scenario.object_ids.tolist() == [RECORDING_VEHICLE_ID] and scenario.iv_ids == (RECORDING_VEHICLE_ID,)
    assert scenario.n_frames == N_FRAMES


def test_progress_is_reported_in_order(log_dir: Path) -> None:
    seen: list[float] = []
    load_av2_sensor_log(log_dir, progress=lambda stage, fraction: seen.append(fraction))
    assert seen and seen == sorted(seen) and 0.0 <= seen[0] and seen[-1] < 1.0


# --- bad input -----------------------------------------------------------------------------------


def _rewrite(log_dir: Path, annotations: dict | None = None, poses: dict | None = None) -> None:
    if annotations is not None:
        write_feather(log_dir / "annotations.feather", annotations)
    if poses is not None:
        write_feather(log_dir / "city_SE3_egovehicle.feather", poses)


def test_missing_directory_and_files_are_named(tmp_path: Path, log_dir: Path) -> None:
    with pytest.raises(FileNotFoundError, match="log directory .*nowhere"):
        load_av2_sensor_log(tmp_path / "nowhere")
    (log_dir / "city_SE3_egovehicle.feather").unlink()
    with pytest.raises(FileNotFoundError, match="city_SE3_egovehicle.feather"):
        load_av2_sensor_log(log_dir)
    (log_dir / "annotations.feather").unlink()
    with pytest.raises(FileNotFoundError, match="annotations.feather"):
        load_av2_sensor_log(log_dir)


@pytest.mark.parametrize("file", ["annotations", "poses"])
def test_missing_column_is_named(log_dir: Path, file: str) -> None:
    annotations, poses = av2_tables(N_FRAMES)
    table = annotations if file == "annotations" else poses
    del table["qz"]
    _rewrite(log_dir, annotations, poses)
    with pytest.raises(RawDataError, match=r"lacks column\(s\) qz"):
        load_av2_sensor_log(log_dir)


def test_empty_log_is_an_error(log_dir: Path) -> None:
    annotations, _ = av2_tables(N_FRAMES)
    _rewrite(log_dir, {name: values[:0] for name, values in annotations.items()})
    with pytest.raises(RawDataError, match="annotations.feather has no rows"):
        load_av2_sensor_log(log_dir)


def test_single_sweep_is_an_error(log_dir: Path) -> None:
    annotations, _ = av2_tables(N_FRAMES)
    first = np.asarray(annotations["timestamp_ns"]) == annotations["timestamp_ns"][0]
    _rewrite(log_dir, {name: np.asarray(values)[first] for name, values in annotations.items()})
    with pytest.raises(RawDataError, match="two or more sweeps"):
        load_av2_sensor_log(log_dir)


def test_sweep_without_an_exact_pose_is_an_error(log_dir: Path) -> None:
    _, poses = av2_tables(N_FRAMES)
    keep = np.asarray(poses["timestamp_ns"]) != av2_sweep_times_ns(N_FRAMES)[4]
    _rewrite(log_dir, poses={name: np.asarray(values)[keep] for name, values in poses.items()})
    with pytest.raises(RawDataError, match=f"no ego pose at timestamp_ns {av2_sweep_times_ns(N_FRAMES)[4]}"):
        load_av2_sensor_log(log_dir)


@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        ("category", "SPACESHIP", "unknown Argoverse 2 categories .*SPACESHIP"),
        ("length_m", -1.0, "column length_m/width_m/height_m has 1 value.* not positive"),
        ("tx_m", float("nan"), "column tx_m has 1 non-finite"),
        ("tx_m", None, "column tx_m has 1 missing"),
        ("timestamp_ns", "soon", "timestamp_ns must be numeric"),
    ],
    ids=["unknown-category", "negative-size", "nan-position", "null", "text-timestamp"],
)
def test_bad_values_name_the_column(log_dir: Path, column: str, value: object, message: str) -> None:
    annotations, _ = av2_tables(N_FRAMES)
    values = list(annotations[column]) if column != "timestamp_ns" else [str(v) for v in annotations[column]]
    values[0] = value
    annotations[column] = values
    _rewrite(log_dir, annotations)
    with pytest.raises(RawDataError, match=message):
        load_av2_sensor_log(log_dir)


def test_duplicate_cuboid_is_an_error(log_dir: Path) -> None:
    annotations, _ = av2_tables(N_FRAMES)
    _rewrite(log_dir, {name: [*values, values[0]] for name, values in annotations.items()})
    with pytest.raises(RawDataError, match="has two cuboids at timestamp_ns"):
        load_av2_sensor_log(log_dir)


def test_not_a_feather_file_is_an_error(log_dir: Path) -> None:
    (log_dir / "annotations.feather").write_text("timestamp_ns,track_uuid\n1,a\n")
    with pytest.raises(RawDataError, match="not a readable Feather"):
        load_av2_sensor_log(log_dir)


# --- the real excerpt ------------------------------------------------------------------------------


def test_real_log_converts_with_static_objects_static_in_the_city() -> None:
    scenario = load_av2_sensor_log(real(REAL_AV2_LOG))
    assert scenario.n_frames == 156 and 14.0 < scenario.duration_s < 16.0
    assert scenario.dt_s == pytest.approx(0.1, abs=0.002)
    assert len(scenario.iv_ids) == 4 and scenario.iv_ids[0] == RECORDING_VEHICLE_ID
    counts = np.bincount(scenario.object_class, minlength=len(ObjectClass))
    # 17 PEDESTRIAN tracks + 1 STROLLER; bollards and cones are dropped.
    assert counts[ObjectClass.CAR] > 50 and counts[ObjectClass.PEDESTRIAN] == 17 + 1 and counts[ObjectClass.TRUCK] >= 3
    ego = scenario.index_of(RECORDING_VEHICLE_ID)
    assert 65.0 < np.linalg.norm(np.diff(scenario.xy[:, ego], axis=0), axis=1).sum() < 80.0  # ego drives ~72 m
    # Parked cars must stand still in the city frame (the ego drives 72 m past them): the median
    # fully-tracked car spans < 1 m over the whole log, which is annotation jitter of its box.
    cars = np.flatnonzero((scenario.object_class == ObjectClass.CAR) & scenario.valid.all(axis=0))
    spread_m = np.linalg.norm(scenario.xy[:, cars].max(axis=0) - scenario.xy[:, cars].min(axis=0), axis=1)
    assert np.median(spread_m) < 1.0
    for iv in scenario.iv_ids:
        assert ObjectClass(int(scenario.object_class[scenario.index_of(iv)])) in (
            ObjectClass.CAR,
            ObjectClass.VAN,
            ObjectClass.TRUCK,
            ObjectClass.BUS,
        )
