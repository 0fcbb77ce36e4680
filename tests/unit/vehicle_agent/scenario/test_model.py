"""The unified scenario model: validation names the bad field; save/load round-trips."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from vehicle_agent.scenario.model import ObjectClass, PartyViews, RoadLayout, Scenario


def _fields() -> dict:
    t, n = 4, 3
    position = np.zeros((t, n, 3))
    position[:, :, 0] = np.arange(n) * 10.0
    return {
        "name": "test:model",
        "timestamps_ns": np.arange(t, dtype=np.int64) * 100_000_000 + 5,
        "object_ids": np.array([7, 8, 9], dtype=np.int64),
        "object_class": np.array([0, 3, 5], dtype=np.int64),
        "size_m": np.tile([4.5, 1.9, 1.5], (n, 1)),
        "position_m": position,
        "yaw_rad": np.zeros((t, n)),
        "velocity_mps": np.zeros((t, n, 2)),
        "valid": np.ones((t, n), dtype=bool),
        "iv_ids": (7,),
    }


def test_properties() -> None:
    scenario = Scenario(**_fields())
    assert scenario.n_frames == 4 and scenario.n_objects == 3
    assert scenario.dt_s == pytest.approx(0.1) and scenario.duration_s == pytest.approx(0.3)
    assert scenario.is_iv.tolist() == [True, False, False]
    assert scenario.index_of(9) == 2
    assert scenario.frame_at(5) == 0 and scenario.frame_at(100_000_004) == 0 and scenario.frame_at(100_000_005) == 1
    assert scenario.frame_at(-10) == 0 and scenario.frame_at(10**12) == 3
    with pytest.raises(KeyError, match="42"):
        scenario.index_of(42)


def test_save_load_round_trip(tmp_path: Path) -> None:
    scenario = Scenario(**_fields())
    scenario.save(tmp_path / "s.npz")
    loaded = Scenario.load(tmp_path / "s.npz")
    assert loaded.name == scenario.name and loaded.iv_ids == scenario.iv_ids
    for field in dataclasses.fields(Scenario):
        value = getattr(scenario, field.name)
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(getattr(loaded, field.name), value)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("timestamps_ns", np.array([0, 2, 1, 3], dtype=np.int64), "strictly increasing"),
        ("timestamps_ns", np.arange(4, dtype=np.float64), "dtype"),
        ("object_ids", np.array([7, 7, 9], dtype=np.int64), "unique"),
        ("object_class", np.array([0, 3, 17], dtype=np.int64), "ObjectClass"),
        ("size_m", np.zeros((3, 3)), "positive"),
        ("position_m", np.zeros((4, 2, 3)), "position_m has shape"),
        ("iv_ids", (99,), "iv_ids"),
    ],
    ids=["unordered-time", "float-time", "duplicate-ids", "unknown-class", "zero-size", "wrong-shape", "unknown-iv"],
)
def test_validation_names_the_field(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Scenario(**{**_fields(), field: value})


def test_nan_in_a_valid_slot_is_rejected_but_allowed_where_invalid() -> None:
    fields = _fields()
    fields["position_m"][2, 1, 0] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        Scenario(**fields)
    fields["valid"][2, 1] = False
    Scenario(**fields)


def test_class_parse() -> None:
    assert ObjectClass.parse("Pedestrian") is ObjectClass.PEDESTRIAN
    with pytest.raises(ValueError, match="known classes"):
        ObjectClass.parse("tram")


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        Scenario.load(tmp_path / "missing.npz")


# --- the world between frames (state_at, positions_at) -------------------------------------------

DT_NS = 100_000_000
T0_NS = 5


def _moving() -> Scenario:
    """Frames at 5 + k * 100 ms. Object 7 drives +x at 10 m/s with a heading turning from 3.0 rad
    to -3.0 rad (across +-pi) between frames 1 and 2; object 8 is invalid (NaN) at frame 1; object
    9 exists from frame 2 on."""
    fields = _fields()
    t, n = 4, 3
    position = fields["position_m"].copy()
    position[:, 0, 0] = 10.0 * np.arange(t) * 0.1
    position[1, 1] = np.nan
    yaw = np.zeros((t, n))
    yaw[:, 0] = [3.0, 3.0, -3.0, -3.0]
    yaw[1, 1] = np.nan
    velocity = np.zeros((t, n, 2))
    velocity[:, 0, 0] = [10.0, 10.0, 12.0, 12.0]
    velocity[1, 1] = np.nan
    valid = np.ones((t, n), dtype=bool)
    valid[1, 1] = False
    valid[:2, 2] = False
    fields.update(position_m=position, yaw_rad=yaw, velocity_mps=velocity, valid=valid)
    return Scenario(**fields)


def test_state_at_a_frame_timestamp_is_that_frame_exactly() -> None:
    scenario = _moving()
    for f in range(scenario.n_frames):
        state = scenario.state_at(int(scenario.timestamps_ns[f]))
        assert state.frame_index == f and state.gps_ns == scenario.timestamps_ns[f]
        np.testing.assert_array_equal(state.xy_m, scenario.xy[f])
        np.testing.assert_array_equal(state.yaw_rad, scenario.yaw_rad[f])
        np.testing.assert_array_equal(state.velocity_mps, scenario.velocity_mps[f])
        np.testing.assert_array_equal(state.valid, scenario.valid[f])
    # Next to a frame where object 8 is NaN, its values at frames 0 and 2 are still exact.
    assert np.isfinite(scenario.state_at(T0_NS + 2 * DT_NS).xy_m[1]).all()
    assert np.isfinite(scenario.state_at(T0_NS).xy_m[1]).all()
    assert not scenario.state_at(T0_NS).xy_m.flags.writeable


def test_state_between_frames_is_linear() -> None:
    scenario = _moving()
    state = scenario.state_at(T0_NS + 2 * DT_NS + DT_NS // 4)
    assert state.frame_index == 2 and state.gps_ns == T0_NS + 2 * DT_NS + DT_NS // 4
    np.testing.assert_allclose(state.xy_m[0], [2.25, 0.0])
    np.testing.assert_allclose(state.velocity_mps[0], [12.0, 0.0])
    np.testing.assert_allclose(state.xy_m[1:], scenario.xy[2, 1:])  # parked
    midpoint = scenario.state_at(T0_NS + DT_NS // 2)
    np.testing.assert_allclose(midpoint.xy_m[0], [0.5, 0.0])
    midpoint = scenario.state_at(T0_NS + DT_NS + DT_NS // 2)
    np.testing.assert_allclose(midpoint.velocity_mps[0], [11.0, 0.0])


@pytest.mark.parametrize(
    ("fraction", "expected"), [(0.25, 3.0 + 0.25 * (2 * np.pi - 6.0)), (0.5, np.pi), (0.75, -3.0 - 0.25 * (2 * np.pi - 6.0))]
)
def test_heading_turns_along_the_shorter_arc_across_pi(fraction: float, expected: float) -> None:
    scenario = _moving()
    yaw = float(scenario.state_at(T0_NS + DT_NS + round(fraction * DT_NS)).yaw_rad[0])
    assert -np.pi < yaw <= np.pi
    assert yaw == pytest.approx(expected, abs=1e-12)


def test_an_object_is_valid_between_frames_only_if_valid_at_both() -> None:
    scenario = _moving()
    between_0_1, between_1_2, between_2_3 = (scenario.state_at(T0_NS + f * DT_NS + 30_000_000) for f in range(3))
    assert between_0_1.valid.tolist() == [True, False, False]  # 8 invalid at frame 1, 9 not yet there
    assert between_1_2.valid.tolist() == [True, False, False]  # 9 appears at frame 2
    assert between_2_3.valid.tolist() == [True, True, True]
    assert scenario.state_at(T0_NS + 2 * DT_NS).valid.tolist() == [True, True, True]


@pytest.mark.parametrize("gps_ns", [T0_NS - 1, T0_NS + 3 * DT_NS + 1])
def test_state_outside_the_span_names_the_time_and_the_span(gps_ns: int) -> None:
    scenario = _moving()
    assert not scenario.covers(gps_ns)
    with pytest.raises(ValueError, match=rf"GPS time {gps_ns} ns is outside scenario 'test:model'.s span \[5, 300000005\] ns"):
        scenario.state_at(gps_ns)


def test_positions_at_many_times_agree_with_state_at() -> None:
    scenario = _moving()
    times = np.array([T0_NS, T0_NS + 37_000_000, T0_NS + DT_NS, T0_NS + 2 * DT_NS + 1, T0_NS + 3 * DT_NS, T0_NS + 3 * DT_NS + 1, 0])
    positions, valid = scenario.positions_at(times)
    assert positions.shape == (7, 3, 2) and valid.shape == (7, 3)
    for k, time_ns in enumerate(times[:5].tolist()):
        state = scenario.state_at(time_ns)
        np.testing.assert_array_equal(positions[k], state.xy_m)
        np.testing.assert_array_equal(valid[k], state.valid)
    assert not valid[5:].any()  # outside the span


def _views(seen: np.ndarray | None = None, with_boxes: bool = True) -> PartyViews:
    t, n = 4, 3
    if seen is None:
        seen = np.zeros((t, 1, n), dtype=bool)
        seen[:, 0, 1] = True
        seen[2:, 0, 2] = True
    position = np.where(seen[..., None], np.full((*seen.shape, 3), 1.5), np.nan) if with_boxes else None
    yaw = np.where(seen, 0.25, np.nan) if with_boxes else None
    return PartyViews(party_ids=np.array([7]), seen=seen, source="test: what IV 7 saw", position_m=position, yaw_rad=yaw)


@pytest.mark.parametrize("with_boxes", [True, False], ids=["own-boxes", "reference-boxes"])
def test_party_views_round_trip(tmp_path: Path, with_boxes: bool) -> None:
    scenario = Scenario(**_fields(), views=_views(with_boxes=with_boxes))
    scenario.save(tmp_path / "s.npz")
    loaded = Scenario.load(tmp_path / "s.npz")
    assert loaded.views is not None and scenario.views is not None
    assert loaded.views.source == "test: what IV 7 saw" and loaded.views.party_index(7) == 0
    np.testing.assert_array_equal(loaded.views.seen, scenario.views.seen)
    np.testing.assert_array_equal(loaded.views.party_ids, [7])
    if with_boxes:
        np.testing.assert_array_equal(loaded.views.position_m, scenario.views.position_m)
        np.testing.assert_array_equal(loaded.views.yaw_rad, scenario.views.yaw_rad)
    else:
        assert loaded.views.position_m is None and loaded.views.yaw_rad is None
    assert Scenario.load(_saved(tmp_path / "plain.npz")).views is None


def _saved(path: Path) -> Path:
    Scenario(**_fields()).save(path)
    return path


def test_party_views_are_checked_against_the_scenario() -> None:
    seen_self = np.zeros((4, 1, 3), dtype=bool)
    seen_self[0, 0, 0] = True
    with pytest.raises(ValueError, match="seeing itself"):
        Scenario(**_fields(), views=_views(seen_self))
    with pytest.raises(ValueError, match=r"views.seen has shape"):
        Scenario(**_fields(), views=_views(np.zeros((4, 1, 2), dtype=bool)))
    fields = _fields()
    fields["valid"] = fields["valid"].copy()
    fields["valid"][0, 1] = False
    with pytest.raises(ValueError, match="not valid"):
        Scenario(**fields, views=_views())
    stranger = dataclasses.replace(_views(), party_ids=np.array([8]))
    with pytest.raises(ValueError, match="not IVs"):
        Scenario(**_fields(), views=stranger)
    with pytest.raises(ValueError, match="not finite"):
        Scenario(**_fields(), views=dataclasses.replace(_views(), yaw_rad=np.full((4, 1, 3), np.nan)))
    with pytest.raises(ValueError, match="both or neither"):
        Scenario(**_fields(), views=dataclasses.replace(_views(), yaw_rad=None))


def test_reference_noise_is_saved_and_checked(tmp_path: Path) -> None:
    Scenario(**_fields(), reference_noise_m=0.12).save(tmp_path / "noisy.npz")
    assert Scenario.load(tmp_path / "noisy.npz").reference_noise_m == 0.12
    assert Scenario.load(_saved(tmp_path / "exact.npz")).reference_noise_m == 0.0
    for bad in (-0.1, float("nan"), "0.1"):
        with pytest.raises(ValueError, match="reference_noise_m"):
            Scenario(**_fields(), reference_noise_m=bad)  # type: ignore[arg-type]


def test_road_layout_round_trips_and_is_optional(tmp_path: Path) -> None:
    road = RoadLayout(
        road_polygons_m=(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0]]), np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 1.0], [2.0, 0.0]])),
        lane_lines_m=(np.array([[0.0, 2.5], [10.0, 2.5]]),),
    )
    Scenario(**_fields(), road=road).save(tmp_path / "road.npz")
    loaded = Scenario.load(tmp_path / "road.npz").road
    assert loaded is not None and len(loaded.road_polygons_m) == 2 and loaded.sidewalk_polygons_m == ()
    for got, expected in zip(loaded.road_polygons_m + loaded.lane_lines_m, road.road_polygons_m + road.lane_lines_m, strict=True):
        np.testing.assert_array_equal(got, expected)
    Scenario(**_fields()).save(tmp_path / "plain.npz")  # no road map: none stored, none loaded (archives of before)
    assert Scenario.load(tmp_path / "plain.npz").road is None
    with np.load(tmp_path / "road.npz") as data:
        arrays = {key: data[key] for key in data.files if key != "road_lane_lines_m_counts"}
    np.savez(tmp_path / "torn.npz", **arrays)
    with pytest.raises(ValueError, match="incomplete road map"):
        Scenario.load(tmp_path / "torn.npz")
    with pytest.raises(ValueError, match=r"road.lane_lines_m\[0\]"):
        Scenario(**_fields(), road=RoadLayout(road_polygons_m=(), lane_lines_m=(np.zeros((1, 2)),)))


def test_the_builtin_urban_scene_carries_its_road_map() -> None:
    from vehicle_agent.scenario.urban.scene import generate_urban

    scenario = generate_urban(0, duration_s=1.0)
    assert scenario.road is not None and len(scenario.road.road_polygons_m) == 2
    # Every vehicle stands on the crossing roads (pedestrians and cyclists are on the sidewalks).
    curb_m = np.max(np.abs(scenario.road.road_polygons_m[0][:, 0]))
    vehicles = np.isin(scenario.object_class, [c.value for c in (ObjectClass.CAR, ObjectClass.VAN, ObjectClass.TRUCK, ObjectClass.BUS)])
    xy = scenario.xy[scenario.valid & vehicles[None, :]]
    assert np.all((np.abs(xy[:, 0]) <= curb_m) | (np.abs(xy[:, 1]) <= curb_m))
