"""Who uses the roads of the urban scene: box size and IDM behaviour of each object class
(`ClassSpec`, `CLASS_SPECS`), and the demand and behaviour of the simulated traffic (`TrafficConfig`)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vehicle_agent.scenario.model import ObjectClass
from vehicle_agent.scenario.urban.layout import _LEFT, _RIGHT, _STRAIGHT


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


def _pick(rng: np.random.Generator, mix: tuple[tuple[ObjectClass, float], ...]) -> ObjectClass:
    classes, probs = zip(*mix, strict=True)
    return classes[int(rng.choice(len(classes), p=np.asarray(probs)))]
