"""Choice of the intelligent vehicles (IVs) of the urban scene.

The IVs are ordinary cars of the simulated traffic, chosen afterwards: one per approach (round
robin beyond four), among the cars that are on their approach at frame 0, preferring those that
cross the whole intersection inside the window. Their exit roads run on far enough that they
never leave the map.
"""

from __future__ import annotations

import numpy as np

from vehicle_agent.scenario.urban.layout import _N_APPROACHES, UrbanLayout
from vehicle_agent.scenario.urban.road_users import TrafficConfig
from vehicle_agent.scenario.urban.routes import _RouteMeta
from vehicle_agent.scenario.urban.traffic import _Track
from vehicle_agent.typing import NDArrayInt

_TIER_NEVER_ENTERED = 3  # IV preference tiers: 0 best .. 3 never enters the box


def _select_ivs(
    rng: np.random.Generator, track: _Track, n_ivs: int, meta: _RouteMeta, layout: UrbanLayout, traffic: TrafficConfig
) -> tuple[NDArrayInt, int]:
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
    tier = np.where(
        crossed & (start_gap_m >= traffic.iv_min_approach_m), 0, np.where(crossed, 1, np.where(entered, 2, _TIER_NEVER_ENTERED))
    )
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
