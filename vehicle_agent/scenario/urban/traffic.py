"""The microscopic traffic simulation of the urban scene (`_UrbanSimulation`) and its recorded
window (`_Track`).

Motion comes from this small simulation (steps of <= 0.1 s in the recorded window, 0.2 s in the
warm-up before it):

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

Traffic is warmed up before the recorded window so that queues exist at frame 0.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt

from vehicle_agent.scenario.model import ObjectClass
from vehicle_agent.scenario.urban.layout import _LEFT, _N_APPROACHES, UrbanLayout, _wrap
from vehicle_agent.scenario.urban.road_users import TrafficConfig
from vehicle_agent.scenario.urban.routes import _AgentPlan, _PathTable, _plan_agents
from vehicle_agent.scenario.urban.signals import _GREEN, SignalPlan
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt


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


def _idm_ratio(
    v: NDArrayFloat,
    v_lead: NDArrayFloat | float,
    gap_m: NDArrayFloat,
    headway_s: NDArrayFloat,
    min_gap_m: NDArrayFloat,
    sqrt_ab: NDArrayFloat,
) -> NDArrayFloat:
    """IDM interaction term s*/s (broadcasting); its square is subtracted from the free-road term."""
    s_star = min_gap_m + np.maximum(0.0, v * headway_s + v * (v - v_lead) / (2.0 * sqrt_ab))
    return s_star / np.maximum(gap_m, 0.05)


def _idm_accel(v: NDArrayFloat, v0: NDArrayFloat, ratio: NDArrayFloat, a_max: NDArrayFloat, hard_decel_mps2: float) -> NDArrayFloat:
    return np.clip(a_max * (1.0 - (v / v0) ** 4 - ratio**2), -hard_decel_mps2, a_max)


def _corridor_gaps(
    cx: NDArrayFloat,
    cy: NDArrayFloat,
    ch: NDArrayFloat,
    vm: NDArrayFloat,
    lm: NDArrayFloat,
    wm: NDArrayFloat,
    traffic: TrafficConfig,
    pass_by: NDArrayBool,
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """(M, M) gap from each vehicle's front to the boxes ahead in a corridor along its heading
    (cross traffic, lane shifts, a leader on another path), and those boxes' speed along it.

    `pass_by` (M, M) marks pairs that pass each other by construction and never block.
    """
    gap_corr, v_corr, hit = _corridor_pairs(
        cx[:, None],
        cy[:, None],
        ch[:, None],
        lm[:, None],
        wm[:, None],
        cx[None, :],
        cy[None, :],
        ch[None, :],
        vm[None, :],
        lm[None, :],
        wm[None, :],
        traffic,
    )
    hit &= ~pass_by
    np.fill_diagonal(hit, False)
    return np.where(hit, gap_corr, np.inf), v_corr


def _corridor_pairs(
    xi: NDArrayFloat,
    yi: NDArrayFloat,
    hi: NDArrayFloat,
    li: NDArrayFloat,
    wi: NDArrayFloat,
    xj: NDArrayFloat,
    yj: NDArrayFloat,
    hj: NDArrayFloat,
    vj: NDArrayFloat,
    lj: NDArrayFloat,
    wj: NDArrayFloat,
    traffic: TrafficConfig,
) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayBool]:
    """Elementwise over (broadcast) pairs of vehicles i, j: the gap from i's front to j's box
    along i's heading, j's speed along it, and whether j is in i's corridor ahead."""
    # Box j's centre and half extents in i's frame.
    cos_h, sin_h = np.cos(hi), np.sin(hi)
    dx, dy = xj - xi, yj - yi
    lon, lat = dx * cos_h + dy * sin_h, -dx * sin_h + dy * cos_h
    dh = _wrap(hj - hi)
    c_dh, s_dh = np.abs(np.cos(dh)), np.abs(np.sin(dh))
    lon_ext = 0.5 * (c_dh * lj + s_dh * wj)
    lat_ext = 0.5 * (s_dh * lj + c_dh * wj)
    half = 0.5 * wi + traffic.corridor_margin_m + lat_ext
    gap_corr = lon - lon_ext - 0.5 * li
    hit = (lon > 0.0) & (np.abs(lat) < half) & (gap_corr < traffic.corridor_range_m)
    hit &= np.abs(dh) < traffic.max_heading_diff_rad
    return gap_corr, np.maximum(vj * np.cos(dh), 0.0), hit


def _people_on_path_gaps(
    paths: _PathTable,
    traffic: TrafficConfig,
    path: NDArrayInt,
    sm: NDArrayFloat,
    lm: NDArrayFloat,
    wm: NDArrayFloat,
    px: NDArrayFloat,
    py: NDArrayFloat,
    ph: NDArrayFloat,
    pv: NDArrayFloat,
    n_ahead: int = 1,
) -> NDArrayFloat:
    """(M,) distance from each vehicle's front to the first of the (Q,) people at px, py (heading
    ph, speed pv) on, or about to step onto, the vehicle's own path ahead.

    Checked against points on the vehicle's own path (a straight corridor would look across
    the crosswalk while turning), for each person's position now and a moment later.
    """
    ahead_s = pv * traffic.side_lookahead_s
    # The person now and at `n_ahead` points up to the lookahead (several for fast crossers).
    qx = np.concatenate([px] + [px + (k / n_ahead) * ahead_s * np.cos(ph) for k in range(1, n_ahead + 1)])
    qy = np.concatenate([py] + [py + (k / n_ahead) * ahead_s * np.sin(ph) for k in range(1, n_ahead + 1)])
    ahead_m = np.arange(1, traffic.side_check_points + 1) * traffic.side_check_spacing_m  # (K,)
    probe_s = (sm + 0.5 * lm)[:, None] + ahead_m[None, :]
    sx, sy, *_ = paths.lookup(np.repeat(path, ahead_m.size), probe_s.ravel())
    d2 = (qx[None, :] - sx[:, None]) ** 2 + (qy[None, :] - sy[:, None]) ** 2  # (M * K, 2Q)
    radius = np.repeat(0.5 * wm + traffic.side_clearance_m, ahead_m.size)
    blocked = np.any(d2 < radius[:, None] ** 2, axis=1).reshape(sm.size, ahead_m.size)
    return np.where(blocked.any(axis=1), ahead_m[np.argmax(blocked, axis=1)] - traffic.side_check_spacing_m, np.inf)


def _crosswalk_busy(
    paths: _PathTable,
    plan: _AgentPlan,
    traffic: TrafficConfig,
    vehicles: NDArrayInt,
    s: NDArrayFloat,
    v: NDArrayFloat,
    a_xy: NDArrayFloat,
    b_xy: NDArrayFloat,
    n_horizons: int = 5,
) -> NDArrayBool:
    """(C,) whether a vehicle box (a capsule of three discs) is within reach of each (C, 2)
    crosswalk segment a-b now or during the next seconds (at `n_horizons` instants), driving on
    at its speed."""
    horizon_s = np.linspace(0.0, traffic.crossing_lookahead_s, n_horizons)
    path = np.repeat(plan.path[vehicles], horizon_s.size)
    future_s = (s[vehicles][:, None] + v[vehicles][:, None] * horizon_s[None, :]).ravel()
    cx, cy, h, _ = paths.lookup(path, future_s)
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


def _sidewalk_leader_gaps(
    x: NDArrayFloat, y: NDArrayFloat, heading: NDArrayFloat, length: NDArrayFloat, width: NDArrayFloat
) -> NDArrayFloat:
    """(Q, Q) gap from each walker/cyclist to those ahead of it, going the same way, in its lane."""
    dx, dy = x[None, :] - x[:, None], y[None, :] - y[:, None]
    cos_h, sin_h = np.cos(heading)[:, None], np.sin(heading)[:, None]
    lon, lat = dx * cos_h + dy * sin_h, -dx * sin_h + dy * cos_h
    same_way = np.cos(heading[None, :] - heading[:, None]) > 0.7
    ahead = same_way & (lon > 0.0) & (np.abs(lat) < 0.5 * (width[:, None] + width[None, :]) + 0.1) & (lon < 15.0)
    return np.where(ahead, lon - 0.5 * (length[:, None] + length[None, :]), np.inf)


def _enter_queue_head(
    queue: list[int],
    on_road: NDArrayInt,
    plan: _AgentPlan,
    traffic: TrafficConfig,
    s: NDArrayFloat,
    v: NDArrayFloat,
    status: npt.NDArray[np.int8],
) -> None:
    """Enter the due vehicle at the head of `queue` at its road's start (s = 0) if the last of the
    vehicles `on_road` (active, on the same entry) leaves room, at a speed that keeps a safe
    headway behind it; else it waits."""
    j = queue[0]
    gap_m, lead_v = math.inf, math.inf
    if on_road.size:
        last = on_road[np.argmin(s[on_road])]
        gap_m = s[last] - 0.5 * plan.size_m[last, 0] - 0.5 * plan.size_m[j, 0]
        lead_v = v[last]
    if gap_m < traffic.min_spawn_gap_m:
        return
    safe_v = max(0.0, (gap_m - plan.min_gap_m[j]) / plan.time_headway_s[j])
    v[j] = min(plan.desired_speed_mps[j], safe_v, lead_v + 1.0)
    s[j] = 0.0
    status[j] = 1
    queue.pop(0)


def _advance(v: NDArrayFloat, accel: NDArrayFloat, dt: float, gap_min: NDArrayFloat) -> tuple[NDArrayFloat, NDArrayFloat]:
    """(ds, v_new) of a ballistic step; the cap on the step keeps boxes from interpenetrating."""
    v_new = v + accel * dt
    ds = np.where(v_new < 0.0, v**2 / (2.0 * np.maximum(-accel, 1e-9)), 0.5 * (v + v_new) * dt)
    v_new = np.maximum(v_new, 0.0)
    cap = np.maximum(gap_min - 0.25, 0.0)
    v_new = np.where(ds > cap, np.minimum(v_new, cap / dt), v_new)
    return np.minimum(ds, cap), v_new


def _crossing_allowed(signals: SignalPlan, since_green_s: NDArrayFloat, cross_time_s: NDArrayFloat) -> NDArrayBool:
    """Whether a person may step onto a crosswalk now, `since_green_s` after the parallel green began.

    From the all-red before the parallel green (a leading interval gets people off the turning
    vehicles' exit lanes sooner) until that green ends, and only if the crossing ends before
    the cross traffic's green.
    """
    since_green_s = np.where(
        since_green_s >= 2.0 * signals.half_cycle_s - signals.all_red_s, since_green_s - 2.0 * signals.half_cycle_s, since_green_s
    )
    return (since_green_s <= signals.green_s) & (since_green_s + cross_time_s <= signals.half_cycle_s - 0.5)


def _sidewalk_accel(
    plan: _AgentPlan,
    idx: NDArrayInt,
    v: NDArrayFloat,
    v_limit: NDArrayFloat,
    gap: NDArrayFloat,
    x: NDArrayFloat,
    y: NDArrayFloat,
    heading: NDArrayFloat,
    traffic: TrafficConfig,
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """IDM acceleration and hard gap, (Q,) each, of the people `idx` (at x, y, heading) that must
    stop `gap` ahead (a curb they may not cross yet) and follow whoever walks ahead of them."""
    vq, s0, a_max = v[idx], plan.min_gap_m[idx], plan.max_accel_mps2[idx]
    sab, hw = np.sqrt(a_max * plan.comfort_decel_mps2[idx]), plan.time_headway_s[idx]
    # Follow whoever is ahead in the same direction close enough beside one's line to collide.
    gap_lead = _sidewalk_leader_gaps(x, y, heading, plan.size_m[idx, 0], plan.size_m[idx, 1])
    ratio = np.maximum(
        _idm_ratio(vq, 0.0, gap + s0, hw, s0, sab),
        _idm_ratio(vq[:, None], vq[None, :], gap_lead, hw[:, None], s0[:, None], sab[:, None]).max(axis=1),
    )
    v0 = np.maximum(np.minimum(plan.desired_speed_mps[idx], v_limit), 0.3)
    return _idm_accel(vq, v0, ratio, a_max, traffic.hard_decel_mps2), np.minimum(gap + 0.25, gap_lead.min(axis=1))


class _UrbanSimulation:
    """The time-stepped traffic simulation; `run` returns the recorded window."""

    def __init__(
        self,
        rng: np.random.Generator,
        duration_s: float,
        frame_rate_hz: float,
        n_frames: int,
        layout: UrbanLayout,
        signals: SignalPlan,
        traffic: TrafficConfig,
    ) -> None:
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
                accel[road], gap_min[road], lead_gap[act[road]] = self._control_vehicles(
                    act, road, x, y, heading, v_limit, s, v, lead_gap, states
                )
            if (~road).any():
                accel[~road], gap_min[~road] = self._control_sidewalk(act, road, x, y, heading, v_limit, s, v, clock)

            ds, v_new = _advance(v[act], accel, dt, gap_min)
            s[act] += ds
            v[act] = v_new

            gone = ~candidate[act] & (s[act] > meta.despawn_s[plan.path[act]])  # left the map
            status[act[gone]] = 2
            np.minimum(s, self.paths.length_m[plan.path], out=s)

        return _Track(plan, rec_x, rec_y, rec_yaw, rec_s, rec_valid, candidate)

    def _spawn_vehicles(self, t_s: float, queues: list[list[int]], status: npt.NDArray[np.int8], s: NDArrayFloat, v: NDArrayFloat) -> None:
        """Enter each approach's next vehicle at the road's far end once it is due and there is room."""
        plan = self.plan
        active = np.flatnonzero(status == 1)
        for k, queue in enumerate(queues):
            if not queue or plan.spawn_time_s[queue[0]] > t_s + 1e-9:
                continue
            _enter_queue_head(queue, active[self.meta.approach[plan.path[active]] == k], plan, self.traffic, s, v, status)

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

        # Opposing left turns pass each other by construction of the arcs.
        pass_by = (movement == _LEFT)[:, None] & (movement == _LEFT)[None, :] & (k[None, :] == (k[:, None] + 2) % 4)
        gap_corr, v_corr = _corridor_gaps(cx, cy, ch, vm, lm, wm, traffic, pass_by)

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

    def _sidewalk_user_gaps(
        self,
        act: NDArrayInt,
        road: NDArrayBool,
        x: NDArrayFloat,
        y: NDArrayFloat,
        heading: NDArrayFloat,
        v: NDArrayFloat,
        path: NDArrayInt,
        sm: NDArrayFloat,
        lm: NDArrayFloat,
        wm: NDArrayFloat,
    ) -> NDArrayFloat:
        """(M,) distance from each vehicle's front to the first pedestrian or cyclist on, or about
        to step onto, its path ahead.

        Checked against points on the vehicle's own path (a straight corridor would look across
        the crosswalk while turning), for each person's position now and a moment later.
        """
        layout = self.layout
        px, py, ph = x[~road], y[~road], heading[~road]
        near_road = (np.abs(px) < layout.curb_m + 1.5) | (np.abs(py) < layout.curb_m + 1.5)
        if not near_road.any():
            return np.full(sm.size, np.inf)
        pv = v[act[~road]][near_road]
        return _people_on_path_gaps(self.paths, self.traffic, path, sm, lm, wm, px[near_road], py[near_road], ph[near_road], pv)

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
        clock: NDArrayFloat,
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        """Pedestrians and cyclists keep their speed, and wait at the curb unless they may cross now. (Q,) each."""
        plan, meta, signals = self.plan, self.meta, self.signals
        idx = act[~road]
        path = plan.path[idx]
        front = s[idx] + 0.5 * plan.size_m[idx, 0]
        crosses = np.isfinite(meta.cross_start_s[path])
        gate_s = np.where(crosses, meta.cross_start_s[path] - 0.6, np.inf)
        before_gate = crosses & (front < gate_s + 0.2)
        axis = np.maximum(meta.cross_axis[path], 0)
        cross_time_s = (
            np.where(crosses, meta.cross_end_s[path] - np.where(crosses, meta.cross_start_s[path], 0.0), 0.0) / plan.desired_speed_mps[idx]
        )
        # Cross from the all-red before the parallel green (a leading interval gets people off the
        # turning vehicles' exit lanes sooner) until that green ends, and only if the crossing
        # ends before the cross traffic's green.
        allowed = _crossing_allowed(signals, clock[axis], cross_time_s)
        deciding = before_gate & allowed & (gate_s - front < 3.0)
        if deciding.any() and road.any():
            # ... and only if no vehicle is on the crosswalk or about to be.
            occupied = _crosswalk_busy(
                self.paths, plan, self.traffic, act[road], s, v, meta.cross_a_xy[path[deciding]], meta.cross_b_xy[path[deciding]]
            )
            allowed[np.flatnonzero(deciding)[occupied]] = False
        gap = np.where(before_gate & ~allowed, gate_s - front, np.inf)
        return _sidewalk_accel(plan, idx, v, v_limit[~road], gap, x[~road], y[~road], heading[~road], self.traffic)
