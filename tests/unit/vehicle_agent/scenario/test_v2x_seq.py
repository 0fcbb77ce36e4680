"""V2X-Seq-TFD adapter, on a tiny cooperative scene written here in the real csv layout (raw_v2x_seq.py)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from launcher.scenarios import convert_scenario, resolve_scenario
from tests.unit.vehicle_agent.scenario import raw_v2x_seq
from tests.unit.vehicle_agent.scenario.raw_v2x_seq import (
    UNMATCHED_FRAMES,
    V2X_EGO,
    V2X_INFRA_FRAMES,
    V2X_N_FRAMES,
    V2X_TRACKS,
    V2X_UNLINKED_VEHICLE_ID,
    V2X_UNLINKED_XY_M,
    V2XSeqFixture,
    coop_frames,
    infra_box,
    reference_box,
    v2x_frame_ns,
    write_v2x_seq_fixture,
)
from vehicle_agent.scenario.conversion import RawDataError
from vehicle_agent.scenario.model import ObjectClass, Scenario
from vehicle_agent.scenario.urban import CLASS_SPECS
from vehicle_agent.scenario.v2x_seq import INFRASTRUCTURE_SIZE_M, VIEWS_SOURCE, load_v2x_seq_scenario

TRACK = {track.coop_id: track for track in V2X_TRACKS}
VEHICLE, INFRA = 0, 1  # party indices in views


@pytest.fixture
def fixture(tmp_path: Path) -> V2XSeqFixture:
    return write_v2x_seq_fixture(tmp_path)


@pytest.fixture
def scenario(fixture: V2XSeqFixture) -> Scenario:
    return load_v2x_seq_scenario(fixture.root, fixture.scene)


def _column(scenario: Scenario, coop_id: int) -> int:
    return scenario.index_of(coop_id)


def _angle_error(a: np.ndarray, b: float | np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (np.asarray(a) - b))))


def _edit(path: Path, change: Callable[[list[dict[str, str]]], list[dict[str, str]]]) -> None:
    """Rewrite a csv through `change` on its rows (dicts keyed by the header's columns)."""
    header, *lines = path.read_text().splitlines()
    names = header.split(",")
    rows = change([dict(zip(names, line.split(","), strict=True)) for line in lines])
    columns = list(rows[0]) if rows else names
    path.write_text(",".join(columns) + "\n" + "".join(",".join(row[c] for c in columns) + "\n" for row in rows))


def _frame_of(row: dict[str, str]) -> int:
    return round((round(float(row["timestamp"]) * 1000) - raw_v2x_seq.V2X_T0_MS) / 100)


# --- the reference tracks --------------------------------------------------------------------


def test_reference_tracks_are_the_cooperative_files(scenario: Scenario) -> None:
    assert scenario.name == "v2x-seq:10000" and scenario.n_frames == V2X_N_FRAMES
    np.testing.assert_array_equal(scenario.timestamps_ns, v2x_frame_ns(np.arange(V2X_N_FRAMES)))
    for track in V2X_TRACKS:
        if track.sub_type == "TRAFFICCONE":
            continue
        column = _column(scenario, track.coop_id)
        frames = np.array(coop_frames(track))
        assert np.flatnonzero(scenario.valid[:, column]).tolist() == frames.tolist()
        boxes = [reference_box(track, int(f)) for f in frames]
        np.testing.assert_allclose(scenario.xy[frames, column], [xy for xy, _ in boxes], atol=1e-6)
        assert np.all(_angle_error(scenario.yaw_rad[frames, column], np.array([yaw for _, yaw in boxes])) < 1e-9)
        if track is not V2X_EGO:
            np.testing.assert_allclose(scenario.size_m[column], track.size_m)
        # z is the ground height (0.0): the box centre is half the height above it.
        np.testing.assert_allclose(scenario.position_m[frames, column, 2], 0.5 * scenario.size_m[column, 2])


def test_labels_map_onto_classes_and_the_cone_is_dropped(scenario: Scenario) -> None:
    infrastructure_id = max(track.coop_id for track in V2X_TRACKS) + 1
    assert sorted(scenario.object_ids.tolist()) == [0, 922, 1166, 3001, infrastructure_id]
    assert scenario.object_class[_column(scenario, 922)] == ObjectClass.CAR
    assert scenario.object_class[_column(scenario, 3001)] == ObjectClass.PEDESTRIAN
    assert scenario.object_class[_column(scenario, 0)] == ObjectClass.CAR  # type VEHICLE, empty sub_type


def test_ego_without_sizes_gets_the_class_typical_car_box(scenario: Scenario) -> None:
    # The ego's cooperative rows have empty length/width/height (as in the real files).
    np.testing.assert_allclose(scenario.size_m[_column(scenario, V2X_EGO.coop_id)], CLASS_SPECS[ObjectClass.CAR].size_m)


def test_velocities_are_recorded_or_finite_differences(scenario: Scenario) -> None:
    for coop_id in (0, 922, 1166, 3001):  # 1166 has empty v_x/v_y: central differences recover it
        column = _column(scenario, coop_id)
        frames = scenario.valid[:, column]
        np.testing.assert_allclose(
            scenario.velocity_mps[frames, column], np.broadcast_to(TRACK[coop_id].velocity_mps, (frames.sum(), 2)), atol=1e-6
        )


def test_timestamps_are_rounded_to_the_millisecond(fixture: V2XSeqFixture) -> None:
    # Float seconds written with binary noise (as float32/64 round trips give) still land on the 10 Hz grid.
    def noisy(rows: list[dict[str, str]]) -> list[dict[str, str]]:
        return [row | {"timestamp": repr(float(row["timestamp"]) + 2.4e-7)} for row in rows]

    _edit(fixture.cooperative_csv, noisy)
    scenario = load_v2x_seq_scenario(fixture.root, fixture.scene)
    np.testing.assert_array_equal(scenario.timestamps_ns, v2x_frame_ns(np.arange(V2X_N_FRAMES)))
    assert scenario.views is not None and scenario.views.seen[:, INFRA].any()


# --- the two parties and their views ---------------------------------------------------------


def test_the_ego_and_the_infrastructure_are_the_ivs(scenario: Scenario, fixture: V2XSeqFixture) -> None:
    infrastructure_id = scenario.iv_ids[1]
    assert scenario.iv_ids == (V2X_EGO.coop_id, infrastructure_id)
    assert scenario.views is not None and scenario.views.party_ids.tolist() == list(scenario.iv_ids)
    assert scenario.views.source == VIEWS_SOURCE
    pole = _column(scenario, infrastructure_id)
    assert scenario.valid[:, pole].all() and scenario.object_class[pole] == ObjectClass.CAR
    np.testing.assert_allclose(scenario.size_m[pole], INFRASTRUCTURE_SIZE_M)
    # The pole stands still at the centroid of the infrastructure's track positions, on the ground.
    np.testing.assert_allclose(scenario.xy[:, pole], np.broadcast_to(fixture.infra_centroid_m, (V2X_N_FRAMES, 2)), atol=1e-6)
    np.testing.assert_allclose(scenario.position_m[:, pole, 2], 0.5 * INFRASTRUCTURE_SIZE_M[2])
    assert np.all(scenario.velocity_mps[:, pole] == 0.0) and np.all(scenario.yaw_rad[:, pole] == 0.0)


def test_each_side_sees_its_own_tracks_aligned_on_timestamps(scenario: Scenario) -> None:
    views = scenario.views
    assert views is not None
    seen_frames = {
        (party, coop_id): np.flatnonzero(views.seen[:, party, _column(scenario, coop_id)]).tolist()
        for party in (VEHICLE, INFRA)
        for coop_id in (0, 922, 1166, 3001)
    }
    everything, infra_span = list(range(V2X_N_FRAMES)), list(range(V2X_INFRA_FRAMES.start, V2X_N_FRAMES))
    # The vehicle file starts 2 frames early and the infrastructure one 3 late and ends 2 late, both skewed by
    # a few ms and shuffled: rows outside the cooperative timeline are dropped, the others land on their frame.
    assert seen_frames == {
        (VEHICLE, 0): [],  # a party never sees itself
        (VEHICLE, 922): everything,
        (VEHICLE, 1166): everything,
        (VEHICLE, 3001): [],  # occluded for the vehicle
        (INFRA, 0): infra_span,  # the infrastructure tracks the ego
        (INFRA, 922): infra_span,  # also at UNMATCHED_FRAMES, where the cooperative row names no road_side_id
        (INFRA, 1166): [],
        (INFRA, 3001): infra_span,
    }
    assert all(f in seen_frames[INFRA, 922] for f in UNMATCHED_FRAMES)
    assert views.seen.sum() == sum(len(frames) for frames in seen_frames.values())  # nothing else (unlinked track, cone)


def test_views_hold_each_sides_own_boxes(scenario: Scenario) -> None:
    views = scenario.views
    assert views is not None and views.position_m is not None and views.yaw_rad is not None
    for party, coop_id in ((VEHICLE, 922), (VEHICLE, 1166), (INFRA, 0), (INFRA, 922), (INFRA, 3001)):
        track, column = TRACK[coop_id], _column(scenario, coop_id)
        for frame in np.flatnonzero(views.seen[:, party, column]).tolist():
            xy, yaw = (track.xy_m(frame), track.yaw_rad) if party == VEHICLE else infra_box(track, frame)
            np.testing.assert_allclose(views.position_m[frame, party, column, :2], xy, atol=1e-6)
            np.testing.assert_allclose(views.position_m[frame, party, column, 2], 0.5 * scenario.size_m[column, 2])
            assert _angle_error(views.yaw_rad[frame, party, column], yaw) < 1e-9
    assert np.isnan(views.position_m[~views.seen]).all() and np.isnan(views.yaw_rad[~views.seen]).all()


def test_a_side_row_half_a_period_away_is_dropped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(raw_v2x_seq, "V2X_INFRA_SKEW_MS", 50)  # exactly between two frames: not "within half"
    fixture = write_v2x_seq_fixture(tmp_path)
    scenario = load_v2x_seq_scenario(fixture.root, fixture.scene)
    assert scenario.views is not None and not scenario.views.seen[:, INFRA].any() and scenario.views.seen[:, VEHICLE].any()


def test_two_side_tracks_of_one_object_keep_the_one_the_cooperative_row_names(fixture: V2XSeqFixture) -> None:
    # The vehicle's tracker splits 922: a second id 100099 from frame 20 on, 1 m further east, which the
    # cooperative rows name there; 100012 goes on too. Per cell the named id wins.
    later = range(20, V2X_N_FRAMES)

    def rename(rows: list[dict[str, str]]) -> list[dict[str, str]]:
        return [row | {"car_side_id": "100099"} if row["id"] == "922" and _frame_of(row) in later else row for row in rows]

    def split(rows: list[dict[str, str]]) -> list[dict[str, str]]:
        copies = [
            row | {"id": "100099", "x": repr(float(row["x"]) + 1.0)} for row in rows if row["id"] == "100012" and _frame_of(row) in later
        ]
        return rows + copies

    _edit(fixture.cooperative_csv, rename)
    _edit(fixture.vehicle_csv, split)
    scenario = load_v2x_seq_scenario(fixture.root, fixture.scene)
    assert scenario.views is not None and scenario.views.position_m is not None
    column = _column(scenario, 922)
    truth_x = np.array([TRACK[922].xy_m(f)[0] for f in range(V2X_N_FRAMES)])
    shift = np.where(np.arange(V2X_N_FRAMES) >= later.start, 1.0, 0.0)
    np.testing.assert_allclose(scenario.views.position_m[:, VEHICLE, column, 0], truth_x + shift, atol=1e-6)


# --- scene selection, the launcher and convert ------------------------------------------------


def test_scene_option_is_needed_only_with_several_scenes(tmp_path: Path) -> None:
    fixture = write_v2x_seq_fixture(tmp_path)
    assert load_v2x_seq_scenario(fixture.root).name == "v2x-seq:10000"  # one scene: no option needed
    assert load_v2x_seq_scenario(tmp_path, "10000").name == "v2x-seq:10000"  # the folder holding the dataset folder
    write_v2x_seq_fixture(tmp_path, scene="10002", split="val")
    with pytest.raises(RawDataError, match=r"2 scenes; choose one with \?scene=<id> \(available: 10000, 10002\)"):
        load_v2x_seq_scenario(fixture.root)
    with pytest.raises(RawDataError, match=r"no scene '999'.*available: 10000, 10002"):
        load_v2x_seq_scenario(fixture.root, "999")
    assert load_v2x_seq_scenario(fixture.root, "10002").name == "v2x-seq:10002"
    # One id in two splits: ambiguous unless the split is named.
    write_v2x_seq_fixture(tmp_path, scene="10000", split="val")
    with pytest.raises(RawDataError, match=r"scene '10000' is in several splits \(train, val\); name one, e.g. \?scene=train/10000"):
        load_v2x_seq_scenario(fixture.root, "10000")
    assert load_v2x_seq_scenario(fixture.root, "val/10000").name == "v2x-seq:10000"
    with pytest.raises(RawDataError, match=r"no scene '10002' in cooperative-trajectories/train/data"):
        load_v2x_seq_scenario(fixture.root, "train/10002")


def test_spec_resolves_and_converts_round_trip(fixture: V2XSeqFixture, tmp_path: Path) -> None:
    loaded = resolve_scenario(fixture.spec, seed=0)
    converted = convert_scenario(fixture.spec, tmp_path / "out" / "v2x.npz")
    again = Scenario.load(tmp_path / "out" / "v2x.npz")
    for scene in (converted, again):
        assert scene.name == loaded.name and scene.iv_ids == loaded.iv_ids
        for field in ("timestamps_ns", "object_ids", "object_class", "size_m", "position_m", "yaw_rad", "velocity_mps", "valid"):
            np.testing.assert_array_equal(getattr(scene, field), getattr(loaded, field), err_msg=field)
        assert scene.views is not None and loaded.views is not None and scene.views.source == loaded.views.source
        for field in ("party_ids", "seen", "position_m", "yaw_rad"):
            np.testing.assert_array_equal(getattr(scene.views, field), getattr(loaded.views, field), err_msg=f"views.{field}")


def test_progress_is_reported_in_order(fixture: V2XSeqFixture) -> None:
    seen: list[float] = []
    load_v2x_seq_scenario(fixture.root, fixture.scene, progress=lambda stage, fraction: seen.append(fraction))
    assert seen and seen == sorted(seen) and 0.0 <= seen[0] and seen[-1] < 1.0


# --- bad input -----------------------------------------------------------------------------------


def test_missing_folder_and_files_are_named(tmp_path: Path, fixture: V2XSeqFixture) -> None:
    with pytest.raises(FileNotFoundError, match="V2X-Seq folder .*nowhere"):
        load_v2x_seq_scenario(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="cooperative-trajectories folder"):
        load_v2x_seq_scenario(fixture.root / "vehicle-trajectories")
    fixture.infrastructure_csv.unlink()
    with pytest.raises(FileNotFoundError, match="infrastructure-trajectories file .*10000.csv"):
        load_v2x_seq_scenario(fixture.root, fixture.scene)


@pytest.mark.parametrize(
    ("file", "column"),
    [("cooperative", "road_side_id"), ("cooperative", "theta"), ("vehicle", "x"), ("infrastructure", "timestamp")],
)
def test_missing_column_is_named(fixture: V2XSeqFixture, file: str, column: str) -> None:
    path = getattr(fixture, f"{file}_csv" if file != "infrastructure" else "infrastructure_csv")
    _edit(path, lambda rows: [{k: v for k, v in row.items() if k != column} for row in rows])
    with pytest.raises(RawDataError, match=rf"{path.parent.parent.parent.name}.*lacks column\(s\) {column}"):
        load_v2x_seq_scenario(fixture.root, fixture.scene)


@pytest.mark.parametrize("file", ["cooperative", "vehicle", "infrastructure"])
def test_duplicate_row_names_file_and_row(fixture: V2XSeqFixture, file: str) -> None:
    path = getattr(fixture, f"{file}_csv")
    _edit(path, lambda rows: [*rows, rows[3]])
    with pytest.raises(RawDataError, match=rf"{file}-trajectories.*10000.csv: id \d+ has two rows at timestamp [\d.]+ s \(row \d+\)"):
        load_v2x_seq_scenario(fixture.root, fixture.scene)


def _set(column: str, value: str, where: Callable[[dict[str, str]], bool] = lambda row: row["id"] == "922") -> Callable:
    return lambda rows: [row | {column: value} if where(row) else row for row in rows]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (_set("sub_type", "HOVERCRAFT"), r"sub_type/type hold unknown V2X-Seq labels \['HOVERCRAFT'\]; known: BARROWLIST, BICYCLE"),
        (_set("id", "-5"), r"column id must be >= 0"),
        (_set("from_side", "3"), r"column from_side must be 1 \(vehicle\) or 2 \(infrastructure\), found 3"),
        (_set("tag", "AV"), r"column tag marks 2 ids \[0, 922\] as AV"),
        (_set("tag", "OTHERS", lambda row: row["tag"] == "AV"), r"column tag marks 0 ids"),
        (_set("x", "abc"), r"is not a readable V2X-Seq csv"),
        (_set("theta", ""), r"column theta has \d+ missing \(null\) value"),
        (_set("length", "-1.0"), r"column length/width/height has \d+ value\(s\) that are not positive"),
        (lambda rows: [row for row in rows if _frame_of(row) == 0], r"two or more timestamps, found 1"),
        (lambda rows: [], r"has no rows"),
    ],
    ids=[
        "unknown-label",
        "negative-id",
        "from-side",
        "two-egos",
        "no-ego",
        "not-a-number",
        "null-theta",
        "negative-size",
        "one-frame",
        "empty",
    ],
)
def test_bad_cooperative_values_are_named(fixture: V2XSeqFixture, change: Callable, message: str) -> None:
    _edit(fixture.cooperative_csv, change)
    with pytest.raises(RawDataError, match=rf"cooperative-trajectories/train/data/10000.csv.*{message}"):
        load_v2x_seq_scenario(fixture.root, fixture.scene)


def test_a_side_track_the_cooperative_file_never_names_is_no_object(scenario: Scenario) -> None:
    assert V2X_UNLINKED_VEHICLE_ID not in scenario.object_ids.tolist()
    assert scenario.views is not None and scenario.views.position_m is not None
    assert not np.any(np.linalg.norm(scenario.views.position_m[..., :2] - np.array(V2X_UNLINKED_XY_M), axis=-1) < 1.0)
