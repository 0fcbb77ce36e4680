"""A fleet whose processes do not all live to the end: a vehicle killed with SIGKILL, the whole run
interrupted with Ctrl-C, and a run scored again from its directory (`launch-scenario score`)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.integration.support import builtin_excerpt, launch, launcher_event, logged_pids, pid_alive, read_metrics, wait_for

pytestmark = pytest.mark.integration

SCORED_KEYS = ("settings", "status", "forecast_records", "object_id")


EXCERPT_S = 12.0  # the lifecycle runs replay the default scenario's first 12 s


# The launcher as a terminal would start it: a background job of a non-interactive shell (as a CI
# runner may start pytest) inherits SIGINT ignored, and then Ctrl-C would never reach it.
_WITH_DEFAULT_SIGINT = "import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); " + (
    "sys.argv = ['launcher', *sys.argv[1:]]; runpy.run_module('launcher', run_name='__main__')"
)


def _start(out: Path, *extra: str) -> subprocess.Popen[str]:
    scene = builtin_excerpt(out.with_name(f"{out.name}_scene.npz"), EXCERPT_S)
    launcher = [sys.executable, "-c", _WITH_DEFAULT_SIGINT]
    command = [*launcher, "run", "--scenario", f"file:{scene}", "--out", str(out), "--no-progress", *extra]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)


def _wait_for_progress(out: Path, vehicle: str, min_bytes: int) -> None:
    """Until the collector holds `min_bytes` of the vehicle's records (a few seconds into the run)."""
    records = out / "collected" / f"{vehicle}.rec"
    assert wait_for(lambda: records.is_file() and records.stat().st_size >= min_bytes, timeout_s=120.0), "the run made no progress"


def _finish(run: subprocess.Popen[str], timeout_s: float = 120.0) -> tuple[str, str]:
    try:
        return run.communicate(timeout=timeout_s)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()


def _scored(metrics: dict) -> dict:
    return {name: {key: vehicle[key] for key in SCORED_KEYS} for name, vehicle in metrics["vehicles"].items()}


def _rescore_matches(out: Path) -> None:
    """`launch-scenario score` rewrites the same metrics from the run's records."""
    before = read_metrics(out)
    rescored = launch(["score", str(out)])
    assert rescored.returncode == 0, rescored.stderr[-3000:]
    after = read_metrics(out)
    assert _scored(after) == _scored(before)
    assert after["status"] == before["status"] and after["departures"] == before["departures"]


def test_a_killed_vehicle_is_left_behind_and_every_vehicle_is_scored(tmp_path: Path) -> None:
    out = tmp_path / "run"
    run = _start(out)
    try:
        _wait_for_progress(out, "iv_1", 1_000_000)
        pids = logged_pids(out)
        killed_at = time.time()
        os.kill(pids["iv_1"], signal.SIGKILL)
    finally:
        stdout, stderr = _finish(run)
    assert run.returncode == 0, stderr[-3000:]  # --on-failure continue, the default
    died = launcher_event(out, "vehicle_died")
    assert died is not None and died["vehicle"] == "iv_1" and died["exit_code"] == -signal.SIGKILL
    print(f"\ndeath of iv_1 seen {died['t_wall'] - killed_at:.2f} s after the kill")
    assert died["t_wall"] - killed_at < 5.0
    metrics = read_metrics(out)
    vehicles = metrics["vehicles"]
    assert set(vehicles) == {"iv_0", "iv_1", "iv_2", "iv_3"} and metrics["status"] == "complete"
    dead = vehicles["iv_1"]
    assert dead["status"] == "died" and dead["departure"]["reason"] == f"exit code {-signal.SIGKILL}"
    assert dead["forecast_records"] > 0 and dead["settings"]["individual"]["n_matched"] > 0  # scored until its death
    assert dead["packets"] is None and dead["runtime_ms"] is None
    for name in ("iv_0", "iv_2", "iv_3"):
        survivor = vehicles[name]  # ran to the end of the scenario: a cycle per 0.1 s
        assert survivor["status"] == "finished" and survivor["deadlines"]["frames"] >= 10 * EXCERPT_S - 2, name
        assert survivor["forecast_records"] > dead["forecast_records"], name
        assert survivor["settings"]["fusion"]["n_matched"] > 0 and survivor["packets"]["received_by_sender"]["iv_1"] > 0, name
    assert any("iv_1 died" in warning for warning in metrics["warnings"]) and "iv_1 (died)" in stdout
    assert not [name for name, pid in logged_pids(out).items() if pid_alive(pid)]
    _rescore_matches(out)


def test_abort_stops_the_fleet_at_the_first_death_and_scores_what_was_collected(tmp_path: Path) -> None:
    out = tmp_path / "run"
    run = _start(out, "--mode", "realtime", "--on-failure", "abort")
    try:
        _wait_for_progress(out, "iv_0", 200_000)
        pids = logged_pids(out)
        os.kill(pids["iv_1"], signal.SIGKILL)
        del pids["launcher"]  # checked through its exit below
    finally:
        _stdout, stderr = _finish(run)
    assert run.returncode == 1 and "iv_1 died" in stderr
    assert wait_for(lambda: not any(pid_alive(pid) for pid in pids.values()), 10.0), pids
    metrics = read_metrics(out)
    assert metrics["status"] == "aborted" and list(metrics["departures"]) == ["iv_1"]
    assert all(metrics["vehicles"][name]["status"] == "finished" for name in ("iv_0", "iv_2", "iv_3"))
    assert launcher_event(out, "run_failed") is not None


# SIGTERM takes the same path (launch-scenario run turns it into a Ctrl-C): the experiment test
# stops its running cells with it and checks that they end interrupted, scored and kept.
@pytest.mark.parametrize("stop_signal", [signal.SIGINT], ids=["ctrl-c"])
def test_ctrl_c_stops_the_fleet_gracefully_and_scores_what_was_collected(tmp_path: Path, stop_signal: signal.Signals) -> None:
    out = tmp_path / "run"
    run = _start(out)
    try:
        _wait_for_progress(out, "iv_0", 1_000_000)
        pids = logged_pids(out)
        run.send_signal(stop_signal)
    finally:
        stdout, stderr = _finish(run)
    assert run.returncode == 130, stderr[-3000:]
    assert "interrupted" in stderr and "results in" in stdout
    metrics = read_metrics(out)
    assert metrics["status"] == "interrupted" and 0.0 < metrics["timing"]["sim_s"] < EXCERPT_S
    for name, vehicle in metrics["vehicles"].items():
        # every agent heard the stop and sent its final record: nothing it computed is lost
        assert vehicle["status"] == "finished" and vehicle["forecast_records"] > 0 and vehicle["packets"]["sent"] > 0, name
    stop = launcher_event(out, "interrupted")
    assert stop is not None and stop["during"] == "run"
    assert not [name for name, pid in pids.items() if pid_alive(pid)]
    _rescore_matches(out)


def test_score_refuses_what_is_not_a_run(tmp_path: Path) -> None:
    result = launch(["score", str(tmp_path)])
    assert result.returncode == 2 and "not a run directory" in result.stderr


def test_a_killed_collector_is_restarted_and_no_record_is_lost(lockstep_runs) -> None:
    """Seed0_b of the lockstep runs had its collector SIGKILLed mid-run: the launcher started it
    again, it read back its files, the agents resent what it missed, and the metrics equal those
    of seed0_a, run undisturbed (test_launch_scenario checks every setting of both)."""
    (result, out), (_, undisturbed) = lockstep_runs["seed0_b"], lockstep_runs["seed0_a"]
    assert result.returncode == 0, result.stderr[-3000:]
    restarted = launcher_event(out, "collector_restarted")
    assert restarted is not None and restarted["exit_code"] == -signal.SIGKILL
    summary = json.loads((out / "collected" / "collector_summary.json").read_text())
    assert summary["complete"] and summary["recovered_at_start"] > 0
    metrics = read_metrics(out)
    assert _scored(metrics) == _scored(read_metrics(undisturbed))
    # what was published while no collector listened came again from the agents' outboxes
    assert sum(vehicle["records_resent"] for vehicle in metrics["vehicles"].values()) > 0


def test_a_killed_vehicle_is_restarted_and_its_peers_take_its_new_packets(tmp_path: Path) -> None:
    """Realtime with --restart 1: SIGKILL of iv_1; the launcher's standby process (imported ahead
    of need) becomes it and joins the running fleet at its next slot, numbers its packets afresh
    (incarnation 1), and its peers accept them."""
    out = tmp_path / "run"
    run = _start(out, "--mode", "realtime", "--restart", "1")
    try:
        _wait_for_progress(out, "iv_1", 300_000)
        standby_log = out / "logs" / "standby.log"
        assert wait_for(lambda: standby_log.is_file() and "standby_ready" in standby_log.read_text(), timeout_s=60.0)
        killed_at = time.time()
        os.kill(logged_pids(out)["iv_1"], signal.SIGKILL)
    finally:
        _stdout, stderr = _finish(run)
    assert run.returncode == 0, stderr[-3000:]
    restarted, rejoined = launcher_event(out, "vehicle_restarted"), launcher_event(out, "vehicle_rejoined")
    assert restarted is not None and restarted["vehicle"] == "iv_1" and restarted["incarnation"] == 1 and restarted["standby"]
    assert rejoined is not None
    print(f"\niv_1 restarted {restarted['t_wall'] - killed_at:.2f} s after the kill, up again {rejoined['seconds']:.2f} s later")
    metrics = read_metrics(out)
    assert metrics["status"] == "complete" and not metrics["departures"]
    again = metrics["vehicles"]["iv_1"]
    assert again["status"] == "finished" and again["restarts"] == 1
    second_life_sent = again["packets"]["sent"]  # the final record is the new process's
    assert 0 < second_life_sent and again["forecast_records"] > 2 * again["deadlines"]["frames"]  # both lives' records
    for name in ("iv_0", "iv_2", "iv_3"):
        heard = metrics["vehicles"][name]["packets"]
        # both lives of iv_1: the new one's packets passed the replay check
        assert heard["received_by_sender"]["iv_1"] > second_life_sent and heard["rejected"]["replayed"] == 0, name
        # the new life has a new certificate: each peer fetched it, as it fetched the others' at the start
        assert heard["certificates"]["fetched"] == heard["certificates"]["cached"] == 4, (name, heard["certificates"])
    # the late joiner started with an empty cache and fetched every peer's certificate
    assert again["packets"]["certificates"]["fetched"] == again["packets"]["certificates"]["cached"] == 3, again["packets"]["certificates"]
