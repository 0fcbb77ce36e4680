"""Seeded procedural grid scene: a rows x cols grid of signalised intersections (`builtin:grid`).

The urban scene (vehicle_agent/scenario/urban/) scaled up, for runs with many IVs without
recorded data: intersections 150 m apart, each with the urban intersection's cross-section,
box and two-phase fixed-time signal (its own phase offset); vehicles entering at the road ends
drive through several intersections, going straight or turning right at each; pedestrians
and cyclists walk and ride along whole roads and cross the side streets with the parallel
green; parked vehicles line every block. The traffic is the urban scene's IDM simulation, whose
pieces it calls. K IVs (cars on the map for the whole window) come in groups around the
intersections; N other moving agents are kept, exactly.

- `network`: `GridLayout`, the vehicle routes and sidewalk lines;
- `simulation`: the time-stepped simulation over the network;
- `scene`: `generate_grid`, its limits, the IV choice, the parked vehicles and the assembly.
"""

from __future__ import annotations

from vehicle_agent.scenario.grid.network import GridLayout
from vehicle_agent.scenario.grid.scene import SCENARIO_NAME, generate_grid

__all__ = ["SCENARIO_NAME", "GridLayout", "generate_grid"]
