"""Vehicles that join and leave during a run (launcher/lifetimes.py), with real processes: in
lockstep, one vehicle joins at 4 s and another leaves at 8 s of the default scenario's first
12 s (fleet-file join_s / leave_s), twice with the same seed; in realtime, the lifetimes are
those of the vehicles' scenario objects (one appears late, one disappears early)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from launcher.evaluation.evaluate import load_vehicle_outputs
from tests.integration.support import builtin_excerpt, launch, launch_concurrently, launcher_event, read_metrics
from vehicle_agent.scenario.model import NS_PER_S, Scenario

pytestmark = pytest.mark.integration

EXCERPT_S = 12.0
JOIN_S, LEAVE_S = 4.0, 8.0
COMPARED_KEYS = ("settings", "status", "forecast_records", "collaboration", "join_s", "leave_s")

FLEET = f"""
[[vehicle]]
id = "iv_0"
iv_index = 0

[[vehicle]]
id = "joiner"
iv_index = 1
join_s = {JOIN_S}

[[vehicle]]
id = "leaver"
iv_index = 2
leave_s = {LEAVE_S}
"""


def _compared(metrics: dict) -> dict:
    return {name: {key: vehicle.get(key) for key in COMPARED_KEYS} for name, vehicle in metrics["vehicles"].items()}


def _used_packets(run: Path, receiver: str, sender: str) -> np.ndarray:
    """The send times (GPS ns) of the sender's packets that the receiver's cycles used."""
    done = load_vehicle_outputs(run / "collected" / f"{receiver}.rec").done
    assert done is not None
    used = (done.channel_sender == sender) & (done.channel_used_cycle >= 0)
    return done.channel_send_gps_ns[used]


def test_lockstep_join_and_leave_is_deterministic_and_fuses_the_joiner_after_its_join(tmp_path: Path) -> None:
    scene = builtin_excerpt(tmp_path / "scene.npz", EXCERPT_S)
    fleet = tmp_path / "fleet.toml"
    fleet.write_text(FLEET)
    runs = [tmp_path / "first", tmp_path / "second"]
    args = ["run", "--scenario", f"file:{scene}", "--fleet", str(fleet), "--seed", "0", "--no-progress"]
    results = launch_concurrently([[*args, "--out", str(run)] for run in runs])
    for result in results:
        assert result.returncode == 0, result.stderr[-3000:]
    first, second = (read_metrics(run) for run in runs)
    assert _compared(first) == _compared(second)  # joins and leaves keep lockstep deterministic

    vehicles = first["vehicles"]
    assert (vehicles["joiner"]["status"], vehicles["joiner"]["join_s"], vehicles["joiner"]["leave_s"]) == ("finished", JOIN_S, EXCERPT_S)
    assert (vehicles["leaver"]["status"], vehicles["leaver"]["join_s"], vehicles["leaver"]["leave_s"]) == ("left", 0.0, LEAVE_S)
    assert vehicles["iv_0"]["status"] == "finished" and "(left)" in results[0].stdout + results[0].stderr
    run = runs[0]
    t0_ns = int(Scenario.load(scene).timestamps_ns[0])
    joined, left = launcher_event(run, "vehicle_joined"), launcher_event(run, "vehicle_left")
    assert joined is not None and joined["vehicle"] == "joiner" and joined["emulated_gps_ns"] >= t0_ns + JOIN_S * NS_PER_S - 1e8
    assert left is not None and left["vehicle"] == "leaver" and "t_wall" in left
    assert left["emulated_gps_ns"] >= t0_ns + (LEAVE_S - 0.5) * NS_PER_S  # the others lag it by a cycle or two
    assert launcher_event(run, "vehicle_died") is None
    reaped = launcher_event(run, "processes_reaped")
    assert reaped is not None and set(reaped["exit_codes"].values()) == {0}  # the leaver exited cleanly, at its leave

    # the joiner's cycles are those of its lifetime; the others used its packets, all sent after it joined
    joiner_records = load_vehicle_outputs(run / "collected" / "joiner.rec").forecasts["individual"]
    assert min(record.frame_gps_ns for record in joiner_records) >= t0_ns + JOIN_S * NS_PER_S
    for receiver in ("iv_0", "leaver"):
        sent_ns = _used_packets(run, receiver, "joiner")
        if receiver == "iv_0":
            assert sent_ns.size > 20
        assert np.all(sent_ns >= t0_ns + JOIN_S * NS_PER_S)
    assert vehicles["iv_0"]["collaboration"]["shares_matched"] > 0
    # the leaver's cycles end at its leave (its last broadcast leaves with the latency of its last
    # cycle); nothing of it was used after that, and the S nodes only it fed expired (Algorithm 2)
    leaver_records = load_vehicle_outputs(run / "collected" / "leaver.rec").forecasts["individual"]
    assert max(record.frame_gps_ns for record in leaver_records) < t0_ns + LEAVE_S * NS_PER_S
    for receiver in ("iv_0", "joiner"):
        sent_ns = _used_packets(run, receiver, "leaver")
        assert sent_ns.size and np.all(sent_ns < t0_ns + (LEAVE_S + 0.1) * NS_PER_S)
        assert vehicles[receiver]["collaboration"]["s_nodes_expired"] > 0
    assert vehicles["joiner"]["packets"]["rejected"]["before_join"] > 0  # what was sent long before it joined
    assert vehicles["joiner"]["packets"]["rejected"]["rate_limited"] == 0
    # `launch-scenario score` reads the lifetimes and the leave back from the launcher log
    rescored = launch(["score", str(run)])
    assert rescored.returncode == 0, rescored.stderr[-3000:]
    assert _compared(read_metrics(run)) == _compared(first)


def _object_lifetimes_scene(path: Path) -> tuple[Path, int, int]:
    """The excerpt with IV 1's object appearing only at 2 s and IV 2's gone from 8 s: their
    vehicles' default lifetimes. Returns the path and the two frames."""
    scene = Scenario.load(builtin_excerpt(path, EXCERPT_S))
    appear, vanish = int(round(REALTIME_JOIN_S / scene.dt_s)), int(round(LEAVE_S / scene.dt_s))
    valid = scene.valid.copy()
    valid[:appear, scene.index_of(scene.iv_ids[1])] = False
    valid[vanish:, scene.index_of(scene.iv_ids[2])] = False
    dataclasses.replace(scene, name="builtin:urban[:12s, IV 1 from 2 s, IV 2 until 8 s]", valid=valid).save(path)
    return path, appear, vanish


REALTIME_JOIN_S = 2.0
USEFUL_WITHIN_S = 5.0  # a joiner ready this soon after its join has time to share before the end


def test_realtime_vehicles_live_while_their_objects_exist(tmp_path: Path) -> None:
    scene, appear, vanish = _object_lifetimes_scene(tmp_path / "scene.npz")
    run = tmp_path / "run"
    args = ["run", "--scenario", f"file:{scene}", "--mode", "realtime", "--seed", "0", "--no-progress", "--out", str(run)]
    result = launch([*args, "--fleet", str(_three_vehicles(tmp_path))])
    assert result.returncode == 0, result.stderr[-3000:]
    vehicles = read_metrics(run)["vehicles"]
    assert (vehicles["iv_1"]["status"], vehicles["iv_1"]["join_s"]) == ("finished", pytest.approx(appear * 0.1))
    assert (vehicles["iv_2"]["status"], vehicles["iv_2"]["leave_s"]) == ("left", pytest.approx((vanish - 1) * 0.1))  # its last frame
    ready, joined, left = (launcher_event(run, event) for event in ("all_ready", "vehicle_joined", "vehicle_left"))
    assert ready is not None and left is not None and left["vehicle"] == "iv_2"
    assert joined is not None and joined["vehicle"] == "iv_1" and joined["ready_after_join_s"] >= 0.0
    starting = launcher_event(run, "vehicle_starting")
    assert starting is not None and starting["vehicle"] == "iv_1" and starting["standby"]  # the launcher's standby became it
    print(f"\niv_1 joined: ready {joined['ready_after_join_s']:.2f} s after its join")
    # its process started at its join: after the fleet's start (0.5 s after all_ready) plus join_s
    alive = next(json.loads(line) for line in (run / "logs" / "iv_1.log").read_text().splitlines() if '"alive"' in line)
    assert alive["t_wall"] >= ready["t_wall"] + REALTIME_JOIN_S
    t0_ns = int(Scenario.load(scene).timestamps_ns[0])
    joiner_records = load_vehicle_outputs(run / "collected" / "iv_1.rec").forecasts.get("individual", [])
    assert all(record.frame_gps_ns >= t0_ns + REALTIME_JOIN_S * NS_PER_S for record in joiner_records)
    leaver_records = load_vehicle_outputs(run / "collected" / "iv_2.rec").forecasts["individual"]
    assert max(record.frame_gps_ns for record in leaver_records) < t0_ns + (vanish - 1) * 0.1 * NS_PER_S
    reaped = launcher_event(run, "processes_reaped")
    assert reaped is not None and set(reaped["exit_codes"].values()) == {0}
    if joined["ready_after_join_s"] < USEFUL_WITHIN_S:  # a loaded machine may start it too late to matter
        assert joiner_records and _used_packets(run, "iv_0", "iv_1").size > 0  # its forecasts reached the others


def _three_vehicles(tmp_path: Path) -> Path:
    fleet = tmp_path / "three.toml"
    fleet.write_text("".join(f'[[vehicle]]\nid = "iv_{k}"\niv_index = {k}\n\n' for k in range(3)))
    return fleet


AV2_FORECASTING = (
    Path(__file__).resolve().parents[2] / ".." / "shared" / "datasets" / "av2" / "forecasting_scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151"
).resolve()
# of the recording's 12 longest-lived vehicles: the recording vehicle (the whole 11 s), track 21
# (appears at 2.7 s) and track 5 (last seen at 8.0 s)
AV2_FLEET = """
[[vehicle]]
id = "av"
object_id = 0

[[vehicle]]
id = "late"
object_id = 21

[[vehicle]]
id = "early"
object_id = 5
"""


def test_virtual_ivs_of_a_recorded_log_live_while_their_tracks_exist(tmp_path: Path) -> None:
    if not AV2_FORECASTING.exists():
        pytest.skip(f"real dataset excerpt {AV2_FORECASTING} is not on this machine")
    fleet = tmp_path / "fleet.toml"
    fleet.write_text(AV2_FLEET)
    run = tmp_path / "run"
    scenario = f"av2-forecasting:{AV2_FORECASTING}?ivs=12"
    result = launch(["run", "--scenario", scenario, "--fleet", str(fleet), "--no-progress", "--out", str(run)])
    assert result.returncode == 0, result.stderr[-3000:]
    vehicles = read_metrics(run)["vehicles"]
    assert (vehicles["av"]["status"], vehicles["av"]["join_s"]) == ("finished", 0.0)
    assert (vehicles["late"]["status"], vehicles["late"]["join_s"]) == ("finished", pytest.approx(2.7))
    assert (vehicles["early"]["status"], vehicles["early"]["leave_s"]) == ("left", pytest.approx(8.0))
    t0_ns = int(Scenario.load(run / "scenario.npz").timestamps_ns[0])
    late = load_vehicle_outputs(run / "collected" / "late.rec").forecasts["individual"]
    early = load_vehicle_outputs(run / "collected" / "early.rec").forecasts["individual"]
    assert min(record.frame_gps_ns for record in late) >= t0_ns + 2.7 * NS_PER_S - 1
    assert max(record.frame_gps_ns for record in early) < t0_ns + 8.0 * NS_PER_S
    for name in vehicles:  # the lifetime is the track's: the vehicle's own pose exists at every cycle
        done = load_vehicle_outputs(run / "collected" / f"{name}.rec").done
        assert done is not None and done.ego_missing_frames == 0
