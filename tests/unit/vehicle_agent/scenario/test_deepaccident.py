"""DeepAccident adapter, on a tiny scenario written here in the raw label/calib format (raw_deepaccident.py)."""

from __future__ import annotations

import math
import os
import pickle
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from launcher.scenarios import convert_scenario, resolve_scenario
from tests.unit.vehicle_agent.scenario.raw_deepaccident import (
    AGENT_ACTORS,
    FIRST_FRAME,
    INFRA_XY_M,
    INFRA_YAW_RAD,
    MISSING_FRAME,
    MOTORCYCLE_ID,
    N_FRAMES,
    NAN_VELOCITY_FRAME,
    PEDESTRIAN_ID,
    SCENARIO,
    SCENARIO_TYPE,
    TRACKS,
    TRUCK_ID,
    VAN_FIRST,
    VAN_ID,
    DeepAccidentFixture,
    write_deepaccident_fixture,
)
from vehicle_agent.scenario.conversion import RawDataError
from vehicle_agent.scenario.deepaccident import (
    AGENT_OBJECT_ID_BASE,
    DATASET_EPOCH_NS,
    POLE_SIZE_M,
    VIEWS_SOURCE,
    load_deepaccident_scenario,
)
from vehicle_agent.scenario.model import ObjectClass, Scenario

INFRA_ID = AGENT_OBJECT_ID_BASE + 4
CLASSES = {"car": ObjectClass.CAR, "van": ObjectClass.VAN, "truck": ObjectClass.TRUCK, "motorcycle": ObjectClass.CYCLIST}
CLASSES |= {"pedestrian": ObjectClass.PEDESTRIAN}


@pytest.fixture
def fx(tmp_path: Path) -> DeepAccidentFixture:
    return write_deepaccident_fixture(tmp_path / "DeepAccident")


def _load(fx: DeepAccidentFixture) -> Scenario:
    return load_deepaccident_scenario(fx.root, fx.scenario)


def _wrapped(angle: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * angle))


def _label(fx: DeepAccidentFixture, agent: str, frame_index: int, sensor: str = "label", ext: str = "txt") -> Path:
    return fx.root / SCENARIO_TYPE / agent / sensor / SCENARIO / f"{SCENARIO}_{FIRST_FRAME + frame_index:03d}.{ext}"


def _edit(fx: DeepAccidentFixture, agent: str, frame_index: int, change: Callable[[list[str]], list[str]]) -> Path:
    path = _label(fx, agent, frame_index)
    path.write_text("\n".join(change(path.read_text().splitlines())) + "\n")
    return path


def _line_of(lines: list[str], vehicle_id: int) -> int:
    return next(i for i, line in enumerate(lines) if i and line.split()[-3] == str(vehicle_id))


def _keep_agents(fx: DeepAccidentFixture, *agents: str) -> None:
    for folder in (fx.root / SCENARIO_TYPE).iterdir():
        if folder.name not in agents:
            shutil.rmtree(folder)


def test_boxes_are_moved_from_each_agents_lidar_frame_into_the_world(fx: DeepAccidentFixture) -> None:
    scenario = _load(fx)
    assert scenario.name == f"deepaccident:{SCENARIO_TYPE}/{SCENARIO}" and scenario.n_frames == N_FRAMES
    for actor, track in TRACKS.items():
        column = scenario.index_of(actor)
        valid = scenario.valid[:, column]
        assert valid.tolist() == [f >= track.first for f in range(N_FRAMES)], actor
        np.testing.assert_allclose(scenario.xy[valid, column], fx.truth_xy_m(actor)[valid], atol=1e-6)
        np.testing.assert_allclose(scenario.position_m[valid, column, 2], track.z_m(), atol=1e-6)
        np.testing.assert_allclose(_wrapped(scenario.yaw_rad[valid, column] - track.yaw_rad), 0.0, atol=1e-6)
        np.testing.assert_allclose(scenario.velocity_mps[valid, column], np.broadcast_to(track.velocity_mps, (valid.sum(), 2)), atol=1e-6)
        np.testing.assert_allclose(scenario.size_m[column], track.size_m)
        assert scenario.object_class[column] == CLASSES[track.class_name]


def test_carla_left_handed_yaw_and_vy_are_negated(fx: DeepAccidentFixture) -> None:
    # The raw file holds CARLA's (left-handed) heading and vy of the parked truck (yaw 0.3 rad in
    # the world, the ego's LiDAR turned by +90 degrees) and of the northbound ego_vehicle_behind.
    fields = _label(fx, "ego_vehicle", 0).read_text().splitlines()
    truck = fields[_line_of(fields, TRUCK_ID)].split()
    assert float(truck[7]) == pytest.approx(-(0.3 - 0.5 * math.pi), abs=1e-8)
    behind = fields[_line_of(fields, AGENT_ACTORS["ego_vehicle_behind"])].split()
    assert float(behind[8]) == pytest.approx(8.0) and float(behind[9]) == pytest.approx(0.0, abs=1e-8)  # along the LiDAR's x
    other = fields[_line_of(fields, AGENT_ACTORS["other_vehicle"])].split()
    assert float(other[9]) == pytest.approx(-8.0)  # westbound = the ego LiDAR's +y, written as CARLA's -vy
    scenario = _load(fx)
    assert scenario.yaw_rad[0, scenario.index_of(TRUCK_ID)] == pytest.approx(0.3, abs=1e-6)
    np.testing.assert_allclose(scenario.velocity_mps[0, scenario.index_of(AGENT_ACTORS["other_vehicle"])], [-8.0, 0.0], atol=1e-6)


def test_lidar_to_ego_is_applied_and_absent_agents_are_skipped(fx: DeepAccidentFixture) -> None:
    # Only the infrastructure (LiDAR raised 5 m and turned 0.2 rad on its pole) is left: every
    # box comes from its frame, the vehicles are ordinary actors and only the pole is an IV.
    _keep_agents(fx, "infrastructure")
    scenario = _load(fx)
    assert scenario.iv_ids == (INFRA_ID,) and scenario.views is not None and scenario.views.party_ids.tolist() == [INFRA_ID]
    for actor, track in TRACKS.items():
        column = scenario.index_of(actor)
        valid = scenario.valid[:, column]
        np.testing.assert_allclose(scenario.position_m[valid, column, :2], fx.truth_xy_m(actor)[valid], atol=1e-6)
        np.testing.assert_allclose(scenario.position_m[valid, column, 2], track.z_m(), atol=1e-6)
        np.testing.assert_allclose(_wrapped(scenario.yaw_rad[valid, column] - track.yaw_rad), 0.0, atol=1e-6)


def test_agents_are_the_ivs_under_their_derived_actor_ids(fx: DeepAccidentFixture) -> None:
    scenario = _load(fx)
    expected = (*AGENT_ACTORS.values(), INFRA_ID)
    assert scenario.iv_ids == expected and scenario.object_ids[:5].tolist() == list(expected)
    assert scenario.views is not None and scenario.views.party_ids.tolist() == list(expected)
    # Each agent's own box (-100) and the others' boxes of it are one object: nine in all.
    assert scenario.n_objects == len(TRACKS) + 1
    for agent, actor in AGENT_ACTORS.items():
        assert scenario.valid[:, scenario.index_of(actor)].all(), agent


def test_agent_nobody_else_lists_keeps_its_own_object_id(fx: DeepAccidentFixture) -> None:
    _keep_agents(fx, "ego_vehicle")
    scenario = _load(fx)
    assert scenario.iv_ids == (AGENT_OBJECT_ID_BASE,)
    ego = scenario.index_of(AGENT_OBJECT_ID_BASE)
    np.testing.assert_allclose(scenario.xy[:, ego], fx.truth_xy_m(AGENT_ACTORS["ego_vehicle"]), atol=1e-6)
    assert AGENT_ACTORS["ego_vehicle"] not in scenario.object_ids.tolist()


def test_absent_agent_folder_is_skipped_and_its_actor_stays_an_object(fx: DeepAccidentFixture) -> None:
    shutil.rmtree(fx.root / SCENARIO_TYPE / "other_vehicle_behind")
    scenario = _load(fx)
    actor = AGENT_ACTORS["other_vehicle_behind"]
    assert actor not in scenario.iv_ids and len(scenario.iv_ids) == 4
    assert scenario.valid[:, scenario.index_of(actor)].all()


def test_infrastructure_is_a_fixed_pole(fx: DeepAccidentFixture) -> None:
    scenario = _load(fx)
    pole = scenario.index_of(INFRA_ID)
    assert scenario.valid[:, pole].all() and scenario.object_class[pole] == ObjectClass.CAR
    np.testing.assert_allclose(scenario.size_m[pole], POLE_SIZE_M)
    np.testing.assert_allclose(scenario.position_m[:, pole], np.broadcast_to([*INFRA_XY_M, 0.5 * POLE_SIZE_M[2]], (N_FRAMES, 3)))
    np.testing.assert_allclose(scenario.yaw_rad[:, pole], INFRA_YAW_RAD)
    assert not scenario.velocity_mps[:, pole].any()


def test_views_are_boxes_with_lidar_points_or_camera_visibility(fx: DeepAccidentFixture) -> None:
    scenario = _load(fx)
    views = scenario.views
    assert views is not None and views.source == VIEWS_SOURCE and views.position_m is None
    ego, other, ego_behind, other_behind, infra = range(5)
    walker = scenario.index_of(PEDESTRIAN_ID)
    # 0 points and not in a camera: the ego never sees the pedestrian, which fusion has to bring.
    assert not views.seen[:, ego, walker].any() and views.seen[:, infra, walker].all()
    assert views.seen[:, ego_behind, scenario.index_of(TRUCK_ID)].all()  # camera only
    van = scenario.index_of(VAN_ID)
    assert views.seen[:, other, van].tolist() == [f >= VAN_FIRST for f in range(N_FRAMES)]  # 3 LiDAR points only
    assert not views.seen[:, np.arange(5), np.arange(5)].any()  # nobody sees itself
    # other_vehicle_behind has no files at MISSING_FRAME: it sees nothing there, yet the others place it.
    assert not views.seen[MISSING_FRAME, other_behind].any() and views.seen[MISSING_FRAME - 1, other_behind].sum() == 7
    assert scenario.valid[MISSING_FRAME, scenario.index_of(AGENT_ACTORS["other_vehicle_behind"])]
    assert views.seen[:, ego, scenario.index_of(AGENT_ACTORS["other_vehicle"])].all()


def test_nan_label_velocity_falls_back_to_finite_differences(fx: DeepAccidentFixture) -> None:
    assert "nan" in _label(fx, "ego_vehicle", NAN_VELOCITY_FRAME).read_text()
    scenario = _load(fx)
    motorcycle = scenario.index_of(MOTORCYCLE_ID)
    np.testing.assert_allclose(scenario.velocity_mps[NAN_VELOCITY_FRAME, motorcycle], TRACKS[MOTORCYCLE_ID].velocity_mps, atol=1e-6)
    assert scenario.object_class[motorcycle] == ObjectClass.CYCLIST


def test_frame_numbers_from_file_names_give_10hz_times_and_unidentified_rows_are_dropped(fx: DeepAccidentFixture) -> None:
    scenario = _load(fx)
    np.testing.assert_array_equal(scenario.timestamps_ns, DATASET_EPOCH_NS + (FIRST_FRAME + np.arange(N_FRAMES)) * 100_000_000)
    # The ego's row with vehicle_id -1 at (30, 30) in its LiDAR frame is no object.
    assert scenario.n_objects == len(TRACKS) + 1


def test_convert_round_trip_keeps_arrays_and_views(fx: DeepAccidentFixture, tmp_path: Path) -> None:
    out = tmp_path / "deepaccident.npz"
    converted = convert_scenario(fx.spec, out)
    loaded = Scenario.load(out)
    assert loaded.name == converted.name and loaded.iv_ids == converted.iv_ids
    for field in ("timestamps_ns", "object_ids", "object_class", "size_m", "position_m", "yaw_rad", "velocity_mps", "valid"):
        np.testing.assert_array_equal(getattr(loaded, field), getattr(converted, field), err_msg=field)
    assert loaded.views is not None and converted.views is not None
    np.testing.assert_array_equal(loaded.views.party_ids, converted.views.party_ids)
    np.testing.assert_array_equal(loaded.views.seen, converted.views.seen)
    assert loaded.views.source == converted.views.source and loaded.views.position_m is None


def test_progress_is_reported_in_order(fx: DeepAccidentFixture) -> None:
    seen: list[float] = []
    load_deepaccident_scenario(fx.root, fx.scenario, progress=lambda stage, fraction: seen.append(fraction))
    assert seen and seen == sorted(seen) and seen[-1] < 1.0


# --- bad input -----------------------------------------------------------------------------------


def test_missing_or_unknown_scenario_lists_the_available_ones(fx: DeepAccidentFixture) -> None:
    with pytest.raises(FileNotFoundError, match=f"available: {SCENARIO_TYPE}/{SCENARIO}"):
        load_deepaccident_scenario(fx.root, f"{SCENARIO_TYPE}/Town01_nothing")
    with pytest.raises(ValueError, match=f"needs \\?scenario=.*available .*{SCENARIO}"):
        resolve_scenario(f"deepaccident:{fx.root}", seed=0)
    with pytest.raises(FileNotFoundError, match="DeepAccident root"):
        load_deepaccident_scenario(fx.root / "nowhere", fx.scenario)
    assert resolve_scenario(fx.spec, seed=0).n_frames == N_FRAMES


def test_missing_calib_is_named(fx: DeepAccidentFixture) -> None:
    _label(fx, "other_vehicle", 4, "calib", "pkl").unlink()
    with pytest.raises(FileNotFoundError, match=f"calib file .*other_vehicle/calib/.*{SCENARIO}_005.pkl"):
        _load(fx)


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_calib_pickles_of_every_protocol_and_numpy_1_load(fx: DeepAccidentFixture, protocol: int) -> None:
    expected = _load(fx)
    for agent in ("ego_vehicle", "infrastructure"):
        path = _label(fx, agent, 0, "calib", "pkl")
        data = pickle.dumps(pickle.loads(path.read_bytes()), protocol=protocol)
        # Protocols 0-3 name globals in newline-ended text: rename them as numpy 1 wrote them.
        path.write_bytes(data.replace(b"numpy._core", b"numpy.core") if protocol < 4 else data)
    np.testing.assert_array_equal(_load(fx).position_m, expected.position_m)


class _Sneaky:
    def __reduce__(self) -> tuple[object, tuple[()]]:
        return (os.getcwd, ())


@pytest.mark.parametrize(
    ("calib", "message"),
    [
        ({"lidar_to_ego": np.eye(4), "ego_to_world": _Sneaky()}, "refers to posix.getcwd.* refused"),
        ({"ego_to_world": np.eye(4)}, "calib lacks field lidar_to_ego"),
        ({"lidar_to_ego": np.eye(3), "ego_to_world": np.eye(4)}, "field lidar_to_ego must be a finite 4x4 matrix"),
        ([np.eye(4)], "holds a list, expected a dict"),
    ],
    ids=["code", "missing-key", "bad-shape", "not-a-dict"],
)
def test_bad_calib_is_an_error(fx: DeepAccidentFixture, calib: object, message: str) -> None:
    path = _label(fx, "ego_vehicle_behind", 2, "calib", "pkl")
    path.write_bytes(pickle.dumps(calib))
    with pytest.raises(RawDataError, match=f"{SCENARIO}_003.pkl.*{message}"):
        _load(fx)
    path.write_bytes(b"not a pickle")
    with pytest.raises(RawDataError, match="not a readable calib pickle"):
        _load(fx)


def _set_field(vehicle_id: int, field: int, value: str) -> Callable[[list[str]], list[str]]:
    def change(lines: list[str]) -> list[str]:
        row = _line_of(lines, vehicle_id)
        tokens = lines[row].split()
        tokens[field] = value
        lines[row] = " ".join(tokens)
        return lines

    return change


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (_set_field(TRUCK_ID, 0, "tram"), "field class has unknown DeepAccident classes \\['tram'\\]"),
        (_set_field(TRUCK_ID, -1, "yes"), "field camera_visible must be True or False"),
        (_set_field(TRUCK_ID, 2, "north"), "fields x .. vy, vehicle_id and num_lidar_pts must be numbers"),
        (_set_field(TRUCK_ID, 4, "-2.0"), "fields l w h must be positive"),
        (_set_field(TRUCK_ID, 1, "nan"), "fields x y z l w h yaw have non-finite values"),
        (_set_field(TRUCK_ID, -3, "-7"), "field vehicle_id is -7"),
        (_set_field(TRUCK_ID, -3, "-100"), "vehicle_id is -100 .* on more than one line"),
        (_set_field(TRUCK_ID, -3, str(VAN_ID)), f"field vehicle_id {VAN_ID} is on more than one line"),
        (_set_field(TRUCK_ID, 1, "3.0"), f"box of vehicle_id {TRUCK_ID} .* lies .* m from the first agent's box"),
        (lambda lines: [*lines, "car 1 2 3"], "a box line has 4 fields, expected 13 or more"),
    ],
    ids=["class", "camera", "number", "size", "nan", "negative-id", "two-own", "twice", "disagree", "short"],
)
def test_bad_label_names_file_and_field(fx: DeepAccidentFixture, change: Callable[[list[str]], list[str]], message: str) -> None:
    _edit(fx, "other_vehicle", 6, change)
    with pytest.raises(RawDataError, match=f"other_vehicle/label/{SCENARIO}/{SCENARIO}_007.txt.*{message}"):
        _load(fx)


def test_extra_fields_before_the_last_three_are_ignored(fx: DeepAccidentFixture) -> None:
    before = _load(fx)
    _edit(fx, "ego_vehicle", 0, lambda lines: [lines[0], *(" ".join([*t[:10], "0.0", *t[10:]]) for t in map(str.split, lines[1:]))])
    after = _load(fx)
    np.testing.assert_array_equal(after.position_m, before.position_m)
    assert after.views is not None and before.views is not None
    np.testing.assert_array_equal(after.views.seen, before.views.seen)


@pytest.mark.parametrize(
    ("name", "message"),
    [(f"{SCENARIO}_x12.txt", "file name must be .*_<frame number>.txt"), (f"{SCENARIO}_01.txt", "frame number 1 is also the frame of")],
    ids=["not-a-number", "same-frame"],
)
def test_bad_frame_file_names(fx: DeepAccidentFixture, name: str, message: str) -> None:
    shutil.copy(_label(fx, "infrastructure", 0), fx.root / SCENARIO_TYPE / "infrastructure" / "label" / SCENARIO / name)
    with pytest.raises(RawDataError, match=message):
        _load(fx)


def test_frame_no_agent_has_is_an_error(fx: DeepAccidentFixture) -> None:
    for agent in (fx.root / SCENARIO_TYPE).iterdir():
        _label(fx, agent.name, 8).unlink(missing_ok=True)
    with pytest.raises(RawDataError, match="no agent has a label file between frames 8 and 10"):
        _load(fx)
