"""The static vehicles of the urban scene: parked cars, vans, trucks and buses line the curbs;
with queues of moving vehicles they are the occluders."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vehicle_agent.scenario.model import ObjectClass
from vehicle_agent.scenario.urban.layout import _N_APPROACHES, UrbanLayout, _wrap
from vehicle_agent.scenario.urban.road_users import CLASS_SPECS, TrafficConfig, _pick
from vehicle_agent.typing import NDArrayFloat, NDArrayInt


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
            for cls, size, lateral, along, yaw_rad in _fill_curb(rng, layout, traffic, layout.parking_start_m, layout.parking_end_m, first):
                along = -along
                classes.append(cls)
                sizes.append(size)
                xys.append((c * side * lateral - s * along, s * side * lateral + c * along))
                yaws.append(float(_wrap(np.asarray(side * 0.5 * math.pi + angle + yaw_rad))))
    return _Parked(
        np.asarray(classes, dtype=np.int64),
        np.asarray(sizes, dtype=np.float64).reshape(-1, 3),
        np.asarray(xys, dtype=np.float64).reshape(-1, 2),
        np.asarray(yaws, dtype=np.float64),
    )


def _fill_curb(
    rng: np.random.Generator, layout: UrbanLayout, traffic: TrafficConfig, start_m: float, end_m: float, first: ObjectClass | None
) -> list[tuple[int, NDArrayFloat, float, float, float]]:
    """A random sequence of parked vehicles and gaps along one curb, from `start_m` to `end_m`
    along the road (starting with `first` if given).

    Returns per vehicle (class, (3,) size, distance of its centre from the road's centre line,
    distance of its centre along the road, yaw jitter).
    """
    placed: list[tuple[int, NDArrayFloat, float, float, float]] = []
    cursor = start_m + rng.uniform(0.0, 6.0)
    while cursor < end_m:
        if first is None and rng.random() >= traffic.parking_occupancy:
            cursor += rng.uniform(5.0, 12.0)
            continue
        cls = first if first is not None else _pick(rng, traffic.parked_mix)
        first = None
        spec = CLASS_SPECS[cls]
        size = np.asarray(spec.size_m) + rng.uniform(-1.0, 1.0, 3) * np.asarray(spec.size_jitter_m)
        if cursor + size[0] > end_m:
            break
        # Close to the curb; wide vehicles rather up on it than out in the traffic lane.
        lane_edge_m = 0.5 * layout.median_width_m + layout.lane_width_m
        lateral = max(layout.curb_m - 0.5 * size[1] - rng.uniform(0.1, 0.3), lane_edge_m + 0.5 * size[1] + 0.2)
        along = cursor + 0.5 * size[0]
        placed.append((int(cls), size, lateral, along, float(rng.uniform(-0.01, 0.01))))
        cursor += size[0] + rng.uniform(0.8, 3.0)
    return placed
