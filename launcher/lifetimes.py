"""When each vehicle of a run lives: its lifetime [join_s, leave_s) in scenario time.

Scenario time is seconds after the scenario's first frame. By default a vehicle lives while its
scenario object exists: from the object's first valid frame to its last one, the span where its
pose can be interpolated (on a recorded log a virtual IV's track may start late or end early); a [[vehicle]] table of a fleet
file overrides either end with `join_s` / `leave_s`. A vehicle whose lifetime is the whole
scenario runs as if lifetimes did not exist.

The launcher starts a vehicle's process at its join (lockstep: at launch, its first cycle held
until the emulation reaches its join; launcher/emulation.py) and stops it at its leave: it sends
its final records, and its status is `left`, not `died`. Its cycles are those captured within its
lifetime (`lifetime_schedule`), numbered from 0.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from vehicle_agent.scenario.model import NS_PER_S, Scenario
from vehicle_agent.schedule import CycleSchedule


@dataclasses.dataclass(frozen=True)
class Lifetime:
    """A vehicle's lifetime in scenario time; `leave_s` None: it lives to the scenario's end."""

    join_s: float = 0.0
    leave_s: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.join_s) and self.join_s >= 0.0):
            raise ValueError(f"join_s must be a finite number >= 0, got {self.join_s}")
        if self.leave_s is not None and not (math.isfinite(self.leave_s) and self.leave_s > self.join_s):
            raise ValueError(f"leave_s must be a finite number above join_s ({self.join_s}), got {self.leave_s}")

    @property
    def joins_late(self) -> bool:
        return self.join_s > 0.0

    @property
    def leaves_early(self) -> bool:
        return self.leave_s is not None

    @property
    def whole_run(self) -> bool:
        return not self.joins_late and not self.leaves_early

    def join_gps_ns(self, scenario: Scenario) -> int:
        return int(scenario.timestamps_ns[0]) + int(round(self.join_s * NS_PER_S))

    def leave_gps_ns(self, scenario: Scenario) -> int | None:
        return None if self.leave_s is None else int(scenario.timestamps_ns[0]) + int(round(self.leave_s * NS_PER_S))

    def to_json(self, scenario: Scenario) -> dict[str, Any]:
        """{join_s, leave_s} for metrics.json and the launcher log (leave_s: the scenario's end when it stays)."""
        return {"join_s": self.join_s, "leave_s": self.leave_s if self.leave_s is not None else scenario_end_s(scenario)}


def scenario_end_s(scenario: Scenario) -> float:
    """The scenario time of its last frame."""
    return (int(scenario.timestamps_ns[-1]) - int(scenario.timestamps_ns[0])) / NS_PER_S


def object_lifetime(scenario: Scenario, object_id: int) -> Lifetime:
    """The span during which the object exists: its first valid frame to its last (leave_s None:
    valid in the scenario's last frame). ValueError when it exists in fewer than two frames."""
    frames = np.flatnonzero(scenario.valid[:, scenario.index_of(object_id)])
    if frames.size < 2:
        raise ValueError(f"object {object_id} exists in {frames.size} frames of scenario {scenario.name!r}: too few to be a vehicle")
    t = scenario.timestamps_ns
    join_s = (int(t[frames[0]]) - int(t[0])) / NS_PER_S
    last = int(frames[-1])
    leave_s = None if last == scenario.n_frames - 1 else (int(t[last]) - int(t[0])) / NS_PER_S
    return Lifetime(join_s, leave_s)


def resolve_lifetime(scenario: Scenario, object_id: int, join_s: float | None, leave_s: float | None, where: str) -> Lifetime:
    """The vehicle's lifetime: its object's span, either end overridden by the fleet file's
    `join_s` / `leave_s`; ValueError naming `where` when it is not inside the scenario."""
    default = object_lifetime(scenario, object_id)
    end_s = scenario_end_s(scenario)
    join = default.join_s if join_s is None else join_s
    leave = default.leave_s if leave_s is None else leave_s
    if join_s is not None and not (math.isfinite(join_s) and 0.0 <= join_s < end_s):
        raise ValueError(f"{where}: join_s must be in [0, {end_s:g}) s, inside scenario {scenario.name!r}; got {join_s}")
    if leave_s is not None and not (math.isfinite(leave_s) and 0.0 < leave_s <= end_s):
        raise ValueError(f"{where}: leave_s must be in (0, {end_s:g}] s, inside scenario {scenario.name!r}; got {leave_s}")
    if leave is not None and leave <= join:
        raise ValueError(f"{where}: the vehicle must join before it leaves, got join_s {join:g} and leave_s {leave:g}")
    if leave is not None and leave >= end_s:
        leave = None  # leaving at the last frame is staying to the end
    return Lifetime(join, leave)


def lifetime_schedule(schedule: CycleSchedule, lifetime: Lifetime, scenario: Scenario, vehicle: str) -> CycleSchedule:
    """The cycles of `schedule` captured within the lifetime (the whole schedule for a whole-run
    vehicle); ValueError when none is."""
    if lifetime.whole_run:
        return schedule
    capture = schedule.capture_gps_ns
    keep = capture >= lifetime.join_gps_ns(scenario)
    leave_ns = lifetime.leave_gps_ns(scenario)
    if leave_ns is not None:
        keep &= capture < leave_ns
    if not keep.any():
        raise ValueError(f"vehicle {vehicle!r} has no cycle within its lifetime {lifetime.join_s:g}-{lifetime.leave_s} s")
    return CycleSchedule(capture[keep], schedule.start_gps_ns[keep], schedule.end_gps_ns[keep])
