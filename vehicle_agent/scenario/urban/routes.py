"""Where the agents of the urban scene go: the vehicle lane and sidewalk paths, laid end to end
on one arc-length table (`_PathTable`) with the per-path attributes the controllers read
(`_RouteMeta`), and the plan of which agent enters which path when (`_AgentPlan`)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from vehicle_agent.scenario.model import ObjectClass
from vehicle_agent.scenario.urban.layout import _LEFT, _N_APPROACHES, _RIGHT, _STRAIGHT, UrbanLayout, _sample_path, _transform
from vehicle_agent.scenario.urban.road_users import CLASS_SPECS, TrafficConfig, _pick
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

# Path ids: 3 * approach + movement for the shared vehicle lanes, then one path per
# pedestrian or cyclist (their lateral offset is part of the geometry).
_N_VEHICLE_PATHS = 3 * _N_APPROACHES


# --- paths ------------------------------------------------------------------------------------


def _curve_speed_limit(s: NDArrayFloat, curvature: NDArrayFloat, lateral_accel_mps2: float, decel_mps2: float) -> NDArrayFloat:
    """(S,) speed limit from curvature, with a braking envelope ahead of each curve.

    v_lim(s)^2 = min over s' >= s of (a_lat / |k(s')| + 2 b (s' - s)), via a reversed running minimum.
    """
    with np.errstate(divide="ignore"):
        v_curve_sq = np.where(curvature == 0.0, np.inf, lateral_accel_mps2 / np.abs(curvature))
    q = v_curve_sq + 2.0 * decel_mps2 * s
    q_min = np.minimum.accumulate(q[::-1])[::-1]
    return np.sqrt(np.maximum(q_min - 2.0 * decel_mps2 * s, 0.0))


@dataclasses.dataclass(frozen=True)
class _PathTable:
    """Every path laid end to end on one arc-length axis, so one vectorized lookup serves all agents.

    Attributes:
        start_s: (P,) global arc length of each path's first sample.
        length_m: (P,) path lengths.
        s, x, y, heading, speed_limit_mps: (S,) samples of all paths.
    """

    start_s: NDArrayFloat
    length_m: NDArrayFloat
    s: NDArrayFloat
    x: NDArrayFloat
    y: NDArrayFloat
    heading: NDArrayFloat
    speed_limit_mps: NDArrayFloat

    @classmethod
    def build(cls, samples: list[tuple[NDArrayFloat, ...]], limits: list[NDArrayFloat]) -> _PathTable:
        starts, lengths, offset = [], [], 0.0
        for path in samples:
            starts.append(offset)
            lengths.append(float(path[0][-1]))
            offset += lengths[-1] + 10.0  # a gap, so no query interpolates across two paths
        columns = [np.concatenate([path[i] + (starts[p] if i == 0 else 0.0) for p, path in enumerate(samples)]) for i in range(4)]
        s, x, y, heading = columns
        return cls(np.array(starts), np.array(lengths), s, x, y, heading, np.concatenate(limits))

    def lookup(self, path: NDArrayInt, s_m: NDArrayFloat) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """(K,) x, y, heading and speed limit at arc lengths `s_m` along paths `path` (linear between samples)."""
        g = self.start_s[path] + np.clip(s_m, 0.0, self.length_m[path])
        hi = np.clip(np.searchsorted(self.s, g, side="right"), 1, self.s.size - 1)
        lo = hi - 1
        w = (g - self.s[lo]) / (self.s[hi] - self.s[lo])
        return (
            self.x[lo] + w * (self.x[hi] - self.x[lo]),
            self.y[lo] + w * (self.y[hi] - self.y[lo]),
            self.heading[lo] + w * (self.heading[hi] - self.heading[lo]),
            np.minimum(self.speed_limit_mps[lo], self.speed_limit_mps[hi]),
        )


@dataclasses.dataclass(frozen=True)
class _RouteMeta:
    """(R,) per-path attributes read by the controllers. Vehicle fields are inf / -1 on
    sidewalk paths and the crossing fields inf / -1 on vehicle paths."""

    approach: NDArrayInt
    movement: NDArrayInt
    exit_dir: NDArrayInt  # travel direction of the exit lane, numbered like approaches
    diverge_s: NDArrayFloat  # where the path leaves the approach lane shared with the others
    stop_s: NDArrayFloat  # a front at or beyond this has crossed the stop line
    merge_s: NDArrayFloat  # where the connector joins the exit lane
    connector_m: NDArrayFloat  # connector length (through the box, or the arc)
    wait_front_s: NDArrayFloat  # left turns: the front stops here while oncoming traffic is near
    conflict_s: NDArrayFloat  # a front beyond this blocks the oncoming left turn ...
    clear_s: NDArrayFloat  # ... until the centre is this far (plus half the length) along
    despawn_s: NDArrayFloat
    cross_start_s: NDArrayFloat  # sidewalk paths: the crosswalk stretch
    cross_end_s: NDArrayFloat
    cross_axis: NDArrayInt  # the signal axis whose green allows the crossing
    cross_a_xy: NDArrayFloat  # (R, 2) crosswalk segment ends
    cross_b_xy: NDArrayFloat


_INT_META = {"approach", "movement", "exit_dir", "cross_axis"}


def _vehicle_routes(
    layout: UrbanLayout, traffic: TrafficConfig, exit_length_m: float
) -> tuple[list[tuple[NDArrayFloat, ...]], list[NDArrayFloat], list[dict[str, Any]]]:
    """The 12 lane paths; geometry is laid out northbound and rotated to the other approaches."""
    lc, ts, road, stop = layout.lane_center_m, layout.turn_start_m, layout.road_length_m, layout.stop_line_m
    r_right, r_left, left_start = layout.right_radius_m, layout.left_radius_m, layout.left_start_m
    # S-shaped shift by lc over taper_length_m: two opposite arcs of turning angle theta.
    theta = 2.0 * math.atan2(lc, layout.taper_length_m)
    r_taper = layout.taper_length_m / (2.0 * math.sin(theta))
    taper_start = road - stop - layout.bay_length_m - layout.taper_length_m  # arc length, = distance here
    taper_s = 2.0 * r_taper * theta
    bay_s = taper_start + taper_s  # where the bay begins (distance stop + bay from the centre)
    left_arc_s = bay_s + layout.bay_length_m + stop - left_start
    quarter = 0.5 * math.pi
    pieces = {
        _STRAIGHT: [(road - ts, 0.0), (2.0 * ts, 0.0), (exit_length_m, 0.0)],
        _RIGHT: [(road - ts, 0.0), (quarter * r_right, -1.0 / r_right), (exit_length_m, 0.0)],
        _LEFT: [
            (taper_start, 0.0),
            (r_taper * theta, 1.0 / r_taper),
            (r_taper * theta, -1.0 / r_taper),
            (left_arc_s - bay_s, 0.0),
            (quarter * r_left, 1.0 / r_left),
            (exit_length_m, 0.0),
        ],
    }
    entry = {_STRAIGHT: road - ts, _RIGHT: road - ts, _LEFT: left_arc_s}
    merge = {_STRAIGHT: road + ts, _RIGHT: road - ts + quarter * r_right, _LEFT: left_arc_s + quarter * r_left}
    exit_offset = {_STRAIGHT: ts, _RIGHT: ts, _LEFT: r_left}  # distance from the centre at the merge
    # The front of a waiting left-turner: a little way along the arc, clear of oncoming boxes.
    wait_front = left_arc_s + r_left * math.acos(1.0 - layout.left_wait_front_m / r_left)
    band_lo, band_hi = layout.conflict_band_m
    samples: list[tuple[NDArrayFloat, ...]] = []
    limits: list[NDArrayFloat] = []
    rows: list[dict[str, Any]] = []
    for k in range(_N_APPROACHES):
        for m in (_STRAIGHT, _LEFT, _RIGHT):
            s, x, y, h, kappa = _sample_path(*_transform((lc, -road), quarter, pieces[m], k, mirror=False), layout.path_spacing_m)
            samples.append((s, x, y, h))
            limits.append(_curve_speed_limit(s, kappa, traffic.lateral_accel_mps2, traffic.curve_decel_mps2))
            rows.append(
                {
                    "approach": k,
                    "movement": m,
                    "exit_dir": {_STRAIGHT: k, _LEFT: (k + 1) % 4, _RIGHT: (k + 3) % 4}[m],
                    "diverge_s": {_STRAIGHT: math.inf, _RIGHT: road - ts, _LEFT: taper_start}[m],
                    "stop_s": (bay_s + layout.bay_length_m) if m == _LEFT else road - stop,
                    "merge_s": merge[m],
                    "connector_m": merge[m] - entry[m],
                    "wait_front_s": wait_front if m == _LEFT else math.inf,
                    # Straight: crossing the oncoming left turn's arc; right: merging into its exit lane.
                    "conflict_s": road + band_lo if m == _STRAIGHT else (merge[m] - 3.0 if m == _RIGHT else math.inf),
                    "clear_s": road + band_hi if m == _STRAIGHT else (merge[m] + 3.0 if m == _RIGHT else math.inf),
                    "despawn_s": merge[m] + layout.despawn_distance_m - exit_offset[m],
                    "cross_start_s": math.inf,
                    "cross_end_s": math.inf,
                    "cross_axis": -1,
                    "cross_a_xy": (0.0, 0.0),
                    "cross_b_xy": (0.0, 0.0),
                }
            )
    return samples, limits, rows


@dataclasses.dataclass(frozen=True)
class _SidewalkRoute:
    """Where one pedestrian or cyclist goes: a sidewalk line, a turn at the first corner."""

    line_m: float  # behind the curb
    radius_m: float  # of the corner arc
    offset_m: float  # to the right of the walking direction
    quarter_turns: int
    mirror: bool
    movement: int
    lateral_accel_mps2: float  # for the corner speed


def _sidewalk_path(layout: UrbanLayout, route: _SidewalkRoute) -> tuple[tuple[NDArrayFloat, ...], NDArrayFloat, dict[str, object]]:
    """A path along a sidewalk, with the agent's lateral offset built into the geometry.

    The base walks north at x = +c from the far south; at the corner it goes straight (crossing
    the east arm), turns right (no crossing) or turns left (crossing the south arm). Mirrored
    and rotated copies give the other sidewalks; mirroring swaps left and right, so the base
    takes the negated offset.
    """
    c, r, far = layout.curb_m + route.line_m, route.radius_m, layout.side_path_length_m
    d = -route.offset_m if route.mirror else route.offset_m
    pieces = {
        _STRAIGHT: [(2.0 * far, 0.0)],
        # The offset moves the arc's radius, not its centre.
        _LEFT: [(far - c - r, 0.0), (0.5 * math.pi * (r + d), 1.0 / (r + d)), (far + c - r, 0.0)],
        _RIGHT: [(far - c - r, 0.0), (0.5 * math.pi * (r - d), -1.0 / (r - d)), (far - c - r, 0.0)],
    }[route.movement]
    s, x, y, h, kappa = _sample_path(
        *_transform((c + d, -far), 0.5 * math.pi, pieces, route.quarter_turns, route.mirror), layout.path_spacing_m
    )
    row: dict[str, object] = {name: math.inf for name in _RouteMeta.__dataclass_fields__}
    row.update(
        {
            "approach": -1,
            "movement": route.movement,
            "exit_dir": -1,
            "cross_axis": -1,
            "despawn_s": float(s[-1]),
            "cross_a_xy": (0.0, 0.0),
            "cross_b_xy": (0.0, 0.0),
        }
    )
    on_road = (np.abs(x) < layout.curb_m) | (np.abs(y) < layout.curb_m)
    if on_road.any():
        first, last = int(np.argmax(on_road)), int(on_road.size - 1 - np.argmax(on_road[::-1]))
        row["cross_start_s"], row["cross_end_s"] = float(s[first]), float(s[last])
        # Walking along x crosses a N-S arm, in parallel with the E-W traffic (axis 1).
        row["cross_axis"] = 1 if abs(math.cos(h[(first + last) // 2])) > 0.7 else 0
        row["cross_a_xy"], row["cross_b_xy"] = (float(x[first]), float(y[first])), (float(x[last]), float(y[last]))
    return (s, x, y, h), _curve_speed_limit(s, kappa, route.lateral_accel_mps2, 1.0), row


def _build_paths(
    layout: UrbanLayout, traffic: TrafficConfig, exit_length_m: float, sidewalk_routes: list[_SidewalkRoute]
) -> tuple[_PathTable, _RouteMeta]:
    """The shared vehicle lanes (ids 0 .. 11), then one path per sidewalk route, and their attributes."""
    samples, limits, rows = _vehicle_routes(layout, traffic, exit_length_m)
    for route in sidewalk_routes:
        path, limit, row = _sidewalk_path(layout, route)
        samples.append(path)
        limits.append(limit)
        rows.append(row)
    arrays: dict[str, Any] = {
        name: np.asarray([row[name] for row in rows], dtype=np.int64 if name in _INT_META else np.float64)
        for name in _RouteMeta.__dataclass_fields__
    }
    return _PathTable.build(samples, limits), _RouteMeta(**arrays)


# --- agents -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _AgentPlan:
    """(A,) everything fixed about the simulated agents before the run."""

    object_class: NDArrayInt
    size_m: NDArrayFloat  # (A, 3)
    desired_speed_mps: NDArrayFloat
    max_accel_mps2: NDArrayFloat
    comfort_decel_mps2: NDArrayFloat
    time_headway_s: NDArrayFloat
    min_gap_m: NDArrayFloat
    path: NDArrayInt
    spawn_time_s: NDArrayFloat
    initial_s_m: NDArrayFloat
    on_sidewalk: NDArrayBool  # pedestrians and cyclists (the others are road vehicles)


def _agent_row(rng: np.random.Generator, cls: ObjectClass, path: int, spawn_s: float, initial_s_m: float = 0.0) -> dict[str, Any]:
    """One road user of class `cls` on `path`: its box and desired speed drawn (in this order) from
    the class's spec, its driving parameters the spec's."""
    spec = CLASS_SPECS[cls]
    return {
        "object_class": int(cls),
        "size_m": np.asarray(spec.size_m) + rng.uniform(-1.0, 1.0, 3) * np.asarray(spec.size_jitter_m),
        "desired_speed_mps": float(rng.uniform(*spec.desired_speed_mps)),
        "max_accel_mps2": spec.max_accel_mps2,
        "comfort_decel_mps2": spec.comfort_decel_mps2,
        "time_headway_s": spec.time_headway_s,
        "min_gap_m": spec.min_gap_m,
        "path": path,
        "spawn_time_s": spawn_s,
        "initial_s_m": initial_s_m,
        "on_sidewalk": cls in (ObjectClass.PEDESTRIAN, ObjectClass.CYCLIST),
    }


def _plan_agents(
    rng: np.random.Generator, duration_s: float, exit_length_m: float, layout: UrbanLayout, traffic: TrafficConfig
) -> tuple[_AgentPlan, _PathTable, _RouteMeta]:
    """Vehicles arriving at each approach (Poisson, over warm-up and window), pedestrians on
    the sidewalks from the start, cyclists entering the cycle tracks; and the paths they use."""
    rows: list[dict[str, Any]] = []

    def add(cls: ObjectClass, path: int, spawn_s: float) -> None:
        rows.append(_agent_row(rng, cls, path, spawn_s))

    def movement_for(cls: ObjectClass) -> int:
        allowed = CLASS_SPECS[cls].movements
        p = np.asarray([traffic.movement_probs[m] for m in allowed])
        return allowed[int(rng.choice(len(allowed), p=p / p.sum()))]

    last_spawn_s = duration_s - traffic.last_spawn_before_end_s
    bus_line_approach = int(rng.integers(_N_APPROACHES))
    for k in range(_N_APPROACHES):
        extra_s = [float(rng.uniform(*window)) for window in traffic.iv_candidate_arrivals_s]
        for t in extra_s:
            add(ObjectClass.CAR, 3 * k + movement_for(ObjectClass.CAR), t)
        if k == bus_line_approach:
            extra_s.append(float(rng.uniform(*traffic.bus_line_arrival_s)))
            add(ObjectClass.BUS, 3 * k + _STRAIGHT, extra_s[-1])
        mean_headway_s = rng.uniform(*traffic.mean_headway_s)
        t = -traffic.warmup_s + rng.uniform(0.0, mean_headway_s)
        while t < last_spawn_s:
            if all(abs(t - t_extra) >= traffic.min_headway_s for t_extra in extra_s):
                cls = _pick(rng, traffic.driving_mix)
                add(cls, 3 * k + movement_for(cls), t)
            t += max(traffic.min_headway_s, rng.exponential(mean_headway_s))

    routes: list[_SidewalkRoute] = []
    arrive_s: list[float] = []  # pedestrians reach their corner at about this time
    n_peds = int(rng.integers(traffic.n_pedestrians[0], traffic.n_pedestrians[1] + 1))
    for _ in range(n_peds):
        movement = int(rng.choice([_STRAIGHT, _LEFT])) if rng.random() < traffic.ped_crossing_prob else _RIGHT
        offset = float(rng.uniform(*layout.ped_keep_right_m))
        routes.append(
            _SidewalkRoute(
                layout.ped_line_m,
                layout.ped_corner_radius_m,
                offset,
                int(rng.integers(_N_APPROACHES)),
                bool(rng.integers(2)),
                movement,
                math.inf,
            )
        )
        add(ObjectClass.PEDESTRIAN, _N_VEHICLE_PATHS + len(routes) - 1, -traffic.warmup_s)
        arrive_s.append(float(rng.uniform(traffic.ped_corner_window_s[0], duration_s - traffic.ped_corner_window_s[1])))
    for _ in range(int(rng.integers(traffic.n_cyclists[0], traffic.n_cyclists[1] + 1))):
        movement = int(rng.choice(CLASS_SPECS[ObjectClass.CYCLIST].movements))
        routes.append(
            _SidewalkRoute(
                layout.cycle_line_m,
                layout.cycle_corner_radius_m,
                layout.cycle_keep_right_m,
                int(rng.integers(_N_APPROACHES)),
                bool(rng.integers(2)),
                movement,
                traffic.cycle_lateral_accel_mps2,
            )
        )
        entry_s = float(
            rng.uniform(
                traffic.cyclist_entry_window_s[0], max(duration_s - traffic.cyclist_entry_window_s[1], traffic.cyclist_entry_window_s[0])
            )
        )
        add(ObjectClass.CYCLIST, _N_VEHICLE_PATHS + len(routes) - 1, entry_s)
    paths, meta = _build_paths(layout, traffic, exit_length_m, routes)

    # Pedestrians start the warm-up where they will reach their crossing (or corner) on time.
    corner_s = layout.side_path_length_m - (layout.curb_m + layout.ped_line_m) - layout.ped_corner_radius_m
    ped_rows = [row for row in rows if row["object_class"] == ObjectClass.PEDESTRIAN]
    for row, arrive in zip(ped_rows, arrive_s, strict=True):
        cross_s = float(meta.cross_start_s[int(row["path"])])
        event_s = cross_s if math.isfinite(cross_s) else corner_s
        travel_m = float(row["desired_speed_mps"]) * (arrive + traffic.warmup_s)
        row["initial_s_m"] = min(max(event_s - travel_m, 0.0), event_s + 25.0)

    int_fields, bool_fields = {"object_class", "path"}, {"on_sidewalk"}
    columns: dict[str, Any] = {
        name: np.asarray(
            [row[name] for row in rows], dtype=np.int64 if name in int_fields else (np.bool_ if name in bool_fields else np.float64)
        )
        for name in _AgentPlan.__dataclass_fields__
    }
    plan = _AgentPlan(**columns)
    return plan, paths, meta
