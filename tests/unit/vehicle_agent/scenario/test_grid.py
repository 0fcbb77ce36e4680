"""Acceptance tests of the built-in procedural grid scene (vehicle_agent/scenario/grid/)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
import shapely

from launcher.scenarios import resolve_scenario
from vehicle_agent.perception.occlusion import box_corners_xy
from vehicle_agent.perception.occlusion_summary import iv_occlusion
from vehicle_agent.scenario.grid import SCENARIO_NAME, GridLayout, generate_grid
from vehicle_agent.scenario.grid.simulation import _near_pairs
from vehicle_agent.scenario.model import ObjectClass, Scenario

ROAD_VEHICLES = [int(c) for c in (ObjectClass.CAR, ObjectClass.VAN, ObjectClass.TRUCK, ObjectClass.BUS)]
CASES = ((1, 1), (4, 2), (16, 2), (32, 3))  # (IVs, rows = cols)


@functools.cache
def scenario(n_ivs: int, side: int, seed: int = 0) -> Scenario:
    return generate_grid(seed, n_ivs=n_ivs, rows=side, cols=side)


def parked(sc: Scenario, rows: int, cols: int) -> np.ndarray:
    """(N,) the parked vehicles: road vehicles that never move, centred in a parking lane."""
    grid = GridLayout(rows=rows, cols=cols)
    layout = grid.road
    xy = sc.xy
    still = sc.valid.all(axis=0) & np.all(xy == xy[:1], axis=(0, 2))
    lane_edge = 0.5 * layout.median_width_m + layout.lane_width_m
    off_x = np.min(np.abs(xy[0, :, 0][:, None] - np.concatenate([grid.column_x_m, [0.0]])[None, :]), axis=1)
    off_y = np.min(np.abs(xy[0, :, 1][:, None] - np.concatenate([grid.row_y_m, [0.0]])[None, :]), axis=1)
    in_lane = ((off_x > lane_edge) & (off_x < layout.curb_m)) | ((off_y > lane_edge) & (off_y < layout.curb_m))
    return still & in_lane & np.isin(sc.object_class, ROAD_VEHICLES)


def test_same_seed_same_scene_other_seed_other_scene() -> None:
    a, b, c = (
        generate_grid(0, n_ivs=2, rows=1, cols=2),
        generate_grid(0, n_ivs=2, rows=1, cols=2),
        generate_grid(1, n_ivs=2, rows=1, cols=2),
    )
    for field in ("timestamps_ns", "object_ids", "object_class", "size_m", "position_m", "yaw_rad", "velocity_mps", "valid"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert a.object_ids.size != c.object_ids.size or not np.array_equal(a.position_m, c.position_m)


@pytest.mark.parametrize(("n_ivs", "side"), CASES)
def test_ivs_and_agents_honoured_and_ivs_on_the_map_throughout(n_ivs: int, side: int) -> None:
    sc = scenario(n_ivs, side)
    sc.validate()
    assert sc.name == SCENARIO_NAME
    assert sc.n_frames == 251
    assert sc.iv_ids == tuple(range(n_ivs))
    assert np.all(sc.object_class[:n_ivs] == ObjectClass.CAR)
    is_parked = parked(sc, side, side)
    assert is_parked.sum() > 10 * side * side  # occluders along every block
    assert sc.object_ids.size - n_ivs - is_parked.sum() == 40 * side * side  # the other moving agents, exactly
    assert sc.valid[:, :n_ivs].all()
    half_x, half_y = GridLayout(rows=side, cols=side).half_extent_m
    assert np.all(np.abs(sc.xy[:, :n_ivs, 0]) <= half_x) and np.all(np.abs(sc.xy[:, :n_ivs, 1]) <= half_y)
    # IVs come in groups: each has another IV within 60 m at the start.
    if n_ivs > 1:
        d = np.linalg.norm(sc.xy[0, :n_ivs, None] - sc.xy[0, None, :n_ivs], axis=2) + np.eye(n_ivs) * 1e9
        assert np.mean(d.min(axis=1) < 60.0) > 0.9


def test_explicit_agent_count() -> None:
    sc = generate_grid(2, n_ivs=3, n_agents=25, rows=1, cols=2)
    assert sc.object_ids.size - 3 - parked(sc, 1, 2).sum() == 25


def test_road_vehicles_never_overlap() -> None:
    sc = scenario(32, 3)
    road = np.flatnonzero(np.isin(sc.object_class, ROAD_VEHICLES))
    worst = 0.0
    for t in range(0, sc.n_frames, 25):
        idx = road[sc.valid[t, road]]
        corners = box_corners_xy(sc.xy[t, idx], sc.size_m[idx, :2] - 0.1, sc.yaw_rad[t, idx])  # (B, 4, 2), 5 cm slack
        # Separating axes, vectorized over all pairs: the two edge normals of each box.
        axes = np.stack([corners[:, 1] - corners[:, 0], corners[:, 3] - corners[:, 0]], axis=1)  # (B, 2, 2)
        proj = np.einsum("bkd,cad->bcak", corners, axes)  # (B boxes, B axis owners, 2 axes, 4 corners)
        lo, hi = proj.min(axis=3), proj.max(axis=3)  # (B, B, 2)
        own = np.arange(idx.size)
        lo_own, hi_own = lo[own, own], hi[own, own]  # (B, 2): each box on its own axes
        # Pair (i, j) on i's axes: box i's own interval against box j's projection onto them.
        sep_i = ((lo_own[:, None] > hi.transpose(1, 0, 2)) | (hi_own[:, None] < lo.transpose(1, 0, 2))).any(axis=2)
        overlapping = ~(sep_i | sep_i.T)
        np.fill_diagonal(overlapping, False)
        assert not overlapping.any(), f"frame {t}: boxes {idx[np.argwhere(overlapping)[0]]} overlap"
        # Independently, with shapely: the largest intersection of any two boxes.
        polygons = shapely.polygons(box_corners_xy(sc.xy[t, idx], sc.size_m[idx, :2], sc.yaw_rad[t, idx]))
        tree = shapely.STRtree(polygons)
        i, j = tree.query(polygons, predicate="intersects")
        keep = i < j
        if keep.any():
            area = shapely.area(shapely.intersection(polygons[i[keep]], polygons[j[keep]]))
            worst = max(worst, float(np.max(area / shapely.area(polygons[i[keep]]))))
    assert worst < 0.02


def test_speeds_and_accelerations_plausible() -> None:
    sc = scenario(32, 3)
    both = sc.valid[1:] & sc.valid[:-1]
    step = np.linalg.norm(np.diff(sc.xy, axis=0), axis=2) / sc.dt_s
    assert np.max(np.where(both, step, 0.0)) < 16.0  # no teleports (cars' desired speed is at most 13.5 m/s)
    three = sc.valid[2:] & sc.valid[1:-1] & sc.valid[:-2]
    accel = np.where(three, np.linalg.norm(sc.xy[2:] - 2.0 * sc.xy[1:-1] + sc.xy[:-2], axis=2) / sc.dt_s**2, 0.0)
    # IDM brakes at 8 m/s^2 at most. Beyond that only the hard cap that keeps boxes apart, when
    # someone steps onto a slow (turning) vehicle's path late: rare, and never at speed.
    hard = np.argwhere(accel > 8.5)
    assert len(hard) <= 5
    assert np.all(step[hard[:, 0], hard[:, 1]] < 6.0)
    moving_road = both & (step > 0.5) & np.isin(sc.object_class, ROAD_VEHICLES)[None, :]
    assert np.percentile(step[moving_road], 50) > 3.0  # traffic moves


def test_agents_cross_between_intersections() -> None:
    sc = scenario(32, 3)
    grid = GridLayout()
    vehicles = np.flatnonzero(np.isin(sc.object_class, ROAD_VEHICLES) & ~parked(sc, 3, 3))
    first, last = np.argmax(sc.valid[:, vehicles], axis=0), sc.n_frames - 1 - np.argmax(sc.valid[::-1, vehicles], axis=0)

    def nearest_node(frames: np.ndarray) -> np.ndarray:
        xy = sc.xy[frames, vehicles]
        return np.argmin(np.linalg.norm(xy[:, None] - grid.node_xy_m[None], axis=2), axis=1)

    # Many vehicles drive from one intersection's neighbourhood into another's ...
    assert np.count_nonzero(nearest_node(first) != nearest_node(last)) > 0.2 * vehicles.size
    # ... some through two intersections inside the window ...
    box = grid.road.curb_m
    inside = [
        sc.valid[:, vehicles] & (np.abs(sc.xy[:, vehicles, 0] - x) < box) & (np.abs(sc.xy[:, vehicles, 1] - y) < box)
        for x, y in grid.node_xy_m
    ]
    assert np.count_nonzero(np.sum([box_frames.any(axis=0) for box_frames in inside], axis=0) >= 2) >= 3
    # ... and they turn there: some vehicles' heading changes by about 90 degrees.
    turned = [abs(np.diff(np.unwrap(sc.yaw_rad[sc.valid[:, a], a])[[0, -1]])[0]) > 1.2 for a in vehicles]
    assert sum(turned) >= 10


def test_ivs_see_occluded_ground_truth() -> None:
    sc = scenario(16, 2)
    frames = slice(0, 251, 25)
    excerpt = dataclasses.replace(
        sc,
        timestamps_ns=sc.timestamps_ns[frames],
        position_m=sc.position_m[frames],
        yaw_rad=sc.yaw_rad[frames],
        velocity_mps=sc.velocity_mps[frames],
        valid=sc.valid[frames],
        iv_ids=sc.iv_ids[:4],
    )
    summaries = iv_occlusion(excerpt, perception_range_m=50.0, n_rays=16, occlusion_threshold=0.75)
    assert all(s.n_in_range > 20 for s in summaries)
    assert np.mean([s.occluded_fraction for s in summaries]) > 0.1


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("builtin:grid?ivs=0", "ivs"),
        ("builtin:grid?ivs=73", "at most 72 IVs"),
        ("builtin:grid?rows=6", "rows=6"),
        ("builtin:grid?cols=0", "cols"),
        ("builtin:grid?agents=901", "at most 900 agents"),
        ("builtin:grid?agents=many", "agents"),
        ("builtin:grid?lanes=2", "unknown option 'lanes'"),
        ("builtin:urban?agents=10", "only the option ivs"),
        ("builtin:town", "builtin:grid"),
    ],
)
def test_bad_options_rejected(spec: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        resolve_scenario(spec, 0)


def test_near_pairs_match_all_pairs() -> None:
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0.0, 500.0, 300), rng.uniform(0.0, 500.0, 300)
    x[:5] = x[5]  # ties in the sort
    i, j = _near_pairs(x, y, 55.0)
    full_i, full_j = np.nonzero((np.abs(x[:, None] - x[None, :]) < 55.0) & (np.abs(y[:, None] - y[None, :]) < 55.0))
    off = full_i != full_j
    assert sorted(zip(i.tolist(), j.tolist(), strict=True)) == sorted(zip(full_i[off].tolist(), full_j[off].tolist(), strict=True))
