"""Seeded procedural urban scene: a signalised four-way intersection full of occluders.

This is the built-in default scenario, generated at every launch. A four-way intersection at
the origin joins roads along x and y (right-hand traffic). Each road has one 3.5 m lane per
direction on either side of a painted median, parking lanes at both curbs, sidewalks with a
cycle track, and crosswalks. Near the intersection the median becomes a left-turn bay, so
that left-turners waiting for a gap do not hold up the through traffic behind them. A
two-phase fixed-time signal (N-S, then E-W; green, yellow, all-red) makes traffic queue and
start again; left turns are permissive and yield to oncoming traffic by gap acceptance.
Motion comes from a small microscopic traffic simulation; the intelligent vehicles (IVs) are
ordinary cars of it, chosen afterwards.

One concept per module, each importing only those above it:

- `layout`: approach and movement numbering, the geometry (`UrbanLayout`), path and angle helpers;
- `road_users`: box size and IDM behaviour per class (`ClassSpec`, `CLASS_SPECS`), demand and
  behaviour of the traffic (`TrafficConfig`);
- `signals`: the two-phase fixed-time signal (`SignalPlan`);
- `routes`: the lane and sidewalk paths, their attributes, and the plan of who enters which path when;
- `traffic`: the time-stepped IDM simulation and its recorded window;
- `ivs`: the choice of the IVs among the simulated cars;
- `parked`: the parked vehicles along the curbs;
- `scene`: `generate_urban`, the scene's name and defaults, and the assembly into a `Scenario`.
"""

from __future__ import annotations

from vehicle_agent.scenario.urban.layout import UrbanLayout
from vehicle_agent.scenario.urban.road_users import CLASS_SPECS, ClassSpec, TrafficConfig
from vehicle_agent.scenario.urban.scene import DEFAULT_LAYOUT, DEFAULT_SIGNALS, DEFAULT_TRAFFIC, SCENARIO_NAME, generate_urban
from vehicle_agent.scenario.urban.signals import SignalPlan

__all__ = [
    "CLASS_SPECS",
    "DEFAULT_LAYOUT",
    "DEFAULT_SIGNALS",
    "DEFAULT_TRAFFIC",
    "SCENARIO_NAME",
    "ClassSpec",
    "SignalPlan",
    "TrafficConfig",
    "UrbanLayout",
    "generate_urban",
]
