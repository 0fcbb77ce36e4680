"""Road layout of the built-in urban intersection: how approaches and movements are numbered,
the geometry (`UrbanLayout`), and the path and angle helpers that lay agents' paths out on it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vehicle_agent.scenario.model import RoadLayout
from vehicle_agent.typing import NDArrayFloat

# Movements: the ways through the intersection.
_STRAIGHT, _LEFT, _RIGHT = 0, 1, 2
# Approaches are numbered by travel heading pi/2 + k*pi/2: 0 northbound (from the south),
# 1 westbound, 2 southbound, 3 eastbound. Axis 0 = N-S (approaches 0, 2), axis 1 = E-W.
_N_APPROACHES = 4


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
        if (
            not self.cycle_line_m + self.cycle_keep_right_m + 0.3 < self.ped_line_m - widest_ped_m
            and self.ped_line_m + widest_ped_m < self.sidewalk_width_m
        ):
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


def _sample_path(
    start_xy: tuple[float, float], heading_rad: float, pieces: list[tuple[float, float]], spacing_m: float
) -> tuple[NDArrayFloat, ...]:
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


def _transform(
    start_xy: tuple[float, float], heading_rad: float, pieces: list[tuple[float, float]], quarter_turns: int, mirror: bool
) -> tuple[tuple[float, float], float, list[tuple[float, float]]]:
    """Mirror (x -> -x) then rotate a turtle path description by `quarter_turns` * 90 degrees."""
    x, y = start_xy
    if mirror:
        x, heading_rad, pieces = -x, math.pi - heading_rad, [(length, -kappa) for length, kappa in pieces]
    angle = quarter_turns * 0.5 * math.pi
    c, s = round(math.cos(angle)), round(math.sin(angle))
    return (c * x - s * y, s * x + c * y), heading_rad + angle, pieces


def _wrap(angle_rad: NDArrayFloat) -> NDArrayFloat:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def road_layout(layout: UrbanLayout) -> RoadLayout:
    """The intersection's road map for pictures: the two crossing roads (curb to curb), the
    sidewalks behind the curbs, and per arm the median's edges, the lane's outer edge (the
    parking strip behind it) and the stop line across the incoming lane."""
    length, curb, walk = layout.road_length_m, layout.curb_m, layout.sidewalk_width_m
    median, lane = 0.5 * layout.median_width_m, 0.5 * layout.median_width_m + layout.lane_width_m

    def rectangle(x0: float, x1: float, y0: float, y1: float) -> NDArrayFloat:
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)

    def rotated(points: NDArrayFloat, quarter_turns: int) -> NDArrayFloat:
        c, s = round(math.cos(quarter_turns * 0.5 * math.pi)), round(math.sin(quarter_turns * 0.5 * math.pi))
        return np.ascontiguousarray(points @ np.array([[c, s], [-s, c]], dtype=np.float64))

    roads = (rectangle(-curb, curb, -length, length), rectangle(-length, length, -curb, curb))
    # The north arm (x, y > curb), turned by quarter turns into the others; its incoming lane
    # (southbound, right-hand traffic) lies at negative x.
    north_walks = (rectangle(curb, curb + walk, curb, length), rectangle(-curb - walk, -curb, curb, length))
    north_lines = tuple(np.array([[x, curb], [x, length]], dtype=np.float64) for x in (-lane, -median, median, lane))
    stop_line = np.array([[-lane, layout.stop_line_m], [-median, layout.stop_line_m]], dtype=np.float64)
    turns = range(_N_APPROACHES)
    return RoadLayout(
        road_polygons_m=roads,
        sidewalk_polygons_m=tuple(rotated(walk_m, k) for k in turns for walk_m in north_walks),
        lane_lines_m=tuple(rotated(line, k) for k in turns for line in (*north_lines, stop_line)),
    )
