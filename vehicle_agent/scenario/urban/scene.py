"""`generate_urban`: the seeded built-in urban scene, its name and default parameters, and the
assembly of the simulated, chosen and parked vehicles into a `Scenario`."""

from __future__ import annotations

import math

import numpy as np

from vehicle_agent.scenario.model import NS_PER_S, Scenario
from vehicle_agent.scenario.urban.ivs import _TIER_NEVER_ENTERED, _select_ivs
from vehicle_agent.scenario.urban.layout import _N_APPROACHES, UrbanLayout, road_layout
from vehicle_agent.scenario.urban.parked import _Parked, _place_parked
from vehicle_agent.scenario.urban.road_users import TrafficConfig
from vehicle_agent.scenario.urban.signals import SignalPlan
from vehicle_agent.scenario.urban.traffic import _Track, _UrbanSimulation
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

SCENARIO_NAME = "builtin:urban"
# Mixed into every seed so that this generator's random stream differs from any other
# consumer of the same run seed ("URBAN" in ASCII).
_SEED_KEY = 0x55_52_42_41_4E
_MAX_ATTEMPTS = 3

DEFAULT_LAYOUT = UrbanLayout()
DEFAULT_SIGNALS = SignalPlan()
DEFAULT_TRAFFIC = TrafficConfig()
MAX_IVS = 2 * _N_APPROACHES  # IVs are cars on their approach at the start, at most two per approach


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
    if not 1 <= n_ivs <= MAX_IVS:
        raise ValueError(f"n_ivs must be between 1 and {MAX_IVS}, got {n_ivs}")
    n_frames = math.floor(duration_s * frame_rate_hz + 1e-9) + 1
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
    if best is None:  # attempts >= 1: unreachable unless the loop above changes
        raise RuntimeError("the urban scene ran no simulation attempt")
    _, rng, track, iv_index = best
    parked = _place_parked(rng, layout, traffic)
    return _assemble(track, iv_index, parked, frame_rate_hz, start_time_ns, traffic, layout)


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


def _assemble(
    track: _Track,
    iv_index: NDArrayInt,
    parked: _Parked,
    frame_rate_hz: float,
    start_time_ns: int,
    traffic: TrafficConfig,
    layout: UrbanLayout | None = None,
    name: str = SCENARIO_NAME,
) -> Scenario:
    """The scenario of a simulated track (layout: the road map the scenario carries, for pictures; None: none)."""
    plan = track.plan
    n_frames = track.valid.shape[0]
    is_iv = np.zeros(plan.path.size, dtype=np.bool_)
    is_iv[iv_index] = True
    min_frames = max(2, round(traffic.min_valid_s * frame_rate_hz))
    others = np.flatnonzero(~is_iv & (track.valid.sum(axis=0) >= min_frames))
    # IVs first (in selection order), then the others by appearance, then the parked vehicles.
    order = np.concatenate([iv_index, others[np.lexsort((others, np.argmax(track.valid[:, others], axis=0)))]])

    n_parked = parked.object_class.size
    size = np.concatenate([plan.size_m[order], parked.size_m])
    valid = np.concatenate([track.valid[:, order], np.ones((n_frames, n_parked), dtype=np.bool_)], axis=1)
    xy = np.concatenate(
        [np.stack([track.x_m[:, order], track.y_m[:, order]], axis=2), np.broadcast_to(parked.xy_m, (n_frames, n_parked, 2))], axis=1
    )
    xy = np.where(valid[..., None], xy, 0.0)
    yaw = np.where(valid, np.concatenate([track.yaw_rad[:, order], np.broadcast_to(parked.yaw_rad, (n_frames, n_parked))], axis=1), 0.0)
    z = np.where(valid, 0.5 * size[None, :, 2], 0.0)  # flat ground: boxes stand on z = 0
    timestamps = start_time_ns + np.round(np.arange(n_frames) * (NS_PER_S / frame_rate_hz)).astype(np.int64)
    return Scenario(
        name=name,
        timestamps_ns=np.asarray(timestamps, dtype=np.int64),
        object_ids=np.arange(order.size + n_parked, dtype=np.int64),
        object_class=np.concatenate([plan.object_class[order], parked.object_class]).astype(np.int64),
        size_m=np.ascontiguousarray(size, dtype=np.float64),
        position_m=np.ascontiguousarray(np.concatenate([xy, z[..., None]], axis=2), dtype=np.float64),
        yaw_rad=np.ascontiguousarray(yaw, dtype=np.float64),
        velocity_mps=_finite_difference_velocity(xy, valid, 1.0 / frame_rate_hz),
        valid=np.ascontiguousarray(valid),
        iv_ids=tuple(range(iv_index.size)),
        road=road_layout(layout) if layout is not None else None,
    )
