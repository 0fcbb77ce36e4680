"""Acceptance tests of the built-in procedural urban scene (vehicle_agent/scenario/urban/)."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import shapely

from vehicle_agent.perception.occlusion import box_corners_xy, occlusion_scores
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, Scenario
from vehicle_agent.scenario.urban import DEFAULT_LAYOUT, SCENARIO_NAME, generate_urban

SEEDS = (0, 1, 2, 3, 4)
ROAD_VEHICLES = (ObjectClass.CAR, ObjectClass.VAN, ObjectClass.TRUCK, ObjectClass.BUS)
MISSED_SCORE = 0.75  # a box scoring above this is missed by the detector
CURB_M = DEFAULT_LAYOUT.curb_m  # half width of the roads, so also of the intersection box


@functools.cache
def scenario(seed: int) -> Scenario:
    return generate_urban(seed)


def speed_mps(sc: Scenario) -> np.ndarray:
    """(T, N) ground speed, zero where invalid."""
    return np.linalg.norm(sc.velocity_mps, axis=2)


def of_class(sc: Scenario, *classes: ObjectClass) -> np.ndarray:
    return np.isin(sc.object_class, [int(c) for c in classes])


def unwrapped_yaw_change_rad(sc: Scenario, index: int) -> float:
    yaw = np.unwrap(sc.yaw_rad[sc.valid[:, index], index])
    return float(yaw[-1] - yaw[0])


# --- timeline, determinism -------------------------------------------------------------------


def test_timeline_name_and_model_validation() -> None:
    sc = scenario(0)
    sc.validate()
    assert sc.name == SCENARIO_NAME == "builtin:urban"
    assert sc.n_frames == 251  # 25 s at 10 Hz, both ends included
    assert sc.timestamps_ns[0] == 1_700_000_000 * NS_PER_S
    assert np.all(np.diff(sc.timestamps_ns) == NS_PER_S // 10)
    assert sc.iv_ids == (0, 1, 2, 3)


def test_same_seed_gives_identical_scene() -> None:
    a, b = scenario(0), generate_urban(0)
    for field in ("timestamps_ns", "object_ids", "object_class", "size_m", "position_m", "yaw_rad", "velocity_mps", "valid"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert a.iv_ids == b.iv_ids


def test_different_seeds_give_different_traffic() -> None:
    a, b = scenario(0), scenario(1)
    # Different IV starts, different parked fleets, different appearance times.
    assert not np.allclose(a.xy[0, :4], b.xy[0, :4])
    parked_a = a.xy[0, np.all(speed_mps(a) == 0.0, axis=0) & a.valid.all(axis=0)]
    parked_b = b.xy[0, np.all(speed_mps(b) == 0.0, axis=0) & b.valid.all(axis=0)]
    assert parked_a.shape != parked_b.shape or not np.allclose(parked_a, parked_b)
    first_a, first_b = np.argmax(a.valid, axis=0), np.argmax(b.valid, axis=0)
    assert sorted(first_a.tolist()) != sorted(first_b.tolist())


# --- population --------------------------------------------------------------------------------


def test_counts_and_classes() -> None:
    sc = scenario(0)
    iv = sc.is_iv
    assert iv.sum() == 4
    assert np.all(sc.object_class[iv] == ObjectClass.CAR)
    assert (~iv).sum() >= 40
    counts = np.bincount(sc.object_class, minlength=len(ObjectClass))
    assert np.all(counts > 0), f"every class appears, got {counts}"
    assert counts[ObjectClass.PEDESTRIAN] >= 10
    moving = speed_mps(sc).max(axis=0) > 1.0
    parked = ~moving & sc.valid.all(axis=0)
    # Tall occluders both parked along the curbs and driving.
    assert np.any(parked & of_class(sc, ObjectClass.TRUCK)) and np.any(parked & of_class(sc, ObjectClass.BUS))
    assert np.any(moving & of_class(sc, ObjectClass.VAN, ObjectClass.TRUCK, ObjectClass.BUS))
    assert np.sum(parked & of_class(sc, *ROAD_VEHICLES)) >= 8


@pytest.mark.parametrize(
    ("cls", "nominal_m"),
    [
        (ObjectClass.CAR, (4.5, 1.9, 1.5)),
        (ObjectClass.VAN, (5.2, 2.0, 2.2)),
        (ObjectClass.TRUCK, (8.0, 2.5, 3.3)),
        (ObjectClass.BUS, (12.0, 2.55, 3.2)),
        (ObjectClass.CYCLIST, (1.8, 0.6, 1.7)),
        (ObjectClass.PEDESTRIAN, (0.6, 0.6, 1.75)),
    ],
    ids=lambda p: p.name.lower() if isinstance(p, ObjectClass) else "",
)
def test_box_sizes_are_realistic_with_small_variation(cls: ObjectClass, nominal_m: tuple[float, float, float]) -> None:
    sizes = np.concatenate([scenario(seed).size_m[of_class(scenario(seed), cls)] for seed in SEEDS])
    relative = sizes / np.asarray(nominal_m) - 1.0
    assert np.all(np.abs(relative) <= 0.15), f"{cls.name}: sizes deviate more than 15%"
    assert np.ptp(sizes[:, 0]) > 0.0, "sizes vary"


# --- intelligent vehicles --------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
def test_ivs_are_valid_throughout_on_distinct_approaches_and_drive_through_the_intersection(seed: int) -> None:
    sc = scenario(seed)
    approaches = set()
    for iv in sc.iv_ids:
        i = sc.index_of(iv)
        assert sc.valid[:, i].all()
        approaches.add(int(np.round(sc.yaw_rad[0, i] / (0.5 * np.pi))) % 4)
        in_box = np.all(np.abs(sc.xy[:, i]) < CURB_M, axis=1)
        assert not in_box[0], f"IV {iv} starts on its approach, outside the box"
        assert in_box.any(), f"IV {iv} never enters the intersection"
        travelled_m = np.sum(np.linalg.norm(np.diff(sc.xy[:, i], axis=0), axis=1))
        assert travelled_m > 10.0
    assert len(approaches) == 4


def test_more_or_fewer_ivs_and_other_timelines() -> None:
    one = generate_urban(5, n_ivs=1)
    assert one.iv_ids == (0,)
    six = generate_urban(5, n_ivs=6)
    assert six.iv_ids == tuple(range(6)) and six.valid[:, :6].all()
    fast = generate_urban(5, duration_s=8.0, frame_rate_hz=20.0, start_time_ns=0)
    assert fast.n_frames == 161 and fast.dt_s == pytest.approx(0.05) and fast.timestamps_ns[0] == 0
    assert fast.valid[:, : len(fast.iv_ids)].all()


@pytest.mark.parametrize(
    "kwargs",
    [{"seed": -1}, {"seed": 0, "duration_s": 0.0}, {"seed": 0, "frame_rate_hz": -10.0}, {"seed": 0, "n_ivs": 0}, {"seed": 0, "n_ivs": 9}],
    ids=["negative-seed", "zero-duration", "negative-rate", "no-iv", "too-many-ivs"],
)
def test_invalid_arguments_are_rejected(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        generate_urban(**kwargs)


# --- motion ------------------------------------------------------------------------------------


def test_vehicles_turn_left_and_right() -> None:
    turns = []
    for seed in SEEDS[:3]:
        sc = scenario(seed)
        road = np.flatnonzero(of_class(sc, *ROAD_VEHICLES))
        turns += [unwrapped_yaw_change_rad(sc, i) for i in road if sc.valid[:, i].sum() > 1]
    turns_deg = np.degrees(turns)
    assert np.sum(turns_deg > 60.0) >= 2, "left turns (counter-clockwise)"
    assert np.sum(turns_deg < -60.0) >= 2, "right turns (clockwise)"


def test_stop_and_go_at_the_signal() -> None:
    sc = scenario(0)
    speed = speed_mps(sc)
    found = 0
    for i in np.flatnonzero(of_class(sc, *ROAD_VEHICLES)):
        slow = np.flatnonzero(sc.valid[:, i] & (speed[:, i] < 0.5))
        if slow.size and np.any(speed[slow[0] :, i] > 5.0) and np.any(speed[: slow[0] + 1, i] > 0.0):
            found += 1
    assert found >= 3


def test_speeds_stay_in_realistic_ranges_per_class() -> None:
    for seed in SEEDS[:3]:
        sc = scenario(seed)
        speed = speed_mps(sc)
        top = {cls: speed[:, of_class(sc, cls)].max() for cls in ObjectClass}
        assert top[ObjectClass.CAR] <= 14.0 and top[ObjectClass.VAN] <= 14.0
        assert top[ObjectClass.TRUCK] <= 12.0 and top[ObjectClass.BUS] <= 12.0
        assert 4.0 <= top[ObjectClass.CYCLIST] <= 6.5
        assert 1.0 <= top[ObjectClass.PEDESTRIAN] <= 1.7
        assert top[ObjectClass.CAR] >= 9.0, "cars reach urban cruising speed"


def test_velocity_is_consistent_with_position_differences() -> None:
    sc = scenario(0)
    both = sc.valid[1:] & sc.valid[:-1]
    forward = (sc.xy[1:] - sc.xy[:-1]) / sc.dt_s
    error = np.linalg.norm(sc.velocity_mps[:-1] - forward, axis=2)[both]
    assert error.max() < 0.5  # half the change of velocity over a frame, at most ~10 m/s^2
    inner = sc.valid[2:] & sc.valid[1:-1] & sc.valid[:-2]
    central = (sc.xy[2:] - sc.xy[:-2]) / (2.0 * sc.dt_s)
    np.testing.assert_allclose(sc.velocity_mps[1:-1][inner], central[inner], atol=1e-9)
    assert np.all(sc.velocity_mps[~sc.valid] == 0.0)


def test_yaw_follows_the_direction_of_motion_and_boxes_stand_on_the_ground() -> None:
    sc = scenario(0)
    moving = sc.valid & (speed_mps(sc) > 2.0)
    heading = np.arctan2(sc.velocity_mps[..., 1], sc.velocity_mps[..., 0])
    diff = np.abs(np.angle(np.exp(1j * (heading - sc.yaw_rad))))
    assert np.degrees(diff[moving].max()) < 5.0
    z = np.broadcast_to(0.5 * sc.size_m[:, 2], sc.valid.shape)
    np.testing.assert_allclose(sc.position_m[..., 2][sc.valid], z[sc.valid])


def test_agents_never_flicker_or_teleport_and_live_long() -> None:
    sc = scenario(0)
    runs = np.sum(np.diff(sc.valid.astype(np.int8), axis=0) == 1, axis=0) + sc.valid[0]
    assert np.all(runs == 1), "every object is valid in one contiguous stretch"
    both = sc.valid[1:] & sc.valid[:-1]
    step_m = np.linalg.norm(np.diff(sc.xy, axis=0), axis=2)[both]
    assert step_m.max() < 14.5 * sc.dt_s
    lifetime_s = sc.valid.sum(axis=0) * sc.dt_s
    assert np.median(lifetime_s) >= 15.0
    assert np.all(lifetime_s >= 1.0)


def test_road_vehicles_enter_and_leave_at_the_far_ends() -> None:
    sc = scenario(0)
    road = of_class(sc, *ROAD_VEHICLES) & ~sc.is_iv
    first, last = np.argmax(sc.valid, axis=0), sc.n_frames - 1 - np.argmax(sc.valid[::-1], axis=0)
    entering = np.flatnonzero(road & (first > 0))
    leaving = np.flatnonzero(road & (last < sc.n_frames - 1))
    assert entering.size >= 4 and leaving.size >= 4
    assert np.all(np.abs(sc.xy[first[entering], entering]).max(axis=1) > 90.0)
    assert np.all(np.abs(sc.xy[last[leaving], leaving]).max(axis=1) > 90.0)


def test_pedestrians_walk_the_sidewalks_and_some_cross() -> None:
    sc = scenario(0)
    peds = np.flatnonzero(of_class(sc, ObjectClass.PEDESTRIAN))
    xy = sc.xy[:, peds]
    on_road = (np.min(np.abs(xy), axis=2) < CURB_M - 0.5) & sc.valid[:, peds]
    assert np.sum(on_road.any(axis=0)) >= 2, "some pedestrians cross a road"
    assert np.sum(~on_road.any(axis=0)) >= 2, "some stay on the sidewalks"
    # Nobody walks inside the intersection box itself: crosswalks are outside it.
    inside_box = np.all(np.abs(xy) < CURB_M, axis=2) & sc.valid[:, peds]
    assert not inside_box.any()


# --- overlaps and occlusion ------------------------------------------------------------------


def max_overlap_fraction(sc: Scenario, group_a: np.ndarray, group_b: np.ndarray) -> float:
    """Largest intersection area over the smaller box area, over frames and pairs (a in A, b in B, a != b)."""
    worst = 0.0
    for t in range(sc.n_frames):
        idx = np.flatnonzero(sc.valid[t] & (group_a | group_b))
        polygons = shapely.polygons(box_corners_xy(sc.xy[t, idx], sc.size_m[idx, :2], sc.yaw_rad[t, idx]))
        i, j = np.triu_indices(idx.size, 1)
        pair = (group_a[idx[i]] & group_b[idx[j]]) | (group_b[idx[i]] & group_a[idx[j]])
        pair &= np.linalg.norm(sc.xy[t, idx[i]] - sc.xy[t, idx[j]], axis=1) < 15.0
        i, j = i[pair], j[pair]
        if i.size:
            area = shapely.area(shapely.intersection(polygons[i], polygons[j]))
            worst = max(worst, float(np.max(area / np.minimum(shapely.area(polygons[i]), shapely.area(polygons[j])))))
    return worst


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_no_substantial_overlaps(seed: int) -> None:
    sc = scenario(seed)
    road = of_class(sc, *ROAD_VEHICLES)
    cyclists = of_class(sc, ObjectClass.CYCLIST)
    people = of_class(sc, ObjectClass.PEDESTRIAN, ObjectClass.CYCLIST)
    assert max_overlap_fraction(sc, road, road) < 0.02
    assert max_overlap_fraction(sc, road, people) < 0.02
    assert max_overlap_fraction(sc, cyclists, cyclists) < 0.1


def occluded_fraction(sc: Scenario, iv_index: int, frame_step: int = 1) -> float:
    """Share of (frame, non-IV agent within 50 m) pairs that the IV's detector misses."""
    missed = total = 0
    for t in range(0, sc.n_frames, frame_step):
        others = sc.valid[t].copy()
        others[iv_index] = False  # the ego's own box is no occluder
        idx = np.flatnonzero(others)
        ego = sc.xy[t, iv_index]
        score = occlusion_scores(ego, sc.xy[t, idx], sc.size_m[idx, :2], sc.size_m[idx, 2], sc.yaw_rad[t, idx], n_rays=16)
        near = (np.linalg.norm(sc.xy[t, idx] - ego, axis=1) < 50.0) & ~sc.is_iv[idx]
        missed += int(np.sum(score[near] > MISSED_SCORE))
        total += int(near.sum())
    return missed / total


@pytest.mark.parametrize("seed", SEEDS)
def test_every_iv_misses_at_least_a_fifth_of_its_neighbourhood(seed: int) -> None:
    sc = scenario(seed)
    for iv in sc.iv_ids:
        fraction = occluded_fraction(sc, sc.index_of(iv))
        assert 0.2 <= fraction <= 0.7, f"seed {seed} IV {iv}: occluded fraction {fraction:.3f}"


@pytest.mark.parametrize("seed", (5, 6, 7))
def test_occlusion_criterion_holds_for_more_seeds_on_sampled_frames(seed: int) -> None:
    sc = scenario(seed)
    for iv in sc.iv_ids:
        assert occluded_fraction(sc, sc.index_of(iv), frame_step=5) >= 0.2
