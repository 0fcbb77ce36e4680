"""The traffic simulation of the grid scene (`_GridSimulation`): the urban scene's IDM traffic
(vehicle_agent/scenario/urban/traffic.py, whose car following, corridor, people-on-path,
crosswalk and crossing rules it calls) on a network of intersections, each with its own
two-phase signal.

What differs from the single intersection: a vehicle's path runs through several
intersections, so the stop line it obeys is that of the next intersection on its route, and its
leader on the lane is found by lane segment (links between intersections and connectors inside
them, shared by every route that uses them) rather than by approach. Pedestrians and cyclists
walk and ride along whole roads and cross the side streets with the parallel green.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from vehicle_agent.scenario.grid.network import GridLayout, _entries, _sidewalk_line, _SidewalkLine, _vehicle_route, _VehicleRoute
from vehicle_agent.scenario.model import ObjectClass
from vehicle_agent.scenario.urban.layout import _wrap
from vehicle_agent.scenario.urban.road_users import CLASS_SPECS, TrafficConfig, _pick
from vehicle_agent.scenario.urban.routes import _agent_row, _AgentPlan, _PathTable
from vehicle_agent.scenario.urban.signals import _GREEN, SignalPlan
from vehicle_agent.scenario.urban.traffic import (
    _advance,
    _corridor_pairs,
    _crossing_allowed,
    _crosswalk_busy,
    _enter_queue_head,
    _idm_accel,
    _idm_ratio,
    _people_on_path_gaps,
    _sidewalk_accel,
    _Track,
)
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

_NO = -2  # padding of the per-path tables (never a segment or node id)


@dataclasses.dataclass(frozen=True)
class GridDemand:
    """How many agents the simulation plans."""

    vehicle_headway_s: float  # mean time between vehicles entering at each road end
    n_pedestrians: int
    n_cyclists: int


def _padded(rows: Sequence[Sequence[float]], fill: float) -> NDArrayFloat:
    """(len(rows), longest row) array of the rows, padded with `fill` (at least one column)."""
    out = np.full((len(rows), max((len(r) for r in rows), default=1)), fill, dtype=np.float64)
    for k, r in enumerate(rows):
        out[k, : len(r)] = r
    return out


def _near_pairs(x: NDArrayFloat, y: NDArrayFloat, reach_m: float) -> tuple[NDArrayInt, NDArrayInt]:
    """All index pairs i != j with |x_j - x_i| and |y_j - y_i| below `reach_m`, from windows of
    the points sorted by x (far fewer candidates than all pairs on a large map)."""
    order = np.argsort(x, kind="stable")
    xs = x[order]
    lo = np.searchsorted(xs, xs - reach_m, side="left")
    counts = np.searchsorted(xs, xs + reach_m, side="right") - lo
    a = np.repeat(np.arange(x.size), counts)
    b = lo[a] + np.arange(a.size) - np.repeat(np.cumsum(counts) - counts, counts)
    i, j = order[a], order[b]
    keep = (i != j) & (np.abs(y[j] - y[i]) < reach_m) & (np.abs(x[j] - x[i]) < reach_m)
    return i[keep], j[keep]


class _GridSimulation:
    """Plans the agents and their paths, then `run` returns the recorded window."""

    def __init__(
        self,
        rng: np.random.Generator,
        duration_s: float,
        frame_rate_hz: float,
        n_frames: int,
        grid: GridLayout,
        signals: SignalPlan,
        traffic: TrafficConfig,
        demand: GridDemand,
    ) -> None:
        self.grid, self.signals, self.traffic = grid, signals, traffic
        frame_dt_s = 1.0 / frame_rate_hz
        self.substeps = max(1, math.ceil(frame_dt_s / traffic.max_step_s - 1e-9))
        self.n_frames = n_frames
        # Long enough for the first vehicles to cross the whole map, so every road has traffic at t = 0.
        self.warmup_s = traffic.warmup_s + 2.0 * max(grid.half_extent_m) / 10.0
        self.warm_steps = max(1, math.ceil(self.warmup_s / traffic.warmup_step_s - 1e-9))
        self.times_s = np.concatenate(
            [
                -self.warmup_s + np.arange(self.warm_steps) * (self.warmup_s / self.warm_steps),
                np.arange((n_frames - 1) * self.substeps + 1) * (frame_dt_s / self.substeps),
            ]
        )
        # Each intersection's signal: its own first axis, offsets spread over the cycle.
        self.first_axis = rng.integers(2, size=grid.n_nodes)
        self.signal_offset_s = rng.uniform(0.0, 2.0 * signals.half_cycle_s, size=grid.n_nodes)
        self._plan(rng, duration_s, demand)

    # --- plan -------------------------------------------------------------------------------

    def _plan(self, rng: np.random.Generator, duration_s: float, demand: GridDemand) -> None:
        grid, traffic = self.grid, self.traffic
        rows: list[dict[str, Any]] = []
        vehicle_routes: list[_VehicleRoute] = []
        lines: list[_SidewalkLine] = []
        entry_of: list[int] = []

        def add(cls: ObjectClass, spawn_s: float, initial_s: float) -> dict[str, Any]:
            row = _agent_row(rng, cls, len(rows), spawn_s, initial_s)
            rows.append(row)
            return row

        last_spawn_s = duration_s - traffic.last_spawn_before_end_s
        for entry in range(len(_entries(grid))):
            t = -self.warmup_s + rng.uniform(0.0, demand.vehicle_headway_s)
            while t < last_spawn_s:
                cls = _pick(rng, traffic.driving_mix)
                add(cls, t, 0.0)
                vehicle_routes.append(_vehicle_route(rng, grid, traffic, entry, CLASS_SPECS[cls].movements))
                entry_of.append(entry)
                t += max(traffic.min_headway_s, rng.exponential(demand.vehicle_headway_s))
        n_vehicles = len(rows)
        layout = grid.road
        # People start anywhere along their road, early enough to spread over the crosswalk
        # phases, and with road enough ahead for the whole window.
        for cls, count in ((ObjectClass.PEDESTRIAN, demand.n_pedestrians), (ObjectClass.CYCLIST, demand.n_cyclists)):
            spawn_s = -10.0 if cls == ObjectClass.PEDESTRIAN else -3.0
            for _ in range(count):
                horizontal = bool(rng.integers(2))
                road = int(rng.integers(grid.rows if horizontal else grid.cols))
                side, forward = float(rng.choice([-1.0, 1.0])), bool(rng.integers(2))
                if cls == ObjectClass.PEDESTRIAN:
                    line_m, offset_m = layout.ped_line_m, float(rng.uniform(*layout.ped_keep_right_m))
                else:
                    line_m, offset_m = layout.cycle_line_m, layout.cycle_keep_right_m
                line = _sidewalk_line(grid, horizontal, road, side, forward, line_m, offset_m)
                row = add(cls, spawn_s, 0.0)
                room_m = float(line.samples[0][-1]) - float(row["desired_speed_mps"]) * (duration_s - spawn_s) - 5.0
                initial = float(rng.uniform(0.0, max(room_m, 0.0)))
                for a, b in zip(line.cross_start_s, line.cross_end_s, strict=True):
                    # Never start on a crosswalk or past its gate, committed to a crossing the signal may not allow.
                    if a - 3.0 < initial < b:
                        initial = max(a - 3.0, 0.0)
                row["initial_s_m"] = initial
                lines.append(line)

        int_fields, bool_fields = {"object_class", "path"}, {"on_sidewalk"}
        columns: dict[str, Any] = {
            name: np.asarray(
                [row[name] for row in rows],
                dtype=np.int64 if name in int_fields else (np.bool_ if name in bool_fields else np.float64),
            ).reshape((len(rows), 3) if name == "size_m" else (len(rows),))
            for name in _AgentPlan.__dataclass_fields__
        }
        self.plan = _AgentPlan(**columns)
        self.n_vehicles = n_vehicles
        self.entry = np.asarray(entry_of, dtype=np.int64)
        self.paths = _PathTable.build(
            [r.samples for r in vehicle_routes] + [ln.samples for ln in lines],
            [r.speed_limit_mps for r in vehicle_routes] + [ln.speed_limit_mps for ln in lines],
        )
        # (V, .) per vehicle path: intersections passed, and lane segments with their start.
        self.node = _padded([r.node for r in vehicle_routes], _NO).astype(np.int64)
        self.axis = _padded([r.axis for r in vehicle_routes], 0).astype(np.int64)
        self.stop_s = _padded([r.stop_s for r in vehicle_routes], math.inf)
        self.clear_s = _padded([r.clear_s for r in vehicle_routes], -math.inf)
        keys: dict[tuple[object, ...], int] = {}
        self.segment = _padded([[keys.setdefault(k, len(keys)) for k in r.segment] for r in vehicle_routes], _NO).astype(np.int64)
        self.segment_start_s = _padded([r.segment_start_s for r in vehicle_routes], math.inf)
        # (Q, C) per person: the crosswalks of its line in walking order.
        self.cross_start_s = _padded([ln.cross_start_s for ln in lines], math.inf)
        self.cross_end_s = _padded([ln.cross_end_s for ln in lines], -math.inf)  # padding: never ahead
        self.cross_node = _padded([ln.cross_node for ln in lines], 0).astype(np.int64)
        self.cross_axis = np.asarray([ln.cross_axis for ln in lines], dtype=np.int64)
        self.line_horizontal = self.cross_axis == 1
        self.cross_a_xy = np.stack([_padded([[p[k] for p in ln.cross_a_xy] for ln in lines], 0.0) for k in (0, 1)], axis=2)
        self.cross_b_xy = np.stack([_padded([[p[k] for p in ln.cross_b_xy] for ln in lines], 0.0) for k in (0, 1)], axis=2)

    # --- run --------------------------------------------------------------------------------

    def run(self) -> _Track:
        plan = self.plan
        n_agents = plan.path.size
        s = plan.initial_s_m.copy()
        v = np.zeros(n_agents)
        status = np.zeros(n_agents, dtype=np.int8)  # 0 not yet spawned, 1 active, 2 gone
        queues = []
        for e in range(len(_entries(self.grid))):
            members = np.flatnonzero(self.entry == e)
            queues.append(list(members[np.argsort(plan.spawn_time_s[members], kind="stable")]))
        sidewalk = np.flatnonzero(plan.on_sidewalk)
        shape = (self.n_frames, n_agents)
        rec_x, rec_y, rec_yaw, rec_s = np.zeros(shape), np.zeros(shape), np.zeros(shape), np.zeros(shape)
        rec_valid = np.zeros(shape, dtype=np.bool_)
        n_steps = self.times_s.size
        for step in range(n_steps):
            t_s = float(self.times_s[step])
            due = plan.spawn_time_s[sidewalk] <= t_s + 1e-9
            status[sidewalk[due & (status[sidewalk] == 0)]] = 1
            self._spawn_vehicles(t_s, queues, status, s, v)
            act = np.flatnonzero(status == 1)
            x, y, heading, v_limit = self.paths.lookup(plan.path[act], s[act])
            rel_step = step - self.warm_steps
            if rel_step >= 0 and rel_step % self.substeps == 0:
                frame = rel_step // self.substeps
                rec_x[frame, act], rec_y[frame, act], rec_yaw[frame, act] = x, y, _wrap(heading)
                rec_s[frame, act] = s[act]
                rec_valid[frame, act] = True
            if step == n_steps - 1:
                break
            dt = float(self.times_s[step + 1]) - t_s
            clocks = np.stack(
                [self.signals.axis_clock_s(t_s, int(a), float(o)) for a, o in zip(self.first_axis, self.signal_offset_s, strict=True)]
            )
            states = self.signals.axis_states(clocks)  # (nodes, 2)
            road = ~plan.on_sidewalk[act]
            accel, gap_min = np.zeros(act.size), np.full(act.size, np.inf)
            if road.any():
                accel[road], gap_min[road] = self._control_vehicles(act, road, x, y, heading, v_limit, s, v, states)
            if (~road).any():
                accel[~road], gap_min[~road] = self._control_sidewalk(act, road, x, y, heading, v_limit, s, v, clocks)
            ds, v_new = _advance(v[act], accel, dt, gap_min)
            s[act] += ds
            v[act] = v_new
            status[act[s[act] >= self.paths.length_m[plan.path[act]] - 0.05]] = 2  # reached a road end
            np.minimum(s, self.paths.length_m[plan.path], out=s)
        # Cars on the map over the whole window may become IVs.
        candidate = (plan.object_class == ObjectClass.CAR) & rec_valid.all(axis=0)
        return _Track(plan, rec_x, rec_y, rec_yaw, rec_s, rec_valid, candidate)

    def _spawn_vehicles(self, t_s: float, queues: list[list[int]], status: npt.NDArray[np.int8], s: NDArrayFloat, v: NDArrayFloat) -> None:
        """Enter each road end's next vehicle once it is due and there is room on the first link."""
        plan = self.plan
        first_link_m = self.segment_start_s[:, 1]
        active = np.flatnonzero(status[: self.n_vehicles] == 1)
        for e, queue in enumerate(queues):
            if not queue or plan.spawn_time_s[queue[0]] > t_s + 1e-9:
                continue
            on_link = active[(self.entry[active] == e) & (s[active] < first_link_m[active])]
            _enter_queue_head(queue, on_link, plan, self.traffic, s, v, status)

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
        states: NDArrayInt,
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        """IDM acceleration and hard gap of the active road vehicles, (M,) each."""
        plan, traffic, layout = self.plan, self.traffic, self.grid.road
        idx = act[road]  # vehicle agents come first, so an agent index is also its route's row
        sm, vm = s[idx], v[idx]
        lm, wm = plan.size_m[idx, 0], plan.size_m[idx, 1]
        a_max = plan.max_accel_mps2[idx]
        hw, s0, sab = plan.time_headway_s[idx], plan.min_gap_m[idx], np.sqrt(a_max * plan.comfort_decel_mps2[idx])
        cx, cy, ch = x[road], y[road], heading[road]
        front = sm + 0.5 * lm
        rows = np.arange(idx.size)

        # The next intersection on the route: the first whose connector the front has not left.
        ahead = self.clear_s[idx] > front[:, None]
        has_next = ahead.any(axis=1)
        nxt = np.argmax(ahead, axis=1)
        node, axis = self.node[idx, nxt], self.axis[idx, nxt]
        dist_stop = self.stop_s[idx, nxt] - front
        # Stop line at yellow/red (if the vehicle can still stop comfortably) and at green while
        # vehicles of the other axis still clear the box.
        node_xy = self.grid.node_xy_m[np.maximum(node, 0)]
        box_m = layout.turn_start_m + 1.0
        inside = has_next & (dist_stop < 0.0) & (np.abs(cx - node_xy[:, 0]) < box_m) & (np.abs(cy - node_xy[:, 1]) < box_m)
        occupied = np.zeros((self.grid.n_nodes, 2), dtype=np.bool_)
        occupied[node[inside], axis[inside]] = True
        can_stop = dist_stop >= vm**2 / (2.0 * traffic.yellow_decel_mps2) - 0.5
        hold = (states[np.maximum(node, 0), axis] != _GREEN) | occupied[np.maximum(node, 0), 1 - axis]
        gap_stop = np.where(has_next & (dist_stop > -0.3) & can_stop & hold, dist_stop, np.inf)

        # Interactions only between vehicles close enough to matter (the grid has hundreds):
        # pairs i, j with j within the corridor's range, plus box lengths.
        reach_m = traffic.corridor_range_m + 15.0
        i, j = _near_pairs(cx, cy, reach_m)
        # Lane leaders: j's centre on i's current segment ahead of it, or on one of the next two
        # segments of i's route, measured along i's path.
        seg_start = self.segment_start_s[idx]
        cur = np.sum(seg_start <= sm[:, None], axis=1) - 1
        seg_j, u_j = self.segment[idx, cur][j], (sm - seg_start[rows, cur])[j]
        half_sum = 0.5 * (lm[i] + lm[j])
        gap_lane = np.full(i.size, np.inf)
        for o in range(3):
            pos = np.minimum(cur[i] + o, seg_start.shape[1] - 1)
            along = seg_start[i, pos] + u_j
            lead = (self.segment[idx[i], pos] == seg_j) & (along > sm[i])
            gap_lane = np.minimum(gap_lane, np.where(lead, along - sm[i] - half_sum, np.inf))
        # Boxes ahead along the heading: cross traffic clearing a box, a leader turning off.
        gap_corr, v_corr, hit = _corridor_pairs(cx[i], cy[i], ch[i], lm[i], wm[i], cx[j], cy[j], ch[j], vm[j], lm[j], wm[j], traffic)
        gap_corr = np.where(hit, gap_corr, np.inf)
        pair_ratio = np.maximum(
            _idm_ratio(vm[i], vm[j], gap_lane, hw[i], s0[i], sab[i]), _idm_ratio(vm[i], v_corr, gap_corr, hw[i], s0[i], sab[i])
        )
        ratio_pairs, gap_pairs = np.zeros(idx.size), np.full(idx.size, np.inf)
        np.maximum.at(ratio_pairs, i, pair_ratio)
        np.minimum.at(gap_pairs, i, np.minimum(gap_lane, gap_corr))

        # People on a crosswalk (off the sidewalks) on or about to step onto the path ahead of a
        # vehicle near them.
        px, py, ph = x[~road], y[~road], heading[~road]
        # On a crosswalk or about to step onto one: near a side street, along one's walking axis.
        horizontal = self.line_horizontal[act[~road] - self.n_vehicles]
        to_side_street = np.where(
            horizontal,
            np.min(np.abs(px[:, None] - self.grid.column_x_m[None, :]), axis=1),
            np.min(np.abs(py[:, None] - self.grid.row_y_m[None, :]), axis=1),
        )
        near = to_side_street < layout.curb_m + 2.5
        gap_side = np.full(idx.size, np.inf)
        if near.any():
            px, py, ph, pv = px[near], py[near], ph[near], v[act[~road]][near]
            probe_m = traffic.side_check_points * traffic.side_check_spacing_m + 10.0
            close = np.any((np.abs(cx[:, None] - px[None, :]) < probe_m) & (np.abs(cy[:, None] - py[None, :]) < probe_m), axis=1)
            if close.any():
                gap_side[close] = _people_on_path_gaps(
                    self.paths, traffic, plan.path[idx[close]], sm[close], lm[close], wm[close], px, py, ph, pv, n_ahead=4
                )

        ratio = np.maximum(ratio_pairs, _idm_ratio(vm, 0.0, np.minimum(gap_stop + s0, gap_side), hw, s0, sab))
        v0 = np.maximum(np.minimum(plan.desired_speed_mps[idx], v_limit[road]), 0.5)
        accel = _idm_accel(vm, v0, ratio, a_max, traffic.hard_decel_mps2)
        leader = np.minimum(gap_pairs, gap_side)
        return accel, np.minimum(leader, gap_stop + 0.25)

    def _control_sidewalk(
        self,
        act: NDArrayInt,
        road: NDArrayBool,
        x: NDArrayFloat,
        y: NDArrayFloat,
        heading: NDArrayFloat,
        v_limit: NDArrayFloat,
        s: NDArrayFloat,
        v: NDArrayFloat,
        clocks: NDArrayFloat,
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        """People keep their speed, and wait at the curb of the next side street unless they may cross now. (Q,) each."""
        plan = self.plan
        idx = act[~road]
        line = idx - self.n_vehicles
        rows = np.arange(idx.size)
        front = s[idx] + 0.5 * plan.size_m[idx, 0]
        ahead = self.cross_end_s[line] > front[:, None]
        crosses = ahead.any(axis=1)
        nxt = np.argmax(ahead, axis=1)
        start = np.where(crosses, self.cross_start_s[line, nxt], np.inf)
        gate_s = start - 0.6
        before_gate = crosses & (front < gate_s + 0.2)
        cross_time_s = np.where(crosses, self.cross_end_s[line, nxt] - np.where(crosses, start, 0.0), 0.0) / plan.desired_speed_mps[idx]
        node = self.cross_node[line, nxt]
        # Whoever can no longer stop comfortably at the gate when the crossing time runs out goes on
        # (as a vehicle at the yellow), and the crosswalk's traffic is judged in time to stop.
        stop_m = v[idx] ** 2 / (2.0 * plan.comfort_decel_mps2[idx])
        committed = before_gate & (gate_s - front < stop_m - 0.2)
        allowed = _crossing_allowed(self.signals, clocks[node, self.cross_axis[line]], cross_time_s) | committed
        decide_m = 3.0 + stop_m
        deciding = before_gate & allowed & (gate_s - front < decide_m)
        if deciding.any() and road.any():
            # ... and only if no vehicle is on the crosswalk or about to be.
            which = rows[deciding]
            occupied = _crosswalk_busy(
                self.paths,
                plan,
                self.traffic,
                act[road],
                s,
                v,
                self.cross_a_xy[line[which], nxt[which]],
                self.cross_b_xy[line[which], nxt[which]],
                n_horizons=13,  # every 0.25 s: a fast vehicle's capsule never skips the crosswalk
            )
            allowed[which[occupied]] = False
        gap = np.where(before_gate & ~allowed, gate_s - front, np.inf)
        return _sidewalk_accel(plan, idx, v, v_limit[~road], gap, x[~road], y[~road], heading[~road], self.traffic)
