"""End to end: `launch-scenario` starts one OS process per vehicle plus the collector, over a
real Zenoh router on a random loopback port, and scores the run."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from tests.integration.support import AttackedRun, launch, logged_pids, pid_alive, read_metrics

pytestmark = pytest.mark.integration

SETTING_KEYS = {"ade_m", "fde_m", "mr", "tsr_0_5", "n_gt", "n_matched", "in_1_sigma", "in_2_sigma", "ade_by_step_m", "by_class"}
PACKET_KEYS = {"sent", "received", "bytes_mean", "bytes_max", "targets_mean"}


def test_lockstep_run_prints_table_and_writes_contract(lockstep_runs) -> None:
    result, out = lockstep_runs["seed0_a"]
    assert result.returncode == 0, result.stderr[-3000:]
    assert "ADE" in result.stdout and "individual" in result.stdout
    metrics = read_metrics(out)
    assert metrics["scenario"] == "builtin:urban" and metrics["seed"] == 0 and metrics["mode"] == "lockstep"
    assert set(metrics["timing"]) >= {"wall_s", "sim_s", "startup_s"}
    assert metrics["timing"]["sim_s"] >= 20.0
    assert len(metrics["vehicles"]) >= 4
    for vehicle in metrics["vehicles"].values():
        individual = vehicle["settings"]["individual"]
        assert set(individual) == SETTING_KEYS
        assert 0.0 <= individual["mr"] <= 1.0 and 0.0 <= individual["tsr_0_5"] <= 1.0
        assert individual["n_matched"] > 0 and individual["ade_m"] >= 0.0
        assert PACKET_KEYS <= set(vehicle["packets"])
        assert {"individual_p50", "individual_p95"} <= set(vehicle["runtime_ms"])
    assert (out / "metrics.md").read_text().count("| individual |") == len(metrics["vehicles"])


def test_every_vehicle_is_its_own_process_and_hears_its_peers(lockstep_runs) -> None:
    result, out = lockstep_runs["seed0_a"]
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = read_metrics(out)
    vehicles = metrics["vehicles"]
    pids = [v["pid"] for v in vehicles.values()]
    logged = logged_pids(out)
    assert len(set(pids)) == len(pids)
    assert logged["launcher"] not in pids and logged["collector"] not in pids and os.getpid() not in pids
    assert {name: logged[name] for name in vehicles} == {name: v["pid"] for name, v in vehicles.items()}
    for name, vehicle in vehicles.items():
        peers = set(vehicles) - {name}
        by_sender = vehicle["packets"]["received_by_sender"]
        assert set(by_sender) == peers, f"{name} heard {sorted(by_sender)}"
        # Every broadcast of every peer reached this vehicle (lossless loopback, no channel loss).
        for peer in peers:
            assert by_sender[peer] == vehicles[peer]["packets"]["sent"]
    for name in vehicles:
        assert (out / "logs" / f"{name}.log").stat().st_size > 0


def test_no_process_outlives_the_run(lockstep_runs) -> None:
    for _, out in lockstep_runs.values():
        pids = logged_pids(out)
        assert pids and not [name for name, pid in pids.items() if pid_alive(pid)]


def test_same_seed_gives_identical_settings_and_other_seed_differs(lockstep_runs) -> None:
    settings = {}
    for name, (result, out) in lockstep_runs.items():
        assert result.returncode == 0, result.stderr[-3000:]
        settings[name] = {v: data["settings"] for v, data in read_metrics(out)["vehicles"].items()}
    assert settings["seed0_a"] == settings["seed0_b"]  # fusion included: bit-for-bit per seed
    assert settings["seed0_a"] != settings["seed1"]
    # every vehicle at its own phase, drawn from the seed
    phases = {
        name: {v: data["cycle"]["phase_s"] for v, data in read_metrics(out)["vehicles"].items()} for name, (_, out) in lockstep_runs.items()
    }
    assert phases["seed0_a"] == phases["seed0_b"] and len(set(phases["seed0_a"].values())) == len(phases["seed0_a"])
    assert all(phases["seed1"][v] != phases["seed0_a"][v] for v in phases["seed0_a"])


@pytest.mark.parametrize("run", ["seed0_a", "seed1"])
def test_fusion_sees_more_and_never_worsens_local_forecasts(lockstep_runs, run: str) -> None:
    result, out = lockstep_runs[run]
    assert result.returncode == 0, result.stderr[-3000:]
    for name, vehicle in read_metrics(out)["vehicles"].items():
        settings = vehicle["settings"]
        assert {"individual", "fusion", "fusion_L_ego", "fusion_L_fused", "fusion_S"} <= set(settings), name
        individual, fusion = settings["individual"], settings["fusion"]
        assert fusion["mr"] < individual["mr"], name
        assert fusion["tsr_0_5"] > individual["tsr_0_5"], name
        assert settings["fusion_L_fused"]["ade_m"] <= settings["fusion_L_ego"]["ade_m"], name
        assert settings["fusion_S"]["n_matched"] > 0, name
        assert {"collaborative_p50", "collaborative_p95"} <= set(vehicle["runtime_ms"])
    assert (out / "runtime_boxplot.png").stat().st_size > 0


def test_every_run_writes_scene_key_frames_and_view_animates_a_vehicle(lockstep_runs) -> None:
    from PIL import Image

    result, out = lockstep_runs["seed1"]
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = read_metrics(out)
    first = next(iter(metrics["vehicles"]))
    assert not [w for w in metrics["warnings"] if "not written" in w]
    assert sorted(p.name for p in (out / "views").iterdir()) == [f"{first}_{which}.png" for which in ("middle", "most_shared", "start")]
    assert (out / "ade_by_step.png").stat().st_size > 0
    vehicle = list(metrics["vehicles"])[1]
    viewed = launch(["view", str(out), "--vehicle", vehicle, "--frames", "0:4", "--out", str(out / "v.gif"), "--no-progress"])
    assert viewed.returncode == 0, viewed.stderr[-3000:]
    with Image.open(out / "v.gif") as image:
        assert image.n_frames == 4


def test_realtime_run_keeps_to_the_wall_clock(attacked_realtime_run: AttackedRun) -> None:
    """The realtime run (an intruder's six packets in it: see test_v2v_link) keeps its pace."""
    result = attacked_realtime_run.result
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = read_metrics(attacked_realtime_run.out)
    timing = metrics["timing"]
    pace = timing["sim_s"] / (timing["wall_s"] - timing["startup_s"])
    assert 0.75 <= pace <= 1.25, timing
    for vehicle in metrics["vehicles"].values():
        assert vehicle["settings"]["individual"]["n_matched"] > 0
        assert vehicle["packets"]["received"] > 0
        assert 0 < vehicle["cpu_run_s"] < vehicle["cpu_s"]  # the run's part of the process's CPU, start-up left out
    for name in metrics["vehicles"]:  # ready only once able to run a cycle: its compiled kernels loaded first
        events = [json.loads(line)["event"] for line in (attacked_realtime_run.out / "logs" / f"{name}.log").read_text().splitlines()]
        assert events.index("kernels_loaded") < events.index("ready"), events


def test_bad_fleet_file_is_rejected_before_anything_starts(tmp_path: Path) -> None:
    fleet = tmp_path / "fleet.toml"
    fleet.write_text('[[vehicle]]\nid = "a"\niv_index = 0\nframe_rate = 5\n')
    result = launch(["run", "--fleet", str(fleet), "--out", str(tmp_path / "run"), "--no-progress"])
    assert result.returncode == 2
    assert "frame_rate" in result.stderr
    assert not (tmp_path / "run").exists()  # nothing was started or written


def test_a_used_run_directory_is_refused(tmp_path: Path) -> None:
    (tmp_path / "metrics.json").write_text("{}")
    result = launch(["run", "--out", str(tmp_path), "--no-progress"])
    assert result.returncode == 2 and "not empty" in result.stderr


def test_list_shows_the_builtin_scenario() -> None:
    result = launch(["list"])
    assert result.returncode == 0 and "builtin:urban" in result.stdout


def test_fleet_file_sets_per_vehicle_rates(tmp_path: Path) -> None:
    fleet = tmp_path / "fleet.toml"
    fleet.write_text(
        "[defaults]\nperception = { range_m = 45.0 }\n"
        '[[vehicle]]\nid = "fast"\niv_index = 0\n'
        '[[vehicle]]\nid = "slow"\niv_index = 1\nperception = { frame_rate_hz = 5.0 }\nlink = { broadcast_rate_hz = 5.0 }\n'
        "prediction = { rate_hz = 5.0, horizon_s = 3.0 }\n"
        "clock = { offset_s = 0.02, drift_ppm = 50.0 }\n"
    )
    result = launch(["run", "--fleet", str(fleet), "--out", str(tmp_path / "run"), "--no-progress"])
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = read_metrics(tmp_path / "run")
    fast, slow = metrics["vehicles"]["fast"], metrics["vehicles"]["slow"]
    assert slow["packets"]["sent"] == pytest.approx(fast["packets"]["sent"] / 2, abs=2)
    assert fast["packets"]["received_by_sender"]["slow"] == slow["packets"]["sent"]
    config = json.loads((tmp_path / "run" / "configs" / "slow.json").read_text())
    assert config["perception"]["range_m"] == 45.0 and config["clock"]["offset_s"] == 0.02
