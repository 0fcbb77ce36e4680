"""Road network of the built-in grid scene: a rows x cols grid of signalised intersections
(`GridLayout`), the vehicle routes through it (straight on or right at each intersection) and
the sidewalk lines of pedestrians and cyclists, laid out as paths with the attributes the
controllers read (`_GridRoutes`).

Every road has the urban scene's cross-section (vehicle_agent/scenario/urban/layout.py
`UrbanLayout`: one lane per direction, parking lanes, sidewalks with a cycle track) and every
intersection its box geometry (stop lines, right-turn arcs). Left turns are left out: with
straight and right movements only, the two-phase signal leaves no conflict inside a box, so
the grid needs no gap acceptance.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vehicle_agent.scenario.urban.layout import _RIGHT, _STRAIGHT, UrbanLayout, _sample_path
from vehicle_agent.scenario.urban.road_users import TrafficConfig
from vehicle_agent.scenario.urban.routes import _curve_speed_limit
from vehicle_agent.typing import NDArrayFloat

MAX_ROWS_COLS = 5
_QUARTER = 0.5 * math.pi


@dataclasses.dataclass(frozen=True)
class GridLayout:
    """The grid: intersections `spacing_m` apart, roads running on `lead_m` beyond the outer ones."""

    rows: int = 3
    cols: int = 3
    spacing_m: float = 150.0
    lead_m: float = 100.0
    road: UrbanLayout = dataclasses.field(default_factory=UrbanLayout)  # cross-section and box geometry of every road

    def __post_init__(self) -> None:
        for name in ("rows", "cols"):
            value = getattr(self, name)
            if not 1 <= value <= MAX_ROWS_COLS:
                raise ValueError(f"grid {name} must be between 1 and {MAX_ROWS_COLS}, got {value}")
        if self.spacing_m < 2.0 * self.road.parking_start_m + 20.0 or self.lead_m < self.road.parking_start_m + 20.0:
            raise ValueError("grid spacing_m and lead_m must leave room for parking between the intersections")

    @property
    def n_nodes(self) -> int:
        return self.rows * self.cols

    @property
    def column_x_m(self) -> NDArrayFloat:
        return (np.arange(self.cols) - 0.5 * (self.cols - 1)) * self.spacing_m

    @property
    def row_y_m(self) -> NDArrayFloat:
        return (np.arange(self.rows) - 0.5 * (self.rows - 1)) * self.spacing_m

    @property
    def node_xy_m(self) -> NDArrayFloat:
        """(n_nodes, 2) intersection centres, node = row * cols + col."""
        x, y = np.meshgrid(self.column_x_m, self.row_y_m)
        return np.stack([x.ravel(), y.ravel()], axis=1)

    @property
    def half_extent_m(self) -> tuple[float, float]:
        """Half width (x) and half height (y) of the map: the road ends."""
        return 0.5 * (self.cols - 1) * self.spacing_m + self.lead_m, 0.5 * (self.rows - 1) * self.spacing_m + self.lead_m


# Travel directions, numbered like the urban approaches: heading pi/2 + d*pi/2 (0 north, 1 west,
# 2 south, 3 east); axis d % 2 (0 = N-S).
_STEP = {0: (1, 0), 1: (0, -1), 2: (-1, 0), 3: (0, 1)}  # (row, col) step of each direction


@dataclasses.dataclass(frozen=True)
class _VehicleRoute:
    """One vehicle's way through the grid: path samples, and per passed intersection and per
    lane segment (links between intersections, connectors inside them) where it lies."""

    samples: tuple[NDArrayFloat, ...]  # s, x, y, heading
    speed_limit_mps: NDArrayFloat
    node: list[int]  # intersections passed, in order
    axis: list[int]  # the signal axis it enters each with
    stop_s: list[float]  # a front at or beyond this has crossed that stop line
    clear_s: list[float]  # a front beyond this has left that connector
    segment: list[tuple[object, ...]]  # keys shared by every route using the same lane stretch
    segment_start_s: list[float]


def _vehicle_route(
    rng: np.random.Generator, grid: GridLayout, traffic: TrafficConfig, entry: int, movements: tuple[int, ...]
) -> _VehicleRoute:
    """A route from entry `entry` (see `_entries`) to a road end: at each intersection straight
    on or right (among `movements`), by the traffic's movement probabilities."""
    layout = grid.road
    lc, ts = layout.lane_center_m, layout.turn_start_m
    r_right = layout.right_radius_m
    d, row, col = _entries(grid)[entry]
    heading = _QUARTER + d * _QUARTER
    cx, cy = grid.column_x_m[col], grid.row_y_m[row]
    hx, hy = math.cos(heading), math.sin(heading)
    start = (cx - grid.lead_m * hx + lc * hy, cy - grid.lead_m * hy - lc * hx)  # right-hand lane
    allowed = [m for m in movements if m in (_STRAIGHT, _RIGHT)]
    p = np.asarray([traffic.movement_probs[m] for m in allowed])
    pieces: list[tuple[float, float]] = []
    route = _VehicleRoute((), np.zeros(0), [], [], [], [], [], [])
    s, run_m = 0.0, grid.lead_m - ts
    for _ in range(grid.n_nodes + 2):  # right turns alone could circle a block: then straight on
        node = row * grid.cols + col
        route.segment.append(("link", d, node))
        route.segment_start_s.append(s)
        pieces.append((run_m, 0.0))
        s += run_m
        movement = allowed[int(rng.choice(len(allowed), p=p / p.sum()))] if len(route.node) <= grid.n_nodes else _STRAIGHT
        route.node.append(node)
        route.axis.append(d % 2)
        route.stop_s.append(s - (layout.stop_line_m - ts))
        route.segment.append(("connector", node, d, movement))
        route.segment_start_s.append(s)
        if movement == _STRAIGHT:
            pieces.append((2.0 * ts, 0.0))
            s += 2.0 * ts
        else:
            pieces.append((_QUARTER * r_right, -1.0 / r_right))
            s += _QUARTER * r_right
            d = (d + 3) % 4
        route.clear_s.append(s)
        row, col = row + _STEP[d][0], col + _STEP[d][1]
        if not (0 <= row < grid.rows and 0 <= col < grid.cols):
            route.segment.append(("exit", d, node))
            route.segment_start_s.append(s)
            pieces.append((grid.lead_m - ts, 0.0))
            break
        run_m = grid.spacing_m - 2.0 * ts
    sampled = _sample_path(start, heading, pieces, layout.path_spacing_m)
    limit = _curve_speed_limit(sampled[0], sampled[4], traffic.lateral_accel_mps2, traffic.curve_decel_mps2)
    return dataclasses.replace(route, samples=sampled[:4], speed_limit_mps=limit)


def _entries(grid: GridLayout) -> list[tuple[int, int, int]]:
    """(direction, row, col of the first intersection) of every road end where vehicles enter."""
    out = [(0, 0, c) for c in range(grid.cols)] + [(2, grid.rows - 1, c) for c in range(grid.cols)]
    return out + [(3, r, 0) for r in range(grid.rows)] + [(1, r, grid.cols - 1) for r in range(grid.rows)]


@dataclasses.dataclass(frozen=True)
class _SidewalkLine:
    """A person's straight way along a whole road, with the crosswalks it takes across the side streets."""

    samples: tuple[NDArrayFloat, ...]  # s, x, y, heading
    speed_limit_mps: NDArrayFloat
    cross_start_s: list[float]
    cross_end_s: list[float]
    cross_node: list[int]
    cross_axis: int  # walking along x crosses N-S arms, with the E-W green (axis 1)
    cross_a_xy: list[tuple[float, float]]
    cross_b_xy: list[tuple[float, float]]


def _sidewalk_line(
    grid: GridLayout, horizontal: bool, road: int, side: float, forward: bool, line_m: float, offset_m: float
) -> _SidewalkLine:
    """Along road `road` (a row if `horizontal`, else a column), on the `side` (+1 / -1) sidewalk,
    in +x / +y if `forward`; `offset_m` to the right of the walking direction."""
    layout = grid.road
    half_x, half_y = grid.half_extent_m
    along_half = half_x if horizontal else half_y
    sign = 1.0 if forward else -1.0
    lateral = side * (layout.curb_m + line_m) - sign * offset_m  # right of +x is -y; right of +y is +x
    length = 2.0 * along_half
    s = np.linspace(0.0, length, math.ceil(length / layout.path_spacing_m) + 1)
    along = sign * (s - along_half)
    centre = (grid.row_y_m if horizontal else grid.column_x_m)[road]
    if horizontal:
        x, y, heading = along, np.full(s.size, centre + lateral), 0.0 if forward else math.pi
    else:
        x, y, heading = np.full(s.size, centre - lateral), along, _QUARTER if forward else -_QUARTER
    starts, ends, nodes = [], [], []
    a_xy: list[tuple[float, float]] = []
    b_xy: list[tuple[float, float]] = []
    crossings = grid.column_x_m if horizontal else grid.row_y_m
    order = range(crossings.size) if forward else range(crossings.size - 1, -1, -1)
    for i in order:
        first, last = sign * (crossings[i] - sign * layout.curb_m) + along_half, sign * (crossings[i] + sign * layout.curb_m) + along_half
        starts.append(float(first))
        ends.append(float(last))
        nodes.append(road * grid.cols + i if horizontal else i * grid.cols + road)
        for s_m, out in ((first, a_xy), (last, b_xy)):
            a = sign * (s_m - along_half)
            out.append((float(a), float(centre + lateral)) if horizontal else (float(centre - lateral), float(a)))
    samples = (s, x, y, np.full(s.size, heading))
    return _SidewalkLine(samples, np.full(s.size, np.inf), starts, ends, nodes, 1 if horizontal else 0, a_xy, b_xy)
