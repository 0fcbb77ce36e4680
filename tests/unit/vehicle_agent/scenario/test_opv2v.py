"""OPV2V / V2XSet and V2V4Real adapters, on tiny scenarios written here in their raw yaml layout."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml

from launcher.scenarios import convert_scenario, resolve_scenario
from tests.unit.vehicle_agent.scenario.raw_opv2v import (
    CAV_LABEL_OFFSET_M,
    OPV2V_FIRST_STEM,
    OPV2V_FRAMES,
    OPV2V_MISSING,
    OPV2V_SCENARIO,
    V2V4REAL_DISAGREEMENT_M,
    V2V4REAL_MATRIX_FRAMES,
    V2V4REAL_SCENARIO,
    CooperativeFixture,
    write_opv2v_fixture,
    write_v2v4real_fixture,
)
from vehicle_agent.scenario.conversion import RawDataError
from vehicle_agent.scenario.model import ObjectClass, Scenario
from vehicle_agent.scenario.opv2v import (
    DATASET_EPOCH_NS,
    OPV2V_VIEW_SOURCE,
    ROADSIDE_ID_BASE,
    ROADSIDE_SIZE_M,
    TYPICAL_CAR_SIZE_M,
    V2V4REAL_CAV_ID_BASE,
    V2V4REAL_CLASSES,
    V2V4REAL_VIEW_SOURCE,
    _agents,
    load_opv2v_scenario,
    load_v2v4real_scenario,
)

RSU = ROADSIDE_ID_BASE + 1
TESLA, ASTUFF = V2V4REAL_CAV_ID_BASE, V2V4REAL_CAV_ID_BASE + 1


@pytest.fixture
def opv2v(tmp_path: Path) -> CooperativeFixture:
    return write_opv2v_fixture(tmp_path)


@pytest.fixture
def v2v4real(tmp_path: Path) -> CooperativeFixture:
    return write_v2v4real_fixture(tmp_path)


def _columns(scenario: Scenario, truth: CooperativeFixture) -> list[int]:
    assert sorted(scenario.object_ids.tolist()) == sorted(truth.object_ids.tolist())
    return [scenario.index_of(int(i)) for i in truth.object_ids]


def _assert_recovers(scenario: Scenario, truth: CooperativeFixture) -> None:
    cols = _columns(scenario, truth)
    valid = truth.valid
    np.testing.assert_array_equal(scenario.timestamps_ns, truth.timestamps_ns)
    np.testing.assert_array_equal(scenario.valid[:, cols], valid)
    np.testing.assert_allclose(scenario.position_m[:, cols][valid], truth.position_m[valid], atol=1e-6)
    np.testing.assert_allclose(np.angle(np.exp(1j * (scenario.yaw_rad[:, cols][valid] - truth.yaw_rad[valid]))), 0.0, atol=1e-6)
    np.testing.assert_allclose(scenario.velocity_mps[:, cols][valid], truth.velocity_mps[valid], atol=1e-6)
    np.testing.assert_allclose(scenario.size_m[cols], truth.size_m, atol=1e-9)
    np.testing.assert_array_equal(scenario.object_class[cols], truth.object_class)


def _edit(folder: Path, pattern: str, change: Callable[[dict], None]) -> None:
    for path in sorted(folder.glob(pattern)):
        data = yaml.safe_load(path.read_text())
        change(data)
        path.write_text(yaml.safe_dump(data))


# --- OPV2V / V2XSet ----------------------------------------------------------------------------------


def test_opv2v_recovers_the_right_handed_truth(opv2v: CooperativeFixture) -> None:
    # Mirrored y and yaw, degrees, half extents, box centre = location + center, speeds in km/h.
    scenario = load_opv2v_scenario(opv2v.path)
    assert scenario.name == f"opv2v:{OPV2V_SCENARIO}" and scenario.n_frames == OPV2V_FRAMES
    _assert_recovers(scenario, opv2v)
    # Car 701 drives towards -x with heading pi: a left-handed yaw left unflipped would point it elsewhere.
    car = scenario.index_of(701)
    assert abs(abs(scenario.yaw_rad[0, car]) - math.pi) < 1e-9 and scenario.velocity_mps[0, car, 0] < -6.9


def test_opv2v_time_is_the_stem_times_twenty_hertz_ticks(opv2v: CooperativeFixture) -> None:
    scenario = load_opv2v_scenario(opv2v.path)
    stems = OPV2V_FIRST_STEM + 2 * np.arange(OPV2V_FRAMES)
    np.testing.assert_array_equal(scenario.timestamps_ns, DATASET_EPOCH_NS + stems * 50_000_000)
    assert scenario.dt_s == pytest.approx(0.1)


def test_opv2v_inconsistent_stems_are_an_error(opv2v: CooperativeFixture) -> None:
    odd = opv2v.path / "641" / f"{OPV2V_FIRST_STEM + 3:06d}.yaml"  # 000071 between 000070 and 000072
    odd.write_text((opv2v.path / "641" / f"{OPV2V_FIRST_STEM:06d}.yaml").read_text())
    with pytest.raises(RawDataError, match=r"one constant spacing \(2\), but 70 is followed by 71"):
        load_opv2v_scenario(opv2v.path)


def test_opv2v_frame_missing_for_every_agent_is_an_error(opv2v: CooperativeFixture) -> None:
    for agent in ("641", "650", "-1"):
        (opv2v.path / agent / f"{OPV2V_FIRST_STEM + 20:06d}.yaml").unlink(missing_ok=True)
    with pytest.raises(RawDataError, match="but 86 is followed by 90"):
        load_opv2v_scenario(opv2v.path)


def test_opv2v_frame_missing_for_one_cav_makes_it_invalid_there(opv2v: CooperativeFixture) -> None:
    scenario = load_opv2v_scenario(opv2v.path)
    cav, frame = OPV2V_MISSING
    column = scenario.index_of(cav)
    assert scenario.valid[:, column].tolist() == [f != frame for f in range(OPV2V_FRAMES)]
    assert scenario.views is not None
    # The ego lists CAV 650 at that frame too, but the CAV is not valid there; the parked car only
    # CAV 650 sees is not valid either.
    assert not scenario.views.seen[frame, :, column].any() and scenario.views.seen[frame - 1, 0, column]
    assert not scenario.valid[frame, scenario.index_of(702)]


def test_opv2v_additional_files_and_point_clouds_are_skipped(opv2v: CooperativeFixture) -> None:
    assert list(opv2v.path.glob("*/*_additional.yaml")) and list(opv2v.path.glob("*/*.pcd"))
    assert load_opv2v_scenario(opv2v.path).n_frames == OPV2V_FRAMES  # the additional yaml is not even yaml


def test_agents_sort_by_id_with_roadside_units_last(tmp_path: Path) -> None:
    for name in ("10", "-2", "9", "-1", "100"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "000000.yaml").write_text("{}")
    assert [a.name for a in _agents(tmp_path, numeric=True)] == ["9", "10", "100", "-1", "-2"]
    (tmp_path / "tesla").mkdir()
    with pytest.raises(RawDataError, match="integer CAV ids, got 'tesla'"):
        _agents(tmp_path, numeric=True)


def test_opv2v_every_cav_and_the_roadside_unit_are_ivs_ego_first(opv2v: CooperativeFixture) -> None:
    scenario = load_opv2v_scenario(opv2v.path)
    assert scenario.iv_ids == (641, 650, RSU)
    assert scenario.views is not None and scenario.views.party_ids.tolist() == [641, 650, RSU]


def test_opv2v_roadside_unit_is_a_still_pole(opv2v: CooperativeFixture) -> None:
    scenario = load_opv2v_scenario(opv2v.path)
    pole = scenario.index_of(RSU)
    assert scenario.valid[:, pole].all() and scenario.object_class[pole] == ObjectClass.CAR
    np.testing.assert_allclose(scenario.size_m[pole], ROADSIDE_SIZE_M)
    np.testing.assert_allclose(scenario.position_m[:, pole], np.broadcast_to([20.0, 10.0, 3.0], (OPV2V_FRAMES, 3)), atol=1e-9)
    np.testing.assert_array_equal(scenario.velocity_mps[:, pole], 0.0)


def test_opv2v_without_roadside_unit(tmp_path: Path) -> None:
    truth = write_opv2v_fixture(tmp_path, roadside=False)
    scenario = load_opv2v_scenario(truth.path)
    assert scenario.iv_ids == (641, 650)
    _assert_recovers(scenario, truth)


def test_opv2v_cav_box_falls_back_to_a_typical_car(opv2v: CooperativeFixture) -> None:
    # Nobody lists the ego any more: a typical car standing on its true_ego_pos.
    _edit(opv2v.path / "650", "0*[0-9].yaml", lambda data: data["vehicles"].pop(641, None))
    scenario = load_opv2v_scenario(opv2v.path)
    ego = scenario.index_of(641)
    np.testing.assert_allclose(scenario.size_m[ego], TYPICAL_CAR_SIZE_M)
    t_s = np.arange(OPV2V_FRAMES) * 0.1
    expected = np.stack([8.0 * t_s, np.zeros_like(t_s), np.full_like(t_s, 0.5 * TYPICAL_CAR_SIZE_M[2])], axis=1)
    np.testing.assert_allclose(scenario.position_m[:, ego], expected, atol=1e-9)


def test_opv2v_speed_absent_gives_finite_differences(opv2v: CooperativeFixture) -> None:
    _edit(opv2v.path, "*/0*[0-9].yaml", lambda data: data["vehicles"].get(700, {}).pop("speed", None))
    _edit(opv2v.path, "641/0*[0-9].yaml", lambda data: data.pop("ego_speed"))
    scenario = load_opv2v_scenario(opv2v.path)
    _assert_recovers(scenario, opv2v)  # constant velocities: the differences are exact


def test_opv2v_speed_is_kmh_along_the_heading(opv2v: CooperativeFixture) -> None:
    _edit(opv2v.path, "*/0*[0-9].yaml", lambda data: data["vehicles"].get(702, {}).update(speed=36.0))
    scenario = load_opv2v_scenario(opv2v.path)
    parked = scenario.index_of(702)  # heading 0: 36 km/h = 10 m/s along +x
    velocity = scenario.velocity_mps[scenario.valid[:, parked], parked]
    np.testing.assert_allclose(velocity, np.broadcast_to([10.0, 0.0], velocity.shape))


def test_opv2v_reference_box_is_the_first_agents(opv2v: CooperativeFixture) -> None:
    # The roadside unit's listing of car 701 is 0.2 m off: the box stays CAV 650's (listed first).
    def shift(data: dict) -> None:
        if 701 in data["vehicles"]:
            data["vehicles"][701]["location"][0] += 0.2

    _edit(opv2v.path / "-1", "0*[0-9].yaml", shift)
    scenario = load_opv2v_scenario(opv2v.path)
    car, frames = scenario.index_of(701), np.arange(OPV2V_FRAMES) != OPV2V_MISSING[1]
    truth = opv2v.position_m[:, list(opv2v.object_ids).index(701)]
    np.testing.assert_allclose(scenario.position_m[frames, car], truth[frames], atol=1e-9)
    # Where CAV 650 has no yaml, the roadside unit is the first to list it.
    np.testing.assert_allclose(scenario.position_m[~frames, car], truth[~frames] + [0.2, 0.0, 0.0], atol=1e-9)


def test_opv2v_disagreeing_ground_truth_is_an_error(opv2v: CooperativeFixture) -> None:
    def shift(data: dict) -> None:
        if 701 in data["vehicles"]:
            data["vehicles"][701]["location"][1] += 3.0

    _edit(opv2v.path / "-1", f"{OPV2V_FIRST_STEM:06d}.yaml", shift)
    with pytest.raises(RawDataError, match=r"-1/000068.yaml: vehicles 701 lies 3.00 m from its box in .*650/000068.yaml"):
        load_opv2v_scenario(opv2v.path)


def test_opv2v_views_are_the_vehicles_each_agent_listed(opv2v: CooperativeFixture) -> None:
    scenario = load_opv2v_scenario(opv2v.path)
    views = scenario.views
    assert views is not None and views.source == OPV2V_VIEW_SOURCE and views.position_m is None and views.yaw_rad is None
    cols = _columns(scenario, opv2v)
    np.testing.assert_array_equal(views.seen[:, :, cols], opv2v.seen)
    parked = scenario.index_of(702)  # occluded for the ego, seen by CAV 650: fusion matters
    assert not views.seen[:, 0, parked].any() and views.seen[0, 1, parked]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda data: data["vehicles"][700].pop("extent"), "vehicles 700 lacks field extent"),
        (lambda data: data["vehicles"][700].update(extent=[1.0, 0.0, 0.5]), "vehicles 700 extent must be positive"),
        (lambda data: data["vehicles"][700].update(angle=[0.0, "north", 0.0]), "field angle must be a finite number, got 'north'"),
        (lambda data: data.update(true_ego_pos=[1.0, 2.0]), "field true_ego_pos must be a list of 6 numbers"),
        (lambda data: data.pop("lidar_pose"), "field lidar_pose must be a list of 6 numbers, got None"),
        (lambda data: data.update(vehicles=[1, 2]), "field vehicles must map object ids to boxes"),
        (lambda data: data.update(ego_speed="fast"), "field ego_speed must be a finite number"),
    ],
    ids=["no-extent", "zero-extent", "text-angle", "short-pose", "no-lidar-pose", "vehicles-list", "text-speed"],
)
def test_opv2v_bad_fields_name_the_file_and_field(opv2v: CooperativeFixture, change: Callable[[dict], None], message: str) -> None:
    _edit(opv2v.path / "641", f"{OPV2V_FIRST_STEM:06d}.yaml", change)
    with pytest.raises(RawDataError, match=f"641/{OPV2V_FIRST_STEM:06d}.yaml: {message}"):
        load_opv2v_scenario(opv2v.path)


def test_opv2v_bad_files_and_folders(tmp_path: Path, opv2v: CooperativeFixture) -> None:
    with pytest.raises(FileNotFoundError, match="OPV2V scenario directory .*nowhere"):
        load_opv2v_scenario(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RawDataError, match="holds no agent folders"):
        load_opv2v_scenario(tmp_path / "empty")
    (opv2v.path / "700").mkdir()
    with pytest.raises(RawDataError, match="700: agent folder holds no frame files"):
        load_opv2v_scenario(opv2v.path)
    (opv2v.path / "700").rmdir()
    (opv2v.path / "641" / f"{OPV2V_FIRST_STEM:06d}.yaml").write_text("vehicles: [unclosed\n")
    with pytest.raises(RawDataError, match="000068.yaml is not a readable yaml file"):
        load_opv2v_scenario(opv2v.path)
    (opv2v.path / "641" / f"{OPV2V_FIRST_STEM:06d}.yaml").write_text("- a list\n")
    with pytest.raises(RawDataError, match="000068.yaml: expected a mapping"):
        load_opv2v_scenario(opv2v.path)
    (opv2v.path / "641" / "frame.yaml").write_text("{}")
    with pytest.raises(RawDataError, match="frame file names must be <frame number>.yaml"):
        load_opv2v_scenario(opv2v.path)


def test_progress_is_reported_in_order(opv2v: CooperativeFixture) -> None:
    seen: list[float] = []
    load_opv2v_scenario(opv2v.path, progress=lambda stage, fraction: seen.append(fraction))
    assert len(seen) > 2 and seen == sorted(seen) and seen[-1] < 1.0


# --- V2V4Real ----------------------------------------------------------------------------------------


def test_v2v4real_recovers_the_truth_from_each_cavs_lidar_frame(v2v4real: CooperativeFixture) -> None:
    # Labels moved out of each CAV's LiDAR frame (6-vector and 4x4 poses), reference = the ego's
    # label, classes from obj_type, finite-difference velocities (no speed in the labels).
    scenario = load_v2v4real_scenario(v2v4real.path)
    assert scenario.name == f"v2v4real:{V2V4REAL_SCENARIO}" and scenario.iv_ids == (TESLA, ASTUFF)
    _assert_recovers(scenario, v2v4real)
    np.testing.assert_allclose(np.diff(scenario.timestamps_ns), 100_000_000)


def test_v2v4real_accepts_4x4_and_6_vector_poses(v2v4real: CooperativeFixture) -> None:
    frame = V2V4REAL_MATRIX_FRAMES[0]
    raw = yaml.safe_load((v2v4real.path / "0" / f"{frame:06d}.yaml").read_text())
    other = yaml.safe_load((v2v4real.path / "0" / f"{frame + 1:06d}.yaml").read_text())
    assert np.shape(raw["lidar_pose"]) == (4, 4) and np.shape(other["lidar_pose"]) == (6,)

    # Every frame at once: the same truth as the mixed recording.
    def to_6(data: dict) -> None:
        pose = np.array(data["lidar_pose"])
        if pose.shape == (4, 4):
            data["lidar_pose"] = [*pose[:3, 3].tolist(), 0.0, math.degrees(math.atan2(pose[1, 0], pose[0, 0])), 0.0]

    _edit(v2v4real.path, "*/0*.yaml", to_6)
    _assert_recovers(load_v2v4real_scenario(v2v4real.path), v2v4real)


def test_v2v4real_non_rigid_matrix_is_an_error(v2v4real: CooperativeFixture) -> None:
    _edit(v2v4real.path / "1", "000005.yaml", lambda data: data["lidar_pose"][0].__setitem__(0, 2.0))
    with pytest.raises(RawDataError, match="1/000005.yaml: field lidar_pose is not a rigid 4x4 transform"):
        load_v2v4real_scenario(v2v4real.path)


def test_v2v4real_identity_is_ass_id_else_id_plus_100_times_cav_index(v2v4real: CooperativeFixture) -> None:
    scenario = load_v2v4real_scenario(v2v4real.path)
    # 7 and 9: ass_id shared by both CAVs; 4: the ego's id 4 unlinked; 102: CAV 1's id 2 unlinked.
    assert sorted(scenario.object_ids.tolist()) == [4, 7, 9, 102, TESLA, ASTUFF]


def test_v2v4real_obj_type_maps_onto_classes(v2v4real: CooperativeFixture) -> None:
    scenario = load_v2v4real_scenario(v2v4real.path)
    classes = {int(i): ObjectClass(int(c)) for i, c in zip(scenario.object_ids, scenario.object_class, strict=True)}
    assert classes[7] == ObjectClass.CAR  # no obj_type: Car
    assert classes[9] == ObjectClass.TRUCK and classes[102] == ObjectClass.PEDESTRIAN
    assert V2V4REAL_CLASSES["bicyclerider"] == ObjectClass.CYCLIST and V2V4REAL_CLASSES["van"] == ObjectClass.VAN


def test_v2v4real_unknown_obj_type_lists_the_known_names(v2v4real: CooperativeFixture) -> None:
    _edit(v2v4real.path / "1", "000003.yaml", lambda data: data["vehicles"][2].update(obj_type="Spaceship"))
    with pytest.raises(RawDataError, match=r"1/000003.yaml: vehicles 2 obj_type 'Spaceship' is unknown; known: .*bus.*pedestrian"):
        load_v2v4real_scenario(v2v4real.path)


def test_v2v4real_labels_of_the_other_cav_are_that_cav(v2v4real: CooperativeFixture) -> None:
    scenario = load_v2v4real_scenario(v2v4real.path)
    assert scenario.views is not None
    tesla, astuff = scenario.index_of(TESLA), scenario.index_of(ASTUFF)
    assert scenario.views.seen[:, 0, astuff].all() and scenario.views.seen[:, 1, tesla].all()
    # Its box: the labels' size, centred where the labels put it below the LiDAR.
    np.testing.assert_allclose(scenario.size_m[astuff], (4.9, 2.0, 1.6))
    assert CAV_LABEL_OFFSET_M[2] < 0.0


def test_v2v4real_cav_without_labels_of_it_is_a_typical_car(v2v4real: CooperativeFixture) -> None:
    _edit(v2v4real.path / "0", "0*.yaml", lambda data: data["vehicles"].pop(1))
    scenario = load_v2v4real_scenario(v2v4real.path)
    astuff = scenario.index_of(ASTUFF)
    np.testing.assert_allclose(scenario.size_m[astuff], TYPICAL_CAR_SIZE_M)
    np.testing.assert_allclose(scenario.position_m[:, astuff, 2], 0.7)  # 1.2 m below the 1.9 m LiDAR


def test_v2v4real_views_keep_each_cavs_own_labels(v2v4real: CooperativeFixture) -> None:
    scenario = load_v2v4real_scenario(v2v4real.path)
    views = scenario.views
    assert views is not None and views.source == V2V4REAL_VIEW_SOURCE
    assert views.position_m is not None and views.yaw_rad is not None
    cols = _columns(scenario, v2v4real)
    np.testing.assert_array_equal(views.seen[:, :, cols], v2v4real.seen)
    assert v2v4real.view_position_m is not None
    np.testing.assert_allclose(views.position_m[:, :, cols], v2v4real.view_position_m, atol=1e-6)  # NaN where unseen
    car = scenario.index_of(7)  # both label it, CAV 1 0.3 m further ahead: real disagreement
    gap = np.linalg.norm(views.position_m[:, 1, car, :2] - views.position_m[:, 0, car, :2], axis=1)
    np.testing.assert_allclose(gap, V2V4REAL_DISAGREEMENT_M, atol=1e-6)
    np.testing.assert_allclose(scenario.position_m[:, car], views.position_m[:, 0, car], atol=1e-9)  # the ego's label
    walker = scenario.index_of(102)  # occluded for the ego
    assert not views.seen[:, 0, walker].any() and views.seen[:, 1, walker].all()


def test_v2v4real_bad_label_names_the_file(v2v4real: CooperativeFixture) -> None:
    _edit(v2v4real.path / "0", "000002.yaml", lambda data: data["vehicles"][3].update(ass_id="x"))
    with pytest.raises(RawDataError, match="0/000002.yaml: field vehicles 3 ass_id must be a finite number"):
        load_v2v4real_scenario(v2v4real.path)


def test_v2v4real_two_labels_of_one_object_in_one_file_is_an_error(v2v4real: CooperativeFixture) -> None:
    _edit(v2v4real.path / "0", "000002.yaml", lambda data: data["vehicles"][4].update(ass_id=7))
    with pytest.raises(RawDataError, match=r"0/000002.yaml: two boxes of one object \(id 7\)"):
        load_v2v4real_scenario(v2v4real.path)


# --- both: the launcher and the archive ---------------------------------------------------------------


@pytest.mark.parametrize("writer", [write_opv2v_fixture, write_v2v4real_fixture], ids=["opv2v", "v2v4real"])
def test_convert_round_trip(tmp_path: Path, writer: Callable[[Path], CooperativeFixture]) -> None:
    truth = writer(tmp_path / "raw")
    loaded = resolve_scenario(truth.spec, seed=0)
    convert_scenario(truth.spec, tmp_path / "scene.npz")
    back = Scenario.load(tmp_path / "scene.npz")
    assert back.name == loaded.name and back.iv_ids == loaded.iv_ids
    for field in ("timestamps_ns", "object_ids", "object_class", "size_m", "position_m", "yaw_rad", "velocity_mps", "valid"):
        np.testing.assert_array_equal(getattr(back, field), getattr(loaded, field))
    assert back.views is not None and loaded.views is not None and back.views.source == loaded.views.source
    np.testing.assert_array_equal(back.views.party_ids, loaded.views.party_ids)
    np.testing.assert_array_equal(back.views.seen, loaded.views.seen)
    for field in ("position_m", "yaw_rad"):
        mine, theirs = getattr(back.views, field), getattr(loaded.views, field)
        assert (mine is None) == (theirs is None)
        if mine is not None:
            np.testing.assert_array_equal(mine, theirs)
