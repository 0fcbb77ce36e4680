"""Virtual intelligent vehicles: recorded vehicles of a real log promoted to IVs.

A real log has one recording vehicle. To study collaboration we let K recorded vehicles act
as IVs: the recording vehicle, plus the K-1 longest-lived vehicle tracks (cars, vans, trucks,
buses) that stay near it. "Near" means within `near_radius_m` of the recording vehicle (both
valid) in at least `near_fraction` of the recording's frames. Each IV then perceives the
scene from its own recorded pose through the same ray-casting occlusion and perception range
as in the built-in scenario (perception/detections.py SceneReplay; how much of each IV's view
that hides: perception/occlusion_summary.py); nothing here is specific to one dataset.

Ranking among eligible tracks: most valid frames first, then most frames near the recording
vehicle, then the smallest median distance to it, then the smallest object id (deterministic).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vehicle_agent.scenario.model import ObjectClass, Scenario
from vehicle_agent.typing import NDArrayBool

DEFAULT_N_IVS = 4
# The default perception range of a vehicle (launcher/fleet.py): an IV this close shares the
# recording vehicle's surroundings, so their views overlap and complement each other.
DEFAULT_NEAR_RADIUS_M = 50.0
DEFAULT_NEAR_FRACTION = 0.5
IV_CLASSES = (ObjectClass.CAR, ObjectClass.VAN, ObjectClass.TRUCK, ObjectClass.BUS)


@dataclasses.dataclass(frozen=True)
class IvSelection:
    """How many IVs to make and which recorded vehicles qualify."""

    n_ivs: int = DEFAULT_N_IVS  # K, the recording vehicle included
    near_radius_m: float = DEFAULT_NEAR_RADIUS_M
    near_fraction: float = DEFAULT_NEAR_FRACTION  # of the recording's frames

    def __post_init__(self) -> None:
        if isinstance(self.n_ivs, bool) or not isinstance(self.n_ivs, (int, np.integer)) or self.n_ivs < 1:
            raise ValueError(f"the number of IVs must be an integer of at least 1 (the recording vehicle), got {self.n_ivs!r}")
        if not self.near_radius_m > 0.0:
            raise ValueError(f"near_radius_m must be positive, got {self.near_radius_m}")
        if not 0.0 < self.near_fraction <= 1.0:
            raise ValueError(f"near_fraction must be in (0, 1], got {self.near_fraction}")


DEFAULT_SELECTION = IvSelection()


def choose_virtual_ivs(
    scenario: Scenario, recording_id: int, selection: IvSelection, eligible: NDArrayBool | None = None
) -> tuple[int, ...]:
    """Object ids of the IVs: the recording vehicle first, then up to K-1 others by rank.

    Args:
        scenario: the converted recording (its own iv_ids are ignored).
        recording_id: object id of the recording vehicle.
        selection: K and the nearness rule.
        eligible: optional (N,) mask of objects that may become IVs (e.g. no towed trailers);
            combined with the class rule (cars, vans, trucks, buses).

    Returns:
        Between 1 and K ids; fewer than K when the recording has too few qualifying vehicles.
    """
    recording = scenario.index_of(recording_id)
    candidates = np.isin(scenario.object_class, np.array([int(c) for c in IV_CLASSES]))
    if eligible is not None:
        if eligible.shape != (scenario.n_objects,):
            raise ValueError(f"eligible must have shape ({scenario.n_objects},), got {eligible.shape}")
        candidates &= eligible
    candidates[recording] = False

    both = scenario.valid & scenario.valid[:, recording : recording + 1]  # (T, N)
    distance_m = np.linalg.norm(scenario.xy - scenario.xy[:, recording : recording + 1], axis=-1)
    near_frames = np.count_nonzero(both & (distance_m <= selection.near_radius_m), axis=0)
    candidates &= near_frames >= selection.near_fraction * scenario.n_frames
    lifetime = np.count_nonzero(scenario.valid, axis=0)
    median_distance_m = np.nanmedian(np.where(both, distance_m, np.nan)[:, candidates], axis=0) if candidates.any() else np.zeros(0)

    rows = np.flatnonzero(candidates)
    # lexsort: last key is the primary one.
    order = np.lexsort((scenario.object_ids[rows], median_distance_m, -near_frames[rows], -lifetime[rows]))
    chosen = rows[order[: selection.n_ivs - 1]]
    return (int(recording_id), *(int(i) for i in scenario.object_ids[chosen]))


def with_virtual_ivs(scenario: Scenario, recording_id: int, selection: IvSelection, eligible: NDArrayBool | None = None) -> Scenario:
    """The scenario with its IVs chosen by `choose_virtual_ivs`."""
    return dataclasses.replace(scenario, iv_ids=choose_virtual_ivs(scenario, recording_id, selection, eligible))
