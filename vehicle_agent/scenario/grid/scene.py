"""`generate_grid`: the seeded built-in grid scene, its name and limits, the choice of its IVs,
its parked vehicles and the assembly into a `Scenario` (that of the urban scene)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vehicle_agent.scenario.grid.network import GridLayout, _entries
from vehicle_agent.scenario.grid.simulation import GridDemand, _GridSimulation
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, Scenario
from vehicle_agent.scenario.urban.layout import _wrap
from vehicle_agent.scenario.urban.parked import _fill_curb, _Parked
from vehicle_agent.scenario.urban.road_users import TrafficConfig
from vehicle_agent.scenario.urban.scene import DEFAULT_SIGNALS, DEFAULT_TRAFFIC, _assemble
from vehicle_agent.scenario.urban.traffic import _Track
from vehicle_agent.typing import NDArrayInt

SCENARIO_NAME = "builtin:grid"
# The urban traffic, but vehicles anticipate people stepping onto their path further ahead:
# on the grid's longer approaches turning vehicles come faster to the crosswalks.
GRID_TRAFFIC = dataclasses.replace(DEFAULT_TRAFFIC, side_lookahead_s=1.5)
_SEED_KEY = 0x47_52_49_44  # "GRID" in ASCII: this generator's stream differs from the urban one's
_MAX_ATTEMPTS = 4
MAX_IVS_PER_NODE = 8
MAX_AGENTS_PER_NODE = 100
DEFAULT_AGENTS_PER_NODE = 40
_PEOPLE_SHARE = 0.3  # of the other agents, pedestrians and cyclists (four to one)
_DEMAND_MARGIN = 1.6  # plan this many more vehicles than needed: some leave before the window
_GROUP_SIZE = 4  # IVs around one intersection
_MIN_HEADWAY_S = 3.0  # mean time between vehicles entering at a road end, at the busiest


def generate_grid(
    seed: int,
    n_ivs: int = 4,
    n_agents: int | None = None,
    rows: int = 3,
    cols: int = 3,
    duration_s: float = 25.0,
    frame_rate_hz: float = 10.0,
    start_time_ns: int = 1_700_000_000 * NS_PER_S,
) -> Scenario:
    """Generate the built-in grid scene, deterministically for `seed`.

    Args:
        seed: non-negative run seed.
        n_ivs: number of intelligent vehicles (cars), in groups around the intersections.
        n_agents: number of other moving agents (vehicles, pedestrians, cyclists) in the
            scenario; default `DEFAULT_AGENTS_PER_NODE` per intersection. Parked vehicles come on top.
        rows, cols: intersections of the grid.
        duration_s, frame_rate_hz, start_time_ns: the timeline, as `generate_urban`'s.

    Returns:
        A `Scenario` named "builtin:grid" whose IVs (ids 0 .. n_ivs-1) are valid in every frame.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    grid = GridLayout(rows=rows, cols=cols)
    n_agents = DEFAULT_AGENTS_PER_NODE * grid.n_nodes if n_agents is None else n_agents
    if not 1 <= n_ivs <= MAX_IVS_PER_NODE * grid.n_nodes:
        raise ValueError(f"ivs must be between 1 and {MAX_IVS_PER_NODE * grid.n_nodes} ({MAX_IVS_PER_NODE} per intersection), got {n_ivs}")
    if not 0 <= n_agents <= MAX_AGENTS_PER_NODE * grid.n_nodes:
        raise ValueError(
            f"agents must be between 0 and {MAX_AGENTS_PER_NODE * grid.n_nodes} ({MAX_AGENTS_PER_NODE} per intersection), got {n_agents}"
        )
    if not duration_s > 0.0 or not frame_rate_hz > 0.0:
        raise ValueError(f"duration_s and frame_rate_hz must be positive, got {duration_s} and {frame_rate_hz}")
    n_frames = math.floor(duration_s * frame_rate_hz + 1e-9) + 1
    if n_frames < 2:
        raise ValueError(f"duration_s * frame_rate_hz must give at least two frames, got {duration_s} s at {frame_rate_hz} Hz")
    signals, traffic = DEFAULT_SIGNALS, GRID_TRAFFIC

    # Vehicles seen in the window: those on the map at t = 0 (about a crossing of the map at a
    # signalised 7 m/s) and those entering during it; the road ends admit one every
    # `_MIN_HEADWAY_S` at most, people make up the rest.
    on_map_s = 2.0 * max(grid.half_extent_m) / 7.0 + duration_s
    vehicle_supply = math.floor(len(_entries(grid)) * on_map_s / (_MIN_HEADWAY_S * _DEMAND_MARGIN))
    n_people = min(max(round(_PEOPLE_SHARE * n_agents), n_agents + n_ivs - vehicle_supply + n_agents // 20), n_agents)
    n_vehicles = n_agents - n_people + n_ivs
    headway_s = float(np.clip(len(_entries(grid)) * on_map_s / (_DEMAND_MARGIN * max(n_vehicles, 1)), _MIN_HEADWAY_S, 60.0))
    problem = ""
    for attempt in range(_MAX_ATTEMPTS):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), _SEED_KEY, rows, cols, attempt]))
        demand = GridDemand(headway_s, n_people - n_people // 5, n_people // 5)
        sim = _GridSimulation(rng, duration_s, frame_rate_hz, n_frames, grid, signals, traffic, demand)
        track = sim.run()
        n_candidates = int(track.iv_candidate.sum())
        if n_candidates < n_ivs:
            problem = f"only {n_candidates} cars stay on the map for the whole window, {n_ivs} IVs were requested"
            headway_s = max(_MIN_HEADWAY_S, 0.7 * headway_s)
            continue
        iv_index = _select_ivs(rng, track, n_ivs, grid)
        kept = _keep_agents(track, iv_index, n_agents, frame_rate_hz, traffic)
        if kept is None:
            problem = f"the traffic gives fewer than {n_agents} other agents"
            n_people += max(1, n_agents // 10)  # people are on the map for the whole window
            continue
        parked = _place_parked(rng, grid, traffic)
        return _assemble(kept, iv_index, parked, frame_rate_hz, start_time_ns, traffic, name=SCENARIO_NAME)
    raise RuntimeError(f"builtin:grid seed {seed}: {problem} (try fewer ivs or agents, or a larger grid)")


def _select_ivs(rng: np.random.Generator, track: _Track, n_ivs: int, grid: GridLayout) -> NDArrayInt:
    """(n_ivs,) candidate cars as IVs, in groups of about `_GROUP_SIZE` around as many randomly
    chosen intersections (round robin over them, the free candidate nearest to the group's
    intersection at frame 0), so that every IV has peers seeing the same traffic from other sides."""
    cand = np.flatnonzero(track.iv_candidate)
    xy = np.stack([track.x_m[0, cand], track.y_m[0, cand]], axis=1)
    free = np.ones(cand.size, dtype=np.bool_)
    chosen = []
    order = rng.permutation(grid.n_nodes)[: max(1, min(grid.n_nodes, math.ceil(n_ivs / _GROUP_SIZE)))]
    nodes = grid.node_xy_m
    for i in range(n_ivs):
        dist = np.linalg.norm(xy - nodes[order[i % order.size]], axis=1)
        pick = int(np.argmin(np.where(free, dist, np.inf)))
        chosen.append(pick)
        free[pick] = False
    return cand[np.asarray(chosen, dtype=np.int64)]


def _keep_agents(track: _Track, iv_index: NDArrayInt, n_agents: int, frame_rate_hz: float, traffic: TrafficConfig) -> _Track | None:
    """The track with exactly `n_agents` other agents long enough in the window (None if it has
    fewer): all pedestrians and cyclists, then the vehicles in order of appearance, nearest to an
    IV first among those on the map from the start. The dropped ones are marked invalid.

    Dropping the latest arrivals never leaves a kept vehicle queued behind an invisible one on
    its entry road (the one ahead entered earlier)."""
    min_frames = max(2, round(traffic.min_valid_s * frame_rate_hz))
    eligible = track.valid.sum(axis=0) >= min_frames
    eligible[iv_index] = False
    others = np.flatnonzero(eligible)
    if others.size < n_agents:
        return None
    first = np.argmax(track.valid[:, others], axis=0)
    fx, fy = track.x_m[first, others], track.y_m[first, others]
    iv_xy = np.stack([track.x_m[first][:, iv_index], track.y_m[first][:, iv_index]], axis=2)  # (O, K, 2)
    near_iv_m = np.min(np.hypot(iv_xy[..., 0] - fx[:, None], iv_xy[..., 1] - fy[:, None]), axis=1)
    person = track.plan.on_sidewalk[others]
    order = others[np.lexsort((near_iv_m, first, ~person))]
    valid = track.valid.copy()
    valid[:, order[n_agents:]] = False
    return dataclasses.replace(track, valid=valid)


def _place_parked(rng: np.random.Generator, grid: GridLayout, traffic: TrafficConfig) -> _Parked:
    """Parked vehicles along both curbs of every block and of the roads' outer ends; about one
    curb in ten starts with a bus at its stop and one in ten with a delivery truck."""
    layout = grid.road
    classes, sizes, xys, yaws = [], [], [], []
    for horizontal, centres, crossings in ((True, grid.row_y_m, grid.column_x_m), (False, grid.column_x_m, grid.row_y_m)):
        # Stretches (origin along the road, direction, length): blocks, then the two outer ends.
        stretches = [(float(a), 1.0, grid.spacing_m) for a in crossings[:-1]]
        stretches += [(float(crossings[0]), -1.0, grid.lead_m), (float(crossings[-1]), 1.0, grid.lead_m)]
        for centre in centres:
            for origin, direction, length in stretches:
                far_m = (
                    length - layout.parking_start_m if length == grid.spacing_m else length - (layout.road_length_m - layout.parking_end_m)
                )
                for side in (1.0, -1.0):
                    r = rng.random()
                    first = ObjectClass.BUS if r < 0.1 else (ObjectClass.TRUCK if r < 0.2 else None)
                    for cls, size, lateral, along, yaw_rad in _fill_curb(rng, layout, traffic, layout.parking_start_m, far_m, first):
                        a = origin + direction * along
                        # Right-hand traffic: the vehicles on the +y (+x) side face -x (+y).
                        if horizontal:
                            xys.append((a, float(centre) + side * lateral))
                            yaw = 0.0 if side < 0.0 else math.pi
                        else:
                            xys.append((float(centre) + side * lateral, a))
                            yaw = 0.5 * math.pi if side > 0.0 else -0.5 * math.pi
                        classes.append(cls)
                        sizes.append(size)
                        yaws.append(float(_wrap(np.asarray(yaw + yaw_rad))))
    return _Parked(
        np.asarray(classes, dtype=np.int64),
        np.asarray(sizes, dtype=np.float64).reshape(-1, 3),
        np.asarray(xys, dtype=np.float64).reshape(-1, 2),
        np.asarray(yaws, dtype=np.float64),
    )
