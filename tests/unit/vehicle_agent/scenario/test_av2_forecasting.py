"""Argoverse 2 motion-forecasting adapter, on a tiny scenario written here in the real Parquet format and on the real excerpt."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from launcher.scenarios import resolve_scenario
from tests.unit.vehicle_agent.scenario.raw_fixtures import REAL_DATASETS, real
from vehicle_agent.scenario.av2_forecasting import (
    CLASS_SIZE_M,
    RECORDING_VEHICLE_ID,
    RECORDING_VEHICLE_SIZE_M,
    load_av2_forecasting_scenario,
)
from vehicle_agent.scenario.conversion import RawDataError
from vehicle_agent.scenario.model import ObjectClass, Scenario
from vehicle_agent.scenario.virtual_ivs import IvSelection

REAL_SCENARIO_DIR = REAL_DATASETS / "av2" / "forecasting_scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151"
N_STEPS = 20
START_NS = 315_986_559_459_579_000
PERIOD_NS = 100_000_000
# City-frame truth: track id -> (object type, xy at timestep 0, velocity, first timestep, last timestep)
TRACKS: dict[str, tuple[str, tuple[float, float], tuple[float, float], int, int]] = {
    "AV": ("vehicle", (0.0, 0.0), (8.0, 0.0), 0, N_STEPS - 1),
    "200": ("vehicle", (10.0, 3.5), (7.0, 0.0), 0, N_STEPS - 1),  # drives beside the AV: an IV
    "100": ("pedestrian", (5.0, -6.0), (0.0, 1.2), 4, 15),  # appears later, lower id
    "300": ("bus", (-30.0, 0.0), (6.0, 0.0), 2, N_STEPS - 1),
    "400": ("static", (3.0, 3.0), (0.0, 0.0), 0, N_STEPS - 1),  # dropped
    "500": ("motorcyclist", (0.0, 8.0), (0.0, -9.0), 0, 9),
}


def _table() -> dict[str, list]:
    columns: dict[str, list] = {
        name: []
        for name in (
            "observed",
            "track_id",
            "object_type",
            "object_category",
            "timestep",
            "position_x",
            "position_y",
            "heading",
            "velocity_x",
            "velocity_y",
            "scenario_id",
            "start_timestamp",
            "end_timestamp",
            "num_timestamps",
            "focal_track_id",
            "city",
        )
    }
    for track, (object_type, xy0, velocity, first, last) in TRACKS.items():
        for step in range(first, last + 1):
            t_s = step * PERIOD_NS / 1e9
            columns["observed"].append(step < 10)
            columns["track_id"].append(track)
            columns["object_type"].append(object_type)
            columns["object_category"].append(3 if track == "200" else 1)
            columns["timestep"].append(step)
            columns["position_x"].append(xy0[0] + velocity[0] * t_s)
            columns["position_y"].append(xy0[1] + velocity[1] * t_s)
            columns["heading"].append(float(np.arctan2(velocity[1], velocity[0])))
            columns["velocity_x"].append(velocity[0])
            columns["velocity_y"].append(velocity[1])
            columns["scenario_id"].append("tiny")
            columns["start_timestamp"].append(float(START_NS))  # AV2 stores them as doubles
            columns["end_timestamp"].append(float(START_NS + (N_STEPS - 1) * PERIOD_NS))
            columns["num_timestamps"].append(N_STEPS)
            columns["focal_track_id"].append("200")
            columns["city"].append("austin")
    return columns


def _write(path: Path, columns: dict[str, list]) -> Path:
    import pyarrow as pa
    from pyarrow import parquet

    path.parent.mkdir(parents=True, exist_ok=True)
    parquet.write_table(pa.table({name: pa.array(values) for name, values in columns.items()}), path)
    return path


@pytest.fixture
def scenario_path(tmp_path: Path) -> Path:
    return _write(tmp_path / "tiny" / "scenario_tiny.parquet", _table())


def _column(scenario: Scenario, first: int, xy: tuple[float, float]) -> int:
    hits = np.flatnonzero(scenario.valid[first] & (np.linalg.norm(scenario.xy[first] - np.array(xy), axis=1) < 1e-9))
    assert hits.size == 1
    return int(hits[0])


def test_tracks_are_read_as_recorded(scenario_path: Path) -> None:
    scenario = load_av2_forecasting_scenario(scenario_path)
    assert scenario.name == "av2-forecasting:scenario_tiny" and scenario.n_frames == N_STEPS
    np.testing.assert_array_equal(scenario.timestamps_ns, START_NS + np.arange(N_STEPS) * PERIOD_NS)
    assert scenario.n_objects == len(TRACKS) - 1  # the static object is dropped
    for object_type, xy0, velocity, first, last in TRACKS.values():
        if object_type == "static":
            continue
        t_s = np.arange(N_STEPS) * PERIOD_NS / 1e9
        column = _column(scenario, first, (xy0[0] + velocity[0] * t_s[first], xy0[1] + velocity[1] * t_s[first]))
        steps = np.arange(first, last + 1)
        assert scenario.valid[:, column].tolist() == [first <= s <= last for s in range(N_STEPS)]
        np.testing.assert_allclose(scenario.xy[steps, column], np.array(xy0) + np.outer(t_s[steps], velocity), atol=1e-9)
        np.testing.assert_allclose(scenario.velocity_mps[steps, column], np.broadcast_to(velocity, (steps.size, 2)))
        np.testing.assert_allclose(scenario.yaw_rad[steps, column], np.arctan2(velocity[1], velocity[0]))
        assert np.all(scenario.position_m[steps, column, 2] > 0.0)  # boxes stand on the ground


def test_classes_sizes_and_object_order(scenario_path: Path) -> None:
    scenario = load_av2_forecasting_scenario(scenario_path)
    # The AV is object 0; then first appearance (timestep), then track id.
    assert scenario.object_ids.tolist() == list(range(5))
    assert scenario.object_class.tolist() == [
        ObjectClass.CAR,
        ObjectClass.CAR,
        ObjectClass.CYCLIST,
        ObjectClass.BUS,
        ObjectClass.PEDESTRIAN,
    ]
    np.testing.assert_allclose(scenario.size_m[RECORDING_VEHICLE_ID], RECORDING_VEHICLE_SIZE_M)
    np.testing.assert_allclose(scenario.size_m[3], CLASS_SIZE_M[ObjectClass.BUS])
    np.testing.assert_allclose(scenario.size_m[4], CLASS_SIZE_M[ObjectClass.PEDESTRIAN])


def test_virtual_ivs_are_the_av_and_vehicles_near_it(scenario_path: Path) -> None:
    scenario = load_av2_forecasting_scenario(scenario_path)
    assert scenario.iv_ids[0] == RECORDING_VEHICLE_ID and 1 in scenario.iv_ids
    assert ObjectClass.PEDESTRIAN not in scenario.object_class[list(scenario.iv_ids)]
    assert load_av2_forecasting_scenario(scenario_path, IvSelection(n_ivs=1)).iv_ids == (RECORDING_VEHICLE_ID,)


def test_spec_resolves_a_file_or_its_directory(scenario_path: Path) -> None:
    by_file = resolve_scenario(f"av2-forecasting:{scenario_path}", 0)
    by_dir = resolve_scenario(f"av2-forecasting:{scenario_path.parent}?ivs=2", 0)
    np.testing.assert_array_equal(by_file.position_m, by_dir.position_m)
    assert len(by_dir.iv_ids) == 2


def test_predictor_windows_cover_the_moving_tracks(scenario_path: Path) -> None:
    from vehicle_agent.prediction.windows import build_windows, resample_scenario

    windows = build_windows(resample_scenario(load_av2_forecasting_scenario(scenario_path), 0.1), 5, 5, 1)
    assert len(windows) > 0 and np.all(np.isfinite(windows.future_xy_m))


# --- bad input -----------------------------------------------------------------------------------


def test_missing_path_and_empty_directory_are_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_av2_forecasting_scenario(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"holds no scenario_\*.parquet"):
        load_av2_forecasting_scenario(tmp_path / "empty")


def test_directory_with_two_scenarios_asks_for_one(scenario_path: Path) -> None:
    _write(scenario_path.parent / "scenario_other.parquet", _table())
    with pytest.raises(RawDataError, match="holds 2 scenario files"):
        load_av2_forecasting_scenario(scenario_path.parent)


def test_missing_column_is_named(scenario_path: Path) -> None:
    columns = _table()
    del columns["velocity_y"]
    _write(scenario_path, columns)
    with pytest.raises(RawDataError, match=r"lacks column\(s\) velocity_y"):
        load_av2_forecasting_scenario(scenario_path)


@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        ("object_type", "spaceship", "unknown Argoverse 2 object types .*spaceship"),
        ("position_x", float("nan"), "column position_x has 1 non-finite"),
        ("position_x", None, "column position_x has 1 missing"),
        ("timestep", 99, "timestep must lie in 0..19"),
        ("num_timestamps", 30, "num_timestamps must hold one value"),
    ],
    ids=["unknown-type", "nan-position", "null", "timestep-out-of-range", "two-lengths"],
)
def test_bad_values_name_the_column(scenario_path: Path, column: str, value: object, message: str) -> None:
    columns = _table()
    columns[column][0] = value
    _write(scenario_path, columns)
    with pytest.raises(RawDataError, match=message):
        load_av2_forecasting_scenario(scenario_path)


def test_duplicate_row_is_an_error(scenario_path: Path) -> None:
    columns = _table()
    _write(scenario_path, {name: [*values, values[0]] for name, values in columns.items()})
    with pytest.raises(RawDataError, match="appears twice at timestep 0"):
        load_av2_forecasting_scenario(scenario_path)


def test_not_a_parquet_file_is_an_error(scenario_path: Path) -> None:
    scenario_path.write_text("track_id,timestep\nAV,0\n")
    with pytest.raises(RawDataError, match="not a readable Parquet"):
        load_av2_forecasting_scenario(scenario_path)


# --- the real excerpt ----------------------------------------------------------------------------


def test_real_scenario() -> None:
    scenario = load_av2_forecasting_scenario(real(REAL_SCENARIO_DIR))
    assert scenario.n_frames == 110 and abs(scenario.dt_s - 0.1) < 1e-6
    counts = np.bincount(scenario.object_class, minlength=len(ObjectClass))
    assert counts[ObjectClass.CAR] == 32 and counts[ObjectClass.PEDESTRIAN] == 12  # the AV is one of the 32 vehicles
    assert scenario.valid[:, RECORDING_VEHICLE_ID].all() and len(scenario.iv_ids) == 4
    speed_mps = np.linalg.norm(scenario.velocity_mps[scenario.valid], axis=-1)
    assert speed_mps.max() < 40.0  # city traffic
