"""Vehicle lifetimes (launcher/lifetimes.py): from the scenario object's track or a fleet file's
join_s / leave_s, checked, and the cycles of a vehicle's timeline within them."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from launcher.fleet import FleetSpec, fleet_vehicles, resolve_agent_configs
from launcher.lifetimes import Lifetime, lifetime_schedule, object_lifetime, resolve_lifetime
from vehicle_agent.scenario.model import Scenario
from vehicle_agent.schedule import CycleSchedule

DT_NS = 100_000_000
N_FRAMES = 101  # 10 s


def _scenario() -> Scenario:
    """Three IVs over 10 s: 10 exists throughout, 20 from 2 s on, 30 until 5.9 s (its last frame)."""
    object_ids = np.array([10, 20, 30], dtype=np.int64)
    n = object_ids.size
    valid = np.ones((N_FRAMES, n), dtype=bool)
    valid[:20, 1] = False
    valid[60:, 2] = False
    position = np.zeros((N_FRAMES, n, 3))
    position[:, :, 0] = np.arange(n) * 10.0
    return Scenario(
        name="test:lifetimes",
        timestamps_ns=1_000 * DT_NS + np.arange(N_FRAMES, dtype=np.int64) * DT_NS,
        object_ids=object_ids,
        object_class=np.zeros(n, dtype=np.int64),
        size_m=np.tile([4.5, 1.8, 1.5], (n, 1)),
        position_m=position,
        yaw_rad=np.zeros((N_FRAMES, n)),
        velocity_mps=np.zeros((N_FRAMES, n, 2)),
        valid=valid,
        iv_ids=(10, 20, 30),
    )


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return _scenario()


def test_the_default_lifetime_is_while_the_object_exists(scenario: Scenario) -> None:
    assert object_lifetime(scenario, 10) == Lifetime(0.0, None) and Lifetime().whole_run
    assert object_lifetime(scenario, 20) == Lifetime(2.0, None)
    assert object_lifetime(scenario, 30) == Lifetime(0.0, 5.9)  # leaves at its last frame


def test_fleet_entries_override_either_end(scenario: Scenario) -> None:
    fleet = FleetSpec.parse(
        {
            "vehicle": [
                {"id": "a", "object_id": 10, "join_s": 4, "leave_s": 8.5},
                {"id": "b", "object_id": 20},
                {"id": "c", "object_id": 30, "leave_s": 3.0},
            ]
        }
    )
    vehicles = fleet_vehicles(fleet, scenario)
    assert [v.lifetime for v in vehicles] == [Lifetime(4.0, 8.5), Lifetime(2.0, None), Lifetime(0.0, 3.0)]
    configs = resolve_agent_configs(
        vehicles, run_id="r", scenario_path=Path("/s.npz"), router_endpoint="tcp/127.0.0.1:7447", mode="lockstep", seed=0
    )
    assert [c.join_s for c in configs] == [4.0, 2.0, 0.0]  # the agent takes no packet from long before its join
    assert vehicles[0].lifetime.to_json(scenario) == {"join_s": 4.0, "leave_s": 8.5}
    assert vehicles[1].lifetime.to_json(scenario) == {"join_s": 2.0, "leave_s": 10.0}  # to the scenario's end


def test_leaving_at_the_last_frame_is_staying(scenario: Scenario) -> None:
    assert resolve_lifetime(scenario, 10, None, 10.0, "here") == Lifetime(0.0, None)


@pytest.mark.parametrize(
    ("entry", "match"),
    [
        ({"join_s": -1.0}, r"#1: join_s must be in \[0, 10\) s, inside scenario 'test:lifetimes'; got -1.0"),
        ({"join_s": 10.0}, r"join_s must be in \[0, 10\) s"),
        ({"leave_s": 12.0}, r"#1: leave_s must be in \(0, 10\] s"),
        ({"leave_s": 0.0}, r"leave_s must be in \(0, 10\] s"),
        ({"join_s": 5.0, "leave_s": 5.0}, r"#1: the vehicle must join before it leaves, got join_s 5 and leave_s 5"),
        ({"object_id": 30, "join_s": 7.0}, r"must join before it leaves, got join_s 7 and leave_s 5.9"),  # its object left at 5.9 s
        ({"join_s": "soon"}, r"#1: join_s must be a number of seconds in scenario time, got 'soon'"),
        ({"leave_s": True}, r"leave_s must be a number of seconds"),
        ({"join_s": float("nan")}, r"join_s must be in"),
    ],
    ids=["negative", "at-end", "past-end", "zero-leave", "empty", "after-object-left", "text", "bool", "nan"],
)
def test_bad_lifetimes_name_the_table_and_the_key(entry: dict[str, Any], match: str, scenario: Scenario) -> None:
    table = {"id": "a", "object_id": 10} | entry
    with pytest.raises(ValueError, match=match):
        fleet_vehicles(FleetSpec.parse({"vehicle": [table]}, "fleet file f.toml"), scenario)


def test_lifetimes_belong_to_vehicles_not_defaults(scenario: Scenario) -> None:
    with pytest.raises(ValueError, match=r"\[defaults\]: join_s is a vehicle's own; give it in its \[\[vehicle\]\] table"):
        FleetSpec.parse({"defaults": {"join_s": 1.0}})


def test_a_timeline_keeps_the_cycles_captured_within_the_lifetime(scenario: Scenario) -> None:
    t0 = int(scenario.timestamps_ns[0])
    captures = t0 + 25_000_000 + np.arange(100, dtype=np.int64) * DT_NS  # phase 25 ms
    schedule = CycleSchedule.from_captures(captures, np.full(100, 10_000_000))
    assert lifetime_schedule(schedule, Lifetime(), scenario, "a") is schedule
    kept = lifetime_schedule(schedule, Lifetime(4.0, 8.0), scenario, "a")
    assert kept.n_cycles == 40 and int(kept.capture_gps_ns[0]) == t0 + 4_025_000_000
    assert int(kept.capture_gps_ns[-1]) == t0 + 7_925_000_000
    np.testing.assert_array_equal(kept.end_gps_ns, schedule.end_gps_ns[40:80])  # the same draws: nothing is redrawn
    with pytest.raises(ValueError, match="vehicle 'a' has no cycle within its lifetime"):
        lifetime_schedule(schedule, Lifetime(4.0, 4.02), scenario, "a")


def test_an_object_of_one_frame_cannot_be_a_vehicle(scenario: Scenario) -> None:
    valid = scenario.valid.copy()
    valid[:, 0] = False
    valid[5, 0] = True
    with pytest.raises(ValueError, match="object 10 exists in 1 frames of scenario 'test:lifetimes': too few to be a vehicle"):
        object_lifetime(dataclasses.replace(scenario, valid=valid), 10)
