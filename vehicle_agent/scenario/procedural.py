"""Seeded procedural urban scene: a signalised four-way intersection full of occluders.

This is the built-in default scenario, generated at every launch. A four-way intersection at
the origin joins roads along x and y (right-hand traffic). Each road has one 3.5 m lane per
direction on either side of a painted median, parking lanes at both curbs, sidewalks with a
cycle track, and crosswalks. Near the intersection the median becomes a left-turn bay, so
that left-turners waiting for a gap do not hold up the through traffic behind them. A
two-phase fixed-time signal (N-S, then E-W; green, yellow, all-red) makes traffic queue and
start again; left turns are permissive and yield to oncoming traffic by gap acceptance.

Motion comes from a small microscopic traffic simulation (steps of <= 0.1 s in the recorded
window, 0.2 s in the warm-up before it):

* Vehicles follow lane paths made of straight lines and tangent circular arcs (smooth turns
  and lane shifts) and control their speed with the Intelligent Driver Model (IDM) against
  the most restrictive of: the vehicle ahead on the same lane (arc-length gap, including
  merges into an exit lane), the vehicle ahead in a corridor along the heading (cross
  traffic), pedestrians and cyclists on or stepping onto the vehicle's own path ahead, the
  stop line at yellow/red or while the other axis still clears the box, the left-turn wait
  point while oncoming traffic is near, and a curve speed envelope. A hard cap on each step
  keeps boxes from interpenetrating.
* Pedestrians walk along the sidewalks and cyclists ride the cycle tracks (around corners on
  small arcs); both cross with the parallel traffic's green, starting in the all-red before
  it, only when they can finish before the cross traffic's green and no vehicle is on the
  crosswalk. Turning vehicles yield to them.
* Parked cars, vans, trucks and buses line the curbs; with queues of moving vehicles they
  are the occluders.

Traffic is warmed up before the recorded window so that queues exist at frame 0. The
intelligent vehicles (IVs) are ordinary cars of the simulated traffic, chosen afterwards: one
per approach (round robin beyond four), among the cars that are on their approach at frame 0,
preferring those that cross the whole intersection inside the window. Their exit roads run on
far enough that they never leave the map.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, Scenario
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

SCENARIO_NAME = "builtin:urban"
# Mixed into every seed so that this generator's random stream differs from any other
# consumer of the same run seed ("URBAN" in ASCII).
_SEED_KEY = 0x55_52_42_41_4E

_GREEN, _YELLOW, _RED = 0, 1, 2
_STRAIGHT, _LEFT, _RIGHT = 0, 1, 2
# Approaches are numbered by travel heading pi/2 + k*pi/2: 0 northbound (from the south),
# 1 westbound, 2 southbound, 3 eastbound. Axis 0 = N-S (approaches 0, 2), axis 1 = E-W.
_N_APPROACHES = 4
# Path ids: 3 * approach + movement for the shared vehicle lanes, then one path per
# pedestrian or cyclist (their lateral offset is part of the geometry).
_N_VEHICLE_PATHS = 3 * _N_APPROACHES
_MAX_ATTEMPTS = 3
_TIER_NEVER_ENTERED = 3  # IV preference tiers: 0 best .. 3 never enters the box


@dataclasses.dataclass(frozen=True)
class ClassSpec:
    """Box size and behaviour of one object class (IDM parameters)."""

    size_m: tuple[float, float, float]  # length, width, height
    size_jitter_m: tuple[float, float, float]  # uniform +- variation per dimension
    desired_speed_mps: tuple[float, float]  # uniform range of the IDM desired speed
    max_accel_mps2: float
    comfort_decel_mps2: float
    time_headway_s: float
    min_gap_m: float
    movements: tuple[int, ...]  # allowed ways through the intersection

    def __post_init__(self) -> None:
        if any(j >= s for s, j in zip(self.size_m, self.size_jitter_m, strict=True)):
            raise ValueError("size_jitter_m must be smaller than size_m in every dimension")
        if not 0.0 < self.desired_speed_mps[0] <= self.desired_speed_mps[1]:
            raise ValueError("desired_speed_mps must be an increasing positive range")


CLASS_SPECS: dict[ObjectClass, ClassSpec] = {
    ObjectClass.CAR: ClassSpec((4.5, 1.9, 1.5), (0.3, 0.08, 0.08), (10.5, 13.5), 2.5, 2.5, 1.0, 1.5, (_STRAIGHT, _LEFT, _RIGHT)),
    ObjectClass.VAN: ClassSpec((5.2, 2.0, 2.2), (0.3, 0.06, 0.12), (9.5, 12.5), 2.1, 2.4, 1.1, 1.5, (_STRAIGHT, _LEFT, _RIGHT)),
    ObjectClass.TRUCK: ClassSpec((8.0, 2.5, 3.3), (0.8, 0.05, 0.2), (8.5, 11.0), 1.4, 2.0, 1.3, 2.0, (_STRAIGHT, _RIGHT)),
    ObjectClass.BUS: ClassSpec((12.0, 2.55, 3.2), (0.4, 0.04, 0.1), (8.0, 10.5), 1.3, 2.0, 1.3, 2.0, (_STRAIGHT,)),
    ObjectClass.CYCLIST: ClassSpec((1.8, 0.6, 1.7), (0.1, 0.05, 0.06), (4.2, 5.8), 1.2, 2.0, 1.0, 1.0, (_STRAIGHT, _RIGHT)),
    ObjectClass.PEDESTRIAN: ClassSpec((0.6, 0.6, 1.75), (0.08, 0.08, 0.1), (1.05, 1.55), 1.0, 1.5, 0.5, 0.3, (_STRAIGHT, _LEFT, _RIGHT)),
}


@dataclasses.dataclass(frozen=True)
class UrbanLayout:
    """Geometry; distances are from the origin along a road or from a road's centre line."""

    lane_width_m: float = 3.5
    median_width_m: float = 3.0  # painted; becomes the left-turn bay near the intersection
    parking_width_m: float = 2.8  # room for buses and trucks off the traffic lane
    sidewalk_width_m: float = 4.0
    road_length_m: float = 100.0  # vehicles enter this far out
    despawn_distance_m: float = 95.0  # vehicles leave beyond this
    stop_line_m: float = 12.5  # behind the crosswalk, which continues the sidewalk across the road
    turn_start_m: float = 10.0  # straight and right-turn connectors start/end this far out
    left_radius_m: float = 11.25  # left-turn arc from the bay into the exit lane
    bay_length_m: float = 30.0
    taper_length_m: float = 20.0  # S-shaped shift from the lane into the bay
    left_wait_front_m: float = 0.7  # a waiting left-turner's front stays this far left of the bay centre
    conflict_band_m: tuple[float, float] = (-4.5, 5.5)  # where the oncoming left turn crosses a through lane
    ped_line_m: float = 2.9  # pedestrians walk this far behind the curb, keeping right by ...
    ped_keep_right_m: tuple[float, float] = (0.3, 0.7)  # ... a random amount in this range
    cycle_line_m: float = 1.0  # the (two-way) cycle track runs this far behind the curb
    cycle_keep_right_m: float = 0.45  # cyclists ride this far right of the track's centre
    ped_corner_radius_m: float = 2.0
    cycle_corner_radius_m: float = 2.5
    side_path_length_m: float = 95.0  # sidewalk paths start and end this far out
    parking_start_m: float = 18.0
    parking_end_m: float = 92.0
    path_spacing_m: float = 0.5

    def __post_init__(self) -> None:
        crossing_outer_m = self.curb_m + self.ped_line_m + self.ped_keep_right_m[1] + 0.3  # farthest walker's edge
        if not crossing_outer_m + 0.5 < self.stop_line_m < self.bay_length_m + self.stop_line_m < self.road_length_m - self.taper_length_m:
            raise ValueError("stop line, bay and taper must lie between the crosswalk and the road's far end")
        if not self.lane_center_m < self.turn_start_m < self.stop_line_m:
            raise ValueError("turn_start_m must lie between the lane centre and the stop line")
        if not 0.0 < self.left_start_m < self.stop_line_m:
            raise ValueError("left_radius_m must start the left turn between the centre line and the stop line")
        widest_ped_m = self.ped_keep_right_m[1] + 0.3
        if not self.cycle_line_m + self.cycle_keep_right_m + 0.3 < self.ped_line_m - widest_ped_m and self.ped_line_m + widest_ped_m < self.sidewalk_width_m:
            raise ValueError("the cycle track must run between the curb and the pedestrians, and both on the sidewalk")

    @property
    def lane_center_m(self) -> float:
        return 0.5 * self.median_width_m + 0.5 * self.lane_width_m

    @property
    def curb_m(self) -> float:
        return 0.5 * self.median_width_m + self.lane_width_m + self.parking_width_m

    @property
    def right_radius_m(self) -> float:
        return self.turn_start_m - self.lane_center_m

    @property
    def left_start_m(self) -> float:
        """Distance from the centre at which the left-turn arc leaves the bay."""
        return self.left_radius_m - self.lane_center_m


@dataclasses.dataclass(frozen=True)
class SignalPlan:
    """Two-phase fixed-time signal: each axis gets green, yellow, all-red in turn."""

    green_s: float = 12.0
    yellow_s: float = 3.0
    all_red_s: float = 2.0

    def __post_init__(self) -> None:
        if min(self.green_s, self.yellow_s, self.all_red_s) <= 0.0:
            raise ValueError("signal phase durations must be positive")

    @property
    def half_cycle_s(self) -> float:
        return self.green_s + self.yellow_s + self.all_red_s

    def axis_clock_s(self, t_s: float, first_axis: int, offset_s: float) -> NDArrayFloat:
        """(2,) seconds since each axis's green began; `first_axis` turned green at t = -offset_s."""
        cycle = (t_s + offset_s) % (2.0 * self.half_cycle_s)
        clock = np.empty(2)
        clock[first_axis] = cycle
        clock[1 - first_axis] = (cycle - self.half_cycle_s) % (2.0 * self.half_cycle_s)
        return clock

    def axis_states(self, clock_s: NDArrayFloat) -> NDArrayInt:
        """(2,) light state per axis (green / yellow / red) from `axis_clock_s`."""
        return np.where(clock_s < self.green_s, _GREEN, np.where(clock_s < self.green_s + self.yellow_s, _YELLOW, _RED))


@dataclasses.dataclass(frozen=True)
class TrafficConfig:
    """Demand and behaviour of the simulated traffic."""

    warmup_s: float = 30.0
    max_step_s: float = 0.1
    warmup_step_s: float = 0.2  # coarser steps while nothing is recorded
    mean_headway_s: tuple[float, float] = (7.0, 10.0)  # per-approach mean inter-arrival time range
    min_headway_s: float = 2.0
    last_spawn_before_end_s: float = 4.0
    driving_mix: tuple[tuple[ObjectClass, float], ...] = (
        (ObjectClass.CAR, 0.74),
        (ObjectClass.VAN, 0.16),
        (ObjectClass.TRUCK, 0.05),
        (ObjectClass.BUS, 0.05),
    )
    parked_mix: tuple[tuple[ObjectClass, float], ...] = (
        (ObjectClass.CAR, 0.45),
        (ObjectClass.VAN, 0.30),
        (ObjectClass.TRUCK, 0.17),
        (ObjectClass.BUS, 0.08),
    )
    parking_occupancy: float = 0.35
    movement_probs: tuple[float, float, float] = (0.6, 0.15, 0.25)  # straight, left, right
    n_pedestrians: tuple[int, int] = (18, 26)  # inclusive range
    ped_crossing_prob: float = 0.5
    n_cyclists: tuple[int, int] = (4, 7)
    # Arrival windows as (seconds from t = 0, seconds before the window's end): pedestrians reach
    # their corner, cyclists enter their track (95 m out) in these.
    ped_corner_window_s: tuple[float, float] = (-8.0, 3.0)
    cyclist_entry_window_s: tuple[float, float] = (-25.0, 10.0)
    left_gap_s: float = 5.0  # oncoming vehicles closer than this in time block a left turn
    lateral_accel_mps2: float = 2.2  # sets the curve speed sqrt(a * R) of vehicles
    cycle_lateral_accel_mps2: float = 1.5
    curve_decel_mps2: float = 2.0  # braking ahead of a curve
    hard_decel_mps2: float = 8.0
    yellow_decel_mps2: float = 3.5  # a vehicle that cannot stop with this runs the yellow
    corridor_range_m: float = 40.0
    corridor_margin_m: float = 0.3
    max_heading_diff_rad: float = 2.0 * math.pi / 3.0  # vehicles further off are oncoming, not ahead
    side_clearance_m: float = 0.45  # vehicles keep this far (plus half their width) from people ...
    side_lookahead_s: float = 0.8  # ... and from where a walker or cyclist will be this much later
    side_check_points: int = 20
    side_check_spacing_m: float = 1.0
    crossing_lookahead_s: float = 3.0  # people do not step out in front of a vehicle this close in time
    crossing_clearance_m: float = 0.9
    min_spawn_gap_m: float = 4.0
    min_valid_s: float = 1.0  # shorter-lived agents are dropped from the scenario
    signal_offset_s: tuple[float, float] = (3.0, 7.0)  # how long the first axis has been green at t = 0
    iv_min_approach_m: float = 10.0  # IVs preferably start at least this far before the stop line
    # Cars entering every approach at these times ensure cars that can serve as IVs (on their
    # approach at frame 0, through the box inside the window).
    iv_candidate_arrivals_s: tuple[tuple[float, float], ...] = ((-22.0, -16.0), (-14.0, -8.0), (-6.0, -2.0))
    bus_line_arrival_s: tuple[float, float] = (-20.0, 0.0)  # one scheduled bus drives through every scene

    def __post_init__(self) -> None:
        for name in ("driving_mix", "parked_mix"):
            total = sum(p for _, p in getattr(self, name))
            if not math.isclose(total, 1.0, abs_tol=1e-9):
                raise ValueError(f"{name} probabilities must sum to 1, got {total}")
        if not math.isclose(sum(self.movement_probs), 1.0, abs_tol=1e-9):
            raise ValueError("movement_probs must sum to 1")


DEFAULT_LAYOUT = UrbanLayout()
DEFAULT_SIGNALS = SignalPlan()
DEFAULT_TRAFFIC = TrafficConfig()


def generate_urban(
    seed: int,
    duration_s: float = 25.0,
    frame_rate_hz: float = 10.0,
    n_ivs: int = 4,
    start_time_ns: int = 1_700_000_000 * NS_PER_S,
) -> Scenario:
    """Generate the built-in urban intersection scenario, deterministically for `seed`.

    Args:
        seed: non-negative run seed; different seeds give different traffic.
        duration_s: length of the recorded window; frames at 0, 1/rate, ..., duration.
        frame_rate_hz: frame rate of the timeline.
        n_ivs: number of intelligent vehicles (cars), one per approach, round robin beyond 4.
        start_time_ns: GPS time of the first frame.

    Returns:
        A `Scenario` named "builtin:urban" whose IVs (ids 0 .. n_ivs-1) are valid in every frame.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not duration_s > 0.0:
        raise ValueError(f"duration_s must be positive, got {duration_s}")
    if not frame_rate_hz > 0.0:
        raise ValueError(f"frame_rate_hz must be positive, got {frame_rate_hz}")
    if not 1 <= n_ivs <= 2 * _N_APPROACHES:
        raise ValueError(f"n_ivs must be between 1 and {2 * _N_APPROACHES}, got {n_ivs}")
    n_frames = int(math.floor(duration_s * frame_rate_hz + 1e-9)) + 1
    if n_frames < 2:
        raise ValueError(f"duration_s * frame_rate_hz must give at least two frames, got {duration_s} s at {frame_rate_hz} Hz")
    layout, signals, traffic = DEFAULT_LAYOUT, DEFAULT_SIGNALS, DEFAULT_TRAFFIC
    best: tuple[int, np.random.Generator, _Track, NDArrayInt] | None = None
    # Rarely a jam keeps every car of some approach out of the box: then draw the traffic anew
    # (deterministically) and keep the attempt whose IVs fare best. Only worth it when the
    # window is long enough for every approach to get its green.
    attempts = _MAX_ATTEMPTS if duration_s >= signals.half_cycle_s + 5.0 else 1
    for attempt in range(attempts):
        entropy = [int(seed), _SEED_KEY] + ([attempt] if attempt else [])
        rng = np.random.default_rng(np.random.SeedSequence(entropy))
        sim = _UrbanSimulation(rng, duration_s, frame_rate_hz, n_frames, layout, signals, traffic)
        track = sim.run()
        iv_index, worst_tier = _select_ivs(rng, track, n_ivs, sim.meta, layout, traffic)
        if best is None or worst_tier < best[0]:
            best = (worst_tier, rng, track, iv_index)
        if worst_tier < _TIER_NEVER_ENTERED:
            break
    assert best is not None
    _, rng, track, iv_index = best
    parked = _place_parked(rng, layout, traffic)
    return _assemble(track, iv_index, parked, frame_rate_hz, start_time_ns, traffic)


# --- paths ------------------------------------------------------------------------------------


def _sample_path(start_xy: tuple[float, float], heading_rad: float, pieces: list[tuple[float, float]], spacing_m: float) -> tuple[NDArrayFloat, ...]:
    """Sample a path of constant-curvature pieces (length_m, curvature_1pm), turtle style.

    Returns (S,) arc length, x, y, heading (continuous, not wrapped) and curvature.
    """
    s_parts, x_parts, y_parts = [np.zeros(1)], [np.array([start_xy[0]])], [np.array([start_xy[1]])]
    h_parts, k_parts = [np.array([heading_rad])], [np.array([pieces[0][1]])]
    x0, y0, h0, s0 = start_xy[0], start_xy[1], heading_rad, 0.0
    for length, kappa in pieces:
        u = np.linspace(0.0, length, max(1, math.ceil(length / spacing_m)) + 1)[1:]
        heading = h0 + kappa * u
        if kappa == 0.0:
            x, y = x0 + u * math.cos(h0), y0 + u * math.sin(h0)
        else:
            x = x0 + (np.sin(heading) - math.sin(h0)) / kappa
            y = y0 - (np.cos(heading) - math.cos(h0)) / kappa
        s_parts.append(s0 + u)
        x_parts.append(x)
        y_parts.append(y)
        h_parts.append(heading)
        k_parts.append(np.full(u.size, kappa))
        x0, y0, h0, s0 = float(x[-1]), float(y[-1]), float(heading[-1]), s0 + length
    return tuple(np.concatenate(parts) for parts in (s_parts, x_parts, y_parts, h_parts, k_parts))


def _transform(start_xy: tuple[float, float], heading_rad: float, pieces: list[tuple[float, float]], quarter_turns: int, mirror: bool) -> tuple[tuple[float, float], float, list[tuple[float, float]]]:
    """Mirror (x -> -x) then rotate a turtle path description by `quarter_turns` * 90 degrees."""
    x, y = start_xy
    if mirror:
        x, heading_rad, pieces = -x, math.pi - heading_rad, [(length, -kappa) for length, kappa in pieces]
    angle = quarter_turns * 0.5 * math.pi
    c, s = round(math.cos(angle)), round(math.sin(angle))
    return (c * x - s * y, s * x + c * y), heading_rad + angle, pieces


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
        return cls(np.array(starts), np.array(lengths), *columns, np.concatenate(limits))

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


def _vehicle_routes(layout: UrbanLayout, traffic: TrafficConfig, exit_length_m: float) -> tuple[list[tuple[NDArrayFloat, ...]], list[NDArrayFloat], list[dict[str, object]]]:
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
    samples, limits, rows = [], [], []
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
    s, x, y, h, kappa = _sample_path(*_transform((c + d, -far), 0.5 * math.pi, pieces, route.quarter_turns, route.mirror), layout.path_spacing_m)
    row: dict[str, object] = {name: math.inf for name in _RouteMeta.__dataclass_fields__}
    row.update({"approach": -1, "movement": route.movement, "exit_dir": -1, "cross_axis": -1, "despawn_s": float(s[-1]), "cross_a_xy": (0.0, 0.0), "cross_b_xy": (0.0, 0.0)})
    on_road = (np.abs(x) < layout.curb_m) | (np.abs(y) < layout.curb_m)
    if on_road.any():
        first, last = int(np.argmax(on_road)), int(on_road.size - 1 - np.argmax(on_road[::-1]))
        row["cross_start_s"], row["cross_end_s"] = float(s[first]), float(s[last])
        # Walking along x crosses a N-S arm, in parallel with the E-W traffic (axis 1).
        row["cross_axis"] = 1 if abs(math.cos(h[(first + last) // 2])) > 0.7 else 0
        row["cross_a_xy"], row["cross_b_xy"] = (float(x[first]), float(y[first])), (float(x[last]), float(y[last]))
    return (s, x, y, h), _curve_speed_limit(s, kappa, route.lateral_accel_mps2, 1.0), row


def _build_paths(layout: UrbanLayout, traffic: TrafficConfig, exit_length_m: float, sidewalk_routes: list[_SidewalkRoute]) -> tuple[_PathTable, _RouteMeta]:
    """The shared vehicle lanes (ids 0 .. 11), then one path per sidewalk route, and their attributes."""
    samples, limits, rows = _vehicle_routes(layout, traffic, exit_length_m)
    for route in sidewalk_routes:
        path, limit, row = _sidewalk_path(layout, route)
        samples.append(path)
        limits.append(limit)
        rows.append(row)
    arrays = {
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


def _pick(rng: np.random.Generator, mix: tuple[tuple[ObjectClass, float], ...]) -> ObjectClass:
    classes, probs = zip(*mix, strict=True)
    return classes[int(rng.choice(len(classes), p=np.asarray(probs)))]


def _plan_agents(rng: np.random.Generator, duration_s: float, exit_length_m: float, layout: UrbanLayout, traffic: TrafficConfig) -> tuple[_AgentPlan, _PathTable, _RouteMeta]:
    """Vehicles arriving at each approach (Poisson, over warm-up and window), pedestrians on
    the sidewalks from the start, cyclists entering the cycle tracks; and the paths they use."""
    rows: list[dict[str, object]] = []

    def add(cls: ObjectClass, path: int, spawn_s: float) -> None:
        spec = CLASS_SPECS[cls]
        rows.append(
            {
                "object_class": int(cls),
                "size_m": np.asarray(spec.size_m) + rng.uniform(-1.0, 1.0, 3) * np.asarray(spec.size_jitter_m),
                "desired_speed_mps": float(rng.uniform(*spec.desired_speed_mps)),
                "max_accel_mps2": spec.max_accel_mps2,
                "comfort_decel_mps2": spec.comfort_decel_mps2,
                "time_headway_s": spec.time_headway_s,
                "min_gap_m": spec.min_gap_m,
                "path": path,
                "spawn_time_s": spawn_s,
                "initial_s_m": 0.0,
                "on_sidewalk": cls in (ObjectClass.PEDESTRIAN, ObjectClass.CYCLIST),
            }
        )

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
        routes.append(_SidewalkRoute(layout.ped_line_m, layout.ped_corner_radius_m, offset, int(rng.integers(_N_APPROACHES)), bool(rng.integers(2)), movement, math.inf))
        add(ObjectClass.PEDESTRIAN, _N_VEHICLE_PATHS + len(routes) - 1, -traffic.warmup_s)
        arrive_s.append(float(rng.uniform(traffic.ped_corner_window_s[0], duration_s - traffic.ped_corner_window_s[1])))
    for _ in range(int(rng.integers(traffic.n_cyclists[0], traffic.n_cyclists[1] + 1))):
        movement = int(rng.choice(CLASS_SPECS[ObjectClass.CYCLIST].movements))
        routes.append(_SidewalkRoute(layout.cycle_line_m, layout.cycle_corner_radius_m, layout.cycle_keep_right_m, int(rng.integers(_N_APPROACHES)), bool(rng.integers(2)), movement, traffic.cycle_lateral_accel_mps2))
        entry_s = float(rng.uniform(traffic.cyclist_entry_window_s[0], max(duration_s - traffic.cyclist_entry_window_s[1], traffic.cyclist_entry_window_s[0])))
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
    plan = _AgentPlan(
        **{
            name: np.asarray([row[name] for row in rows], dtype=np.int64 if name in int_fields else (np.bool_ if name in bool_fields else np.float64))
            for name in _AgentPlan.__dataclass_fields__
        }
    )
    return plan, paths, meta


# --- simulation -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Track:
    """Recorded simulation: (T, A) poses, arc lengths and validity of the planned agents."""

    plan: _AgentPlan
    x_m: NDArrayFloat
    y_m: NDArrayFloat
    yaw_rad: NDArrayFloat
    s_m: NDArrayFloat
    valid: NDArrayBool
    iv_candidate: NDArrayBool  # (A,) cars kept on the map until the IVs are chosen


def _wrap(angle_rad: NDArrayFloat) -> NDArrayFloat:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def _idm_ratio(v: NDArrayFloat, v_lead: NDArrayFloat, gap_m: NDArrayFloat, headway_s: NDArrayFloat, min_gap_m: NDArrayFloat, sqrt_ab: NDArrayFloat) -> NDArrayFloat:
    """IDM interaction term s*/s (broadcasting); its square is subtracted from the free-road term."""
    s_star = min_gap_m + np.maximum(0.0, v * headway_s + v * (v - v_lead) / (2.0 * sqrt_ab))
    return s_star / np.maximum(gap_m, 0.05)


def _idm_accel(v: NDArrayFloat, v0: NDArrayFloat, ratio: NDArrayFloat, a_max: NDArrayFloat, hard_decel_mps2: float) -> NDArrayFloat:
    return np.clip(a_max * (1.0 - (v / v0) ** 4 - ratio**2), -hard_decel_mps2, a_max)


class _UrbanSimulation:
    """The time-stepped traffic simulation; `run` returns the recorded window."""

    def __init__(self, rng: np.random.Generator, duration_s: float, frame_rate_hz: float, n_frames: int, layout: UrbanLayout, signals: SignalPlan, traffic: TrafficConfig) -> None:
        self.layout, self.signals, self.traffic = layout, signals, traffic
        frame_dt_s = 1.0 / frame_rate_hz
        self.substeps = max(1, math.ceil(frame_dt_s / traffic.max_step_s - 1e-9))
        self.n_frames = n_frames
        self.warm_steps = max(1, math.ceil(traffic.warmup_s / traffic.warmup_step_s - 1e-9))
        # (n_steps,) simulation times: the warm-up, then substeps of the recorded frames.
        self.times_s = np.concatenate(
            [
                -traffic.warmup_s + np.arange(self.warm_steps) * (traffic.warmup_s / self.warm_steps),
                np.arange((n_frames - 1) * self.substeps + 1) * (frame_dt_s / self.substeps),
            ]
        )
        # IV candidates never leave the map: exit lanes run on beyond any distance they can cover.
        exit_length_m = layout.despawn_distance_m + 15.0 * duration_s + 50.0
        self.first_axis = int(rng.integers(2))
        self.signal_offset_s = float(rng.uniform(*traffic.signal_offset_s))
        self.plan, self.paths, self.meta = _plan_agents(rng, duration_s, exit_length_m, layout, traffic)

    def run(self) -> _Track:
        plan, meta = self.plan, self.meta
        n_agents = plan.path.size
        s = plan.initial_s_m.copy()
        v = np.zeros(n_agents)
        status = np.zeros(n_agents, dtype=np.int8)  # 0 not yet spawned, 1 active, 2 gone
        lead_gap = np.full(n_agents, np.inf)  # last step's gap to the nearest leader
        approach = meta.approach[plan.path]
        queues = []
        for k in range(_N_APPROACHES):
            members = np.flatnonzero((approach == k) & ~plan.on_sidewalk)
            queues.append(list(members[np.argsort(plan.spawn_time_s[members], kind="stable")]))
        sidewalk_spawns = np.flatnonzero(plan.on_sidewalk)

        shape = (self.n_frames, n_agents)
        rec_x, rec_y, rec_yaw, rec_s = np.zeros(shape), np.zeros(shape), np.zeros(shape), np.zeros(shape)
        rec_valid = np.zeros(shape, dtype=np.bool_)
        # Cars still before their stop line at t = 0 may become IVs; they stay on the map until
        # the IVs are chosen after the run, then the others are cut at the far end of the road.
        candidate = np.zeros(n_agents, dtype=np.bool_)

        n_steps = self.times_s.size
        for step in range(n_steps):
            t_s = float(self.times_s[step])
            due = plan.spawn_time_s[sidewalk_spawns] <= t_s + 1e-9
            status[sidewalk_spawns[due & (status[sidewalk_spawns] == 0)]] = 1
            self._spawn_vehicles(t_s, queues, status, s, v)
            act = np.flatnonzero(status == 1)
            x, y, heading, v_limit = self.paths.lookup(plan.path[act], s[act])
            rel_step = step - self.warm_steps
            if rel_step == 0:
                front = s[act] + 0.5 * plan.size_m[act, 0]
                candidate[act] = (plan.object_class[act] == ObjectClass.CAR) & (front < meta.stop_s[plan.path[act]])
            if rel_step >= 0 and rel_step % self.substeps == 0:
                frame = rel_step // self.substeps
                rec_x[frame, act], rec_y[frame, act], rec_yaw[frame, act] = x, y, _wrap(heading)
                rec_s[frame, act] = s[act]
                rec_valid[frame, act] = True
            if step == n_steps - 1:
                break
            dt = float(self.times_s[step + 1]) - t_s

            clock = self.signals.axis_clock_s(t_s, self.first_axis, self.signal_offset_s)
            states = self.signals.axis_states(clock)
            accel = np.zeros(act.size)
            gap_min = np.full(act.size, np.inf)
            road = ~plan.on_sidewalk[act]
            if road.any():
                accel[road], gap_min[road], lead_gap[act[road]] = self._control_vehicles(act, road, x, y, heading, v_limit, s, v, lead_gap, states)
            if (~road).any():
                accel[~road], gap_min[~road] = self._control_sidewalk(act, road, x, y, heading, v_limit, s, v, clock)

            # Ballistic update; the cap on the step keeps boxes from interpenetrating.
            v_act = v[act]
            v_new = v_act + accel * dt
            ds = np.where(v_new < 0.0, v_act**2 / (2.0 * np.maximum(-accel, 1e-9)), 0.5 * (v_act + v_new) * dt)
            v_new = np.maximum(v_new, 0.0)
            cap = np.maximum(gap_min - 0.25, 0.0)
            v_new = np.where(ds > cap, np.minimum(v_new, cap / dt), v_new)
            ds = np.minimum(ds, cap)
            s[act] += ds
            v[act] = v_new

            gone = ~candidate[act] & (s[act] > meta.despawn_s[plan.path[act]])  # left the map
            status[act[gone]] = 2
            np.minimum(s, self.paths.length_m[plan.path], out=s)

        return _Track(plan, rec_x, rec_y, rec_yaw, rec_s, rec_valid, candidate)

    def _spawn_vehicles(self, t_s: float, queues: list[list[int]], status: NDArrayInt, s: NDArrayFloat, v: NDArrayFloat) -> None:
        """Enter each approach's next vehicle at the road's far end once it is due and there is room."""
        plan = self.plan
        active = np.flatnonzero(status == 1)
        for k, queue in enumerate(queues):
            if not queue or plan.spawn_time_s[queue[0]] > t_s + 1e-9:
                continue
            j = queue[0]
            on_road = active[self.meta.approach[plan.path[active]] == k]
            gap_m, lead_v = math.inf, math.inf
            if on_road.size:
                last = on_road[np.argmin(s[on_road])]
                gap_m = s[last] - 0.5 * plan.size_m[last, 0] - 0.5 * plan.size_m[j, 0]
                lead_v = v[last]
            if gap_m < self.traffic.min_spawn_gap_m:
                continue
            safe_v = max(0.0, (gap_m - plan.min_gap_m[j]) / plan.time_headway_s[j])
            v[j] = min(plan.desired_speed_mps[j], safe_v, lead_v + 1.0)
            s[j] = 0.0
            status[j] = 1
            queue.pop(0)

    def _control_vehicles(
        self,
        act: NDArrayInt,
        road: NDArrayBool,
        x: NDArrayFloat,
        y: NDArrayFloat,
        heading: NDArrayFloat,
        v_limit: NDArrayFloat,
        s: NDArrayFloat,
        v: NDArrayFloat,
        lead_gap: NDArrayFloat,
        states: NDArrayInt,
    ) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """IDM acceleration, hard gap and leader gap of the active road vehicles, each (M,)."""
        plan, meta, traffic = self.plan, self.meta, self.traffic
        idx = act[road]
        path = plan.path[idx]
        k, movement = meta.approach[path], meta.movement[path]
        axis = k % 2
        sm, vm = s[idx], v[idx]
        lm, wm = plan.size_m[idx, 0], plan.size_m[idx, 1]
        a_max = plan.max_accel_mps2[idx]
        hw, s0, sab = plan.time_headway_s[idx], plan.min_gap_m[idx], np.sqrt(a_max * plan.comfort_decel_mps2[idx])
        cx, cy, ch = x[road], y[road], heading[road]
        front = sm + 0.5 * lm
        dist_stop = meta.stop_s[path] - front

        # Stop line: at yellow/red (if the vehicle can still stop comfortably), at green while
        # vehicles of the other axis are still clearing the box, and for a left-turner while the
        # one ahead of it is still waiting inside the box (one at a time into the box).
        box_m = self.layout.turn_start_m + 1.0
        inside = (dist_stop < 0.0) & (np.abs(cx) < box_m) & (np.abs(cy) < box_m)
        occupied = np.array([np.any(inside & (axis == a)) for a in (0, 1)])
        waiting = (movement == _LEFT) & (front <= meta.wait_front_s[path] + 0.3)
        waiting_in_box = waiting & (dist_stop < 0.0)
        left_ahead_in_box = np.any((k[:, None] == k[None, :]) & waiting_in_box[None, :] & (sm[None, :] > sm[:, None]), axis=1)
        can_stop = dist_stop >= vm**2 / (2.0 * traffic.yellow_decel_mps2) - 0.5
        hold = (states[axis] != _GREEN) | occupied[1 - axis] | ((movement == _LEFT) & left_ahead_in_box)
        stop_active = (dist_stop > -0.3) & can_stop & hold
        gap_stop = np.where(stop_active, dist_stop, np.inf)

        # Permissive left turn: wait while an oncoming straight/right vehicle is in the conflict
        # area or would reach it within the critical gap (accelerating freely if nothing holds it).
        oncoming = (k[None, :] == (k[:, None] + 2) % 4) & (movement[None, :] != _LEFT) & waiting[:, None]
        not_cleared = sm <= meta.clear_s[path] + 0.5 * lm
        to_conflict = np.maximum(meta.conflict_s[path] - front, 0.0)
        free = lead_gap[idx] > 8.0
        arrival_s = np.where(free, (np.sqrt(vm**2 + 2.0 * a_max * to_conflict) - vm) / a_max, to_conflict / np.maximum(vm, 0.1))
        threat = not_cleared & ((to_conflict <= 0.0) | (~stop_active & (arrival_s < traffic.left_gap_s)))
        must_wait = np.any(oncoming & threat[None, :], axis=1)
        gap_wait = np.where(must_wait, meta.wait_front_s[path] - front, np.inf)

        # Lane followers: same approach until the two paths diverge, or same exit lane once both
        # are on their connectors (a zipper merge).
        half_sum = 0.5 * (lm[:, None] + lm[None, :])
        same_path = path[:, None] == path[None, :]
        diverge = np.minimum(meta.diverge_s[path][:, None], meta.diverge_s[path][None, :])
        lane_a = (k[:, None] == k[None, :]) & (sm[None, :] > sm[:, None]) & (same_path | ((sm - 0.5 * lm)[None, :] < diverge + 1.0))
        exit_e = sm - meta.merge_s[path]
        zone = exit_e > -meta.connector_m[path] - 0.5 * lm
        exit_dir = meta.exit_dir[path]
        lane_b = (exit_dir[:, None] == exit_dir[None, :]) & zone[:, None] & zone[None, :] & (exit_e[None, :] > exit_e[:, None])
        gap_lane = np.minimum(
            np.where(lane_a, sm[None, :] - sm[:, None] - half_sum, np.inf),
            np.where(lane_b, exit_e[None, :] - exit_e[:, None] - half_sum, np.inf),
        )
        np.fill_diagonal(gap_lane, np.inf)

        # Corridor along the heading against the other vehicles' boxes (cross traffic, lane shifts):
        # box j's centre and half extents in i's frame.
        cos_h, sin_h = np.cos(ch)[:, None], np.sin(ch)[:, None]
        dx, dy = cx[None, :] - cx[:, None], cy[None, :] - cy[:, None]
        lon, lat = dx * cos_h + dy * sin_h, -dx * sin_h + dy * cos_h  # (M, M)
        dh = _wrap(ch[None, :] - ch[:, None])
        c_dh, s_dh = np.abs(np.cos(dh)), np.abs(np.sin(dh))
        lon_ext = 0.5 * (c_dh * lm[None, :] + s_dh * wm[None, :])
        lat_ext = 0.5 * (s_dh * lm[None, :] + c_dh * wm[None, :])
        half = 0.5 * wm[:, None] + traffic.corridor_margin_m + lat_ext
        gap_corr = lon - lon_ext - 0.5 * lm[:, None]
        hit = (lon > 0.0) & (np.abs(lat) < half) & (gap_corr < traffic.corridor_range_m)
        hit &= np.abs(dh) < traffic.max_heading_diff_rad
        # Opposing left turns pass each other by construction of the arcs.
        hit &= ~((movement == _LEFT)[:, None] & (movement == _LEFT)[None, :] & (k[None, :] == (k[:, None] + 2) % 4))
        np.fill_diagonal(hit, False)
        gap_corr = np.where(hit, gap_corr, np.inf)
        v_corr = np.maximum(vm[None, :] * np.cos(dh), 0.0)

        gap_side = self._sidewalk_user_gaps(act, road, x, y, heading, v, path, sm, lm, wm)
        # Virtual obstacles (stop line, wait point) sit s0 beyond the line, so vehicles stop at it.
        gap_virtual = np.minimum(gap_stop, gap_wait)
        ratio = np.maximum.reduce(
            [
                _idm_ratio(vm[:, None], vm[None, :], gap_lane, hw[:, None], s0[:, None], sab[:, None]).max(axis=1),
                _idm_ratio(vm[:, None], v_corr, gap_corr, hw[:, None], s0[:, None], sab[:, None]).max(axis=1),
                _idm_ratio(vm, 0.0, np.minimum(gap_virtual + s0, gap_side), hw, s0, sab),
            ]
        )
        v0 = np.maximum(np.minimum(plan.desired_speed_mps[idx], v_limit[road]), 0.5)
        accel = _idm_accel(vm, v0, ratio, a_max, traffic.hard_decel_mps2)
        leader = np.minimum.reduce([gap_lane.min(axis=1), gap_corr.min(axis=1), gap_side])
        return accel, np.minimum(leader, gap_virtual + 0.25), leader

    def _sidewalk_user_gaps(self, act: NDArrayInt, road: NDArrayBool, x: NDArrayFloat, y: NDArrayFloat, heading: NDArrayFloat, v: NDArrayFloat, path: NDArrayInt, sm: NDArrayFloat, lm: NDArrayFloat, wm: NDArrayFloat) -> NDArrayFloat:
        """(M,) distance from each vehicle's front to the first pedestrian or cyclist on, or about
        to step onto, its path ahead.

        Checked against points on the vehicle's own path (a straight corridor would look across
        the crosswalk while turning), for each person's position now and a moment later.
        """
        traffic, layout = self.traffic, self.layout
        px, py, ph = x[~road], y[~road], heading[~road]
        near_road = (np.abs(px) < layout.curb_m + 1.5) | (np.abs(py) < layout.curb_m + 1.5)
        if not near_road.any():
            return np.full(sm.size, np.inf)
        px, py, ph = px[near_road], py[near_road], ph[near_road]
        ahead_s = v[act[~road]][near_road] * traffic.side_lookahead_s
        qx = np.concatenate([px, px + ahead_s * np.cos(ph)])
        qy = np.concatenate([py, py + ahead_s * np.sin(ph)])
        ahead_m = np.arange(1, traffic.side_check_points + 1) * traffic.side_check_spacing_m  # (K,)
        probe_s = (sm + 0.5 * lm)[:, None] + ahead_m[None, :]
        sx, sy, *_ = self.paths.lookup(np.repeat(path, ahead_m.size), probe_s.ravel())
        d2 = (qx[None, :] - sx[:, None]) ** 2 + (qy[None, :] - sy[:, None]) ** 2  # (M * K, 2Q)
        radius = np.repeat(0.5 * wm + traffic.side_clearance_m, ahead_m.size)
        blocked = np.any(d2 < radius[:, None] ** 2, axis=1).reshape(sm.size, ahead_m.size)
        return np.where(blocked.any(axis=1), ahead_m[np.argmax(blocked, axis=1)] - traffic.side_check_spacing_m, np.inf)

    @staticmethod
    def _sidewalk_leader_gaps(x: NDArrayFloat, y: NDArrayFloat, heading: NDArrayFloat, length: NDArrayFloat, width: NDArrayFloat) -> NDArrayFloat:
        """(Q, Q) gap from each walker/cyclist to those ahead of it, going the same way, in its lane."""
        dx, dy = x[None, :] - x[:, None], y[None, :] - y[:, None]
        cos_h, sin_h = np.cos(heading)[:, None], np.sin(heading)[:, None]
        lon, lat = dx * cos_h + dy * sin_h, -dx * sin_h + dy * cos_h
        same_way = np.cos(heading[None, :] - heading[:, None]) > 0.7
        ahead = same_way & (lon > 0.0) & (np.abs(lat) < 0.5 * (width[:, None] + width[None, :]) + 0.1) & (lon < 15.0)
        return np.where(ahead, lon - 0.5 * (length[:, None] + length[None, :]), np.inf)

    def _crosswalk_busy(self, vehicles: NDArrayInt, s: NDArrayFloat, v: NDArrayFloat, a_xy: NDArrayFloat, b_xy: NDArrayFloat) -> NDArrayBool:
        """(C,) whether a vehicle box (a capsule of three discs) is within reach of each (C, 2)
        crosswalk segment a-b now or during the next seconds, driving on at its speed."""
        plan, traffic = self.plan, self.traffic
        horizon_s = np.linspace(0.0, traffic.crossing_lookahead_s, 5)
        path = np.repeat(plan.path[vehicles], horizon_s.size)
        future_s = (s[vehicles][:, None] + v[vehicles][:, None] * horizon_s[None, :]).ravel()
        cx, cy, h, _ = self.paths.lookup(path, future_s)
        length = np.repeat(plan.size_m[vehicles, 0], horizon_s.size)
        half_w = np.repeat(0.5 * plan.size_m[vehicles, 1], horizon_s.size)
        reach = (0.5 * length - half_w)[:, None] * np.array([-1.0, 0.0, 1.0])[None, :]  # (P, 3) disc centres
        px = (cx[:, None] + reach * np.cos(h)[:, None]).ravel()
        py = (cy[:, None] + reach * np.sin(h)[:, None]).ravel()
        radius = np.repeat(half_w + traffic.crossing_clearance_m, 3)
        ab = b_xy - a_xy  # (C, 2)
        rel_x, rel_y = px[None, :] - a_xy[:, :1], py[None, :] - a_xy[:, 1:]
        u = np.clip((rel_x * ab[:, :1] + rel_y * ab[:, 1:]) / np.sum(ab**2, axis=1, keepdims=True), 0.0, 1.0)
        dist = np.hypot(rel_x - u * ab[:, :1], rel_y - u * ab[:, 1:])  # (C, discs)
        return np.any(dist < radius[None, :], axis=1)

    def _control_sidewalk(self, act: NDArrayInt, road: NDArrayBool, x: NDArrayFloat, y: NDArrayFloat, heading: NDArrayFloat, v_limit: NDArrayFloat, s: NDArrayFloat, v: NDArrayFloat, clock: NDArrayFloat) -> tuple[NDArrayFloat, NDArrayFloat]:
        """Pedestrians and cyclists keep their speed, and wait at the curb unless they may cross now. (Q,) each."""
        plan, meta, signals = self.plan, self.meta, self.signals
        idx = act[~road]
        path = plan.path[idx]
        front = s[idx] + 0.5 * plan.size_m[idx, 0]
        crosses = np.isfinite(meta.cross_start_s[path])
        gate_s = np.where(crosses, meta.cross_start_s[path] - 0.6, np.inf)
        before_gate = crosses & (front < gate_s + 0.2)
        axis = np.maximum(meta.cross_axis[path], 0)
        cross_time_s = np.where(crosses, meta.cross_end_s[path] - np.where(crosses, meta.cross_start_s[path], 0.0), 0.0) / plan.desired_speed_mps[idx]
        # Cross from the all-red before the parallel green (a leading interval gets people off the
        # turning vehicles' exit lanes sooner) until that green ends, and only if the crossing
        # ends before the cross traffic's green.
        since_green_s = clock[axis]
        since_green_s = np.where(since_green_s >= 2.0 * signals.half_cycle_s - signals.all_red_s, since_green_s - 2.0 * signals.half_cycle_s, since_green_s)
        allowed = (since_green_s <= signals.green_s) & (since_green_s + cross_time_s <= signals.half_cycle_s - 0.5)
        deciding = before_gate & allowed & (gate_s - front < 3.0)
        if deciding.any() and road.any():
            # ... and only if no vehicle is on the crosswalk or about to be.
            occupied = self._crosswalk_busy(act[road], s, v, meta.cross_a_xy[path[deciding]], meta.cross_b_xy[path[deciding]])
            allowed[np.flatnonzero(deciding)[occupied]] = False
        gap = np.where(before_gate & ~allowed, gate_s - front, np.inf)
        vq, s0, a_max = v[idx], plan.min_gap_m[idx], plan.max_accel_mps2[idx]
        sab, hw = np.sqrt(a_max * plan.comfort_decel_mps2[idx]), plan.time_headway_s[idx]
        # Follow whoever is ahead in the same direction close enough beside one's line to collide.
        gap_lead = self._sidewalk_leader_gaps(x[~road], y[~road], heading[~road], plan.size_m[idx, 0], plan.size_m[idx, 1])
        ratio = np.maximum(
            _idm_ratio(vq, 0.0, gap + s0, hw, s0, sab),
            _idm_ratio(vq[:, None], vq[None, :], gap_lead, hw[:, None], s0[:, None], sab[:, None]).max(axis=1),
        )
        v0 = np.maximum(np.minimum(plan.desired_speed_mps[idx], v_limit[~road]), 0.3)
        return _idm_accel(vq, v0, ratio, a_max, self.traffic.hard_decel_mps2), np.minimum(gap + 0.25, gap_lead.min(axis=1))


# --- intelligent vehicles ---------------------------------------------------------------------


def _select_ivs(rng: np.random.Generator, track: _Track, n_ivs: int, meta: _RouteMeta, layout: UrbanLayout, traffic: TrafficConfig) -> tuple[NDArrayInt, int]:
    """Pick `n_ivs` candidate cars as IVs, one per approach in a random order (round robin).

    Preferred, in tiers: cars that cross the whole box inside the window and start at least
    `iv_min_approach_m` before the stop line; then cars that cross it; then cars that at least
    enter it; then those that get furthest. The other candidates are cut at the far end of
    their road like every other vehicle (this edits `track.valid` in place).

    Returns:
        (n_ivs,) agent indices into the track, and the worst tier among them.
    """
    cand = np.flatnonzero(track.iv_candidate)
    if cand.size < n_ivs:
        raise RuntimeError(f"only {cand.size} cars can serve as IVs in this scene, {n_ivs} were requested")
    path = track.plan.path[cand]
    x, y = track.x_m[:, cand], track.y_m[:, cand]
    box_m = layout.curb_m
    in_box = (np.abs(x) < box_m) & (np.abs(y) < box_m)
    entered = in_box.any(axis=0)
    crossed = entered & ~in_box[-1] & (np.maximum(np.abs(x[-1]), np.abs(y[-1])) > box_m + 3.0)
    start_gap_m = meta.stop_s[path] - (track.s_m[0, cand] + 0.5 * track.plan.size_m[cand, 0])
    tier = np.where(crossed & (start_gap_m >= traffic.iv_min_approach_m), 0, np.where(crossed, 1, np.where(entered, 2, _TIER_NEVER_ENTERED)))
    progress = track.s_m[-1, cand] - track.s_m[0, cand]
    approach = meta.approach[path]

    free = np.ones(cand.size, dtype=np.bool_)
    chosen: list[int] = []
    order = rng.permutation(_N_APPROACHES)
    for i in range(n_ivs):
        pool = free & (approach == order[i % _N_APPROACHES])
        if not pool.any():  # an approach without a usable car: take the best one anywhere
            pool = free.copy()
        pool &= tier == tier[pool].min()
        if tier[pool][0] == _TIER_NEVER_ENTERED:
            pool &= progress >= progress[pool].max()
        pick = int(rng.choice(np.flatnonzero(pool)))
        chosen.append(pick)
        free[pick] = False

    others = cand[free]
    track.valid[:, others] &= track.s_m[:, others] <= meta.despawn_s[track.plan.path[others]][None, :]
    return cand[np.asarray(chosen, dtype=np.int64)], int(tier[chosen].max())


# --- parked vehicles and assembly -------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Parked:
    """(P,) static vehicles along the curbs."""

    object_class: NDArrayInt
    size_m: NDArrayFloat  # (P, 3)
    xy_m: NDArrayFloat  # (P, 2)
    yaw_rad: NDArrayFloat


def _place_parked(rng: np.random.Generator, layout: UrbanLayout, traffic: TrafficConfig) -> _Parked:
    """Fill both parking lanes of every arm with a random sequence of vehicles and gaps.

    Two of the eight curbs start with a bus (at its stop) and a delivery truck respectively,
    so every scene has both kinds of tall occluder.
    """
    classes, sizes, xys, yaws = [], [], [], []
    bus_curb, truck_curb = (int(i) for i in rng.choice(2 * _N_APPROACHES, size=2, replace=False))
    for k in range(_N_APPROACHES):
        angle = k * 0.5 * math.pi
        c, s = round(math.cos(angle)), round(math.sin(angle))
        for side in (1.0, -1.0):  # on the south arm: the east curb faces north, the west curb south
            curb = 2 * k + (side < 0.0)
            first = {bus_curb: ObjectClass.BUS, truck_curb: ObjectClass.TRUCK}.get(curb)
            cursor = layout.parking_start_m + rng.uniform(0.0, 6.0)
            while cursor < layout.parking_end_m:
                if first is None and rng.random() >= traffic.parking_occupancy:
                    cursor += rng.uniform(5.0, 12.0)
                    continue
                cls = first if first is not None else _pick(rng, traffic.parked_mix)
                first = None
                spec = CLASS_SPECS[cls]
                size = np.asarray(spec.size_m) + rng.uniform(-1.0, 1.0, 3) * np.asarray(spec.size_jitter_m)
                if cursor + size[0] > layout.parking_end_m:
                    break
                # Close to the curb; wide vehicles rather up on it than out in the traffic lane.
                lane_edge_m = 0.5 * layout.median_width_m + layout.lane_width_m
                lateral = side * max(layout.curb_m - 0.5 * size[1] - rng.uniform(0.1, 0.3), lane_edge_m + 0.5 * size[1] + 0.2)
                along = -(cursor + 0.5 * size[0])
                classes.append(int(cls))
                sizes.append(size)
                xys.append((c * lateral - s * along, s * lateral + c * along))
                yaws.append(float(_wrap(np.asarray(side * 0.5 * math.pi + angle + rng.uniform(-0.01, 0.01)))))
                cursor += size[0] + rng.uniform(0.8, 3.0)
    return _Parked(np.asarray(classes, dtype=np.int64), np.asarray(sizes, dtype=np.float64).reshape(-1, 3), np.asarray(xys, dtype=np.float64).reshape(-1, 2), np.asarray(yaws, dtype=np.float64))


def _finite_difference_velocity(xy: NDArrayFloat, valid: NDArrayBool, dt_s: float) -> NDArrayFloat:
    """(T, N, 2) velocity from (T, N, 2) positions: central differences inside a valid run,
    one-sided at its ends, zero where invalid."""
    prev_ok = np.zeros_like(valid)
    next_ok = np.zeros_like(valid)
    prev_ok[1:] = valid[1:] & valid[:-1]
    next_ok[:-1] = valid[:-1] & valid[1:]
    step = np.zeros_like(xy)
    step[:-1] = (xy[1:] - xy[:-1]) / dt_s  # forward difference at t, backward at t + 1
    forward, backward = step, np.concatenate([np.zeros_like(xy[:1]), step[:-1]])
    velocity = np.where(
        (prev_ok & next_ok)[..., None],
        0.5 * (forward + backward),
        np.where(next_ok[..., None], forward, np.where(prev_ok[..., None], backward, 0.0)),
    )
    return np.where(valid[..., None], velocity, 0.0)


def _assemble(track: _Track, iv_index: NDArrayInt, parked: _Parked, frame_rate_hz: float, start_time_ns: int, traffic: TrafficConfig) -> Scenario:
    plan = track.plan
    n_frames = track.valid.shape[0]
    is_iv = np.zeros(plan.path.size, dtype=np.bool_)
    is_iv[iv_index] = True
    min_frames = max(2, int(round(traffic.min_valid_s * frame_rate_hz)))
    others = np.flatnonzero(~is_iv & (track.valid.sum(axis=0) >= min_frames))
    # IVs first (in selection order), then the others by appearance, then the parked vehicles.
    order = np.concatenate([iv_index, others[np.lexsort((others, np.argmax(track.valid[:, others], axis=0)))]])

    n_parked = parked.object_class.size
    size = np.concatenate([plan.size_m[order], parked.size_m])
    valid = np.concatenate([track.valid[:, order], np.ones((n_frames, n_parked), dtype=np.bool_)], axis=1)
    xy = np.concatenate([np.stack([track.x_m[:, order], track.y_m[:, order]], axis=2), np.broadcast_to(parked.xy_m, (n_frames, n_parked, 2))], axis=1)
    xy = np.where(valid[..., None], xy, 0.0)
    yaw = np.where(valid, np.concatenate([track.yaw_rad[:, order], np.broadcast_to(parked.yaw_rad, (n_frames, n_parked))], axis=1), 0.0)
    z = np.where(valid, 0.5 * size[None, :, 2], 0.0)  # flat ground: boxes stand on z = 0
    timestamps = start_time_ns + np.round(np.arange(n_frames) * (NS_PER_S / frame_rate_hz)).astype(np.int64)
    return Scenario(
        name=SCENARIO_NAME,
        timestamps_ns=np.asarray(timestamps, dtype=np.int64),
        object_ids=np.arange(order.size + n_parked, dtype=np.int64),
        object_class=np.concatenate([plan.object_class[order], parked.object_class]).astype(np.int64),
        size_m=np.ascontiguousarray(size, dtype=np.float64),
        position_m=np.ascontiguousarray(np.concatenate([xy, z[..., None]], axis=2), dtype=np.float64),
        yaw_rad=np.ascontiguousarray(yaw, dtype=np.float64),
        velocity_mps=_finite_difference_velocity(xy, valid, 1.0 / frame_rate_hz),
        valid=np.ascontiguousarray(valid),
        iv_ids=tuple(range(iv_index.size)),
    )
