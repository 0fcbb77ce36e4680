"""The intersection's two-phase fixed-time signal (`SignalPlan`) and its light states."""

from __future__ import annotations

import dataclasses

import numpy as np

from vehicle_agent.typing import NDArrayFloat, NDArrayInt

_GREEN, _YELLOW, _RED = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class SignalPlan:
    """Two-phase fixed-time signal: each axis gets green, yellow, all-red in turn."""

    green_s: float = 12.0
    yellow_s: float = 3.0
    all_red_s: float = 2.0

    def __post_init__(self) -> None:
        if min(self.green_s, self.yellow_s, self.all_red_s) <= 0.0:
            raise ValueError("signal phase durations must be positive")

    @property
    def half_cycle_s(self) -> float:
        return self.green_s + self.yellow_s + self.all_red_s

    def axis_clock_s(self, t_s: float, first_axis: int, offset_s: float) -> NDArrayFloat:
        """(2,) seconds since each axis's green began; `first_axis` turned green at t = -offset_s."""
        cycle = (t_s + offset_s) % (2.0 * self.half_cycle_s)
        clock = np.empty(2)
        clock[first_axis] = cycle
        clock[1 - first_axis] = (cycle - self.half_cycle_s) % (2.0 * self.half_cycle_s)
        return clock

    def axis_states(self, clock_s: NDArrayFloat) -> NDArrayInt:
        """(2,) light state per axis (green / yellow / red) from `axis_clock_s`."""
        return np.where(clock_s < self.green_s, _GREEN, np.where(clock_s < self.green_s + self.yellow_s, _YELLOW, _RED))
