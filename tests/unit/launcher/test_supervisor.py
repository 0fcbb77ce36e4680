"""The supervisor: its children run the launcher's own package copy, whatever the working directory
holds; a standby process takes the place of a restarted one."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from launcher.supervisor import Supervisor


def test_children_never_import_a_copy_in_the_working_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    decoy = tmp_path / "checkout" / "vehicle_agent"
    decoy.mkdir(parents=True)
    marker = tmp_path / "decoy_imported"
    (decoy / "__init__.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    (decoy / "__main__.py").write_text("")
    monkeypatch.chdir(decoy.parent)
    supervisor = Supervisor(tmp_path / "logs")
    try:
        process = supervisor.spawn("iv_0", "vehicle_agent", tmp_path / "missing.json")
        code = process.popen.wait(timeout=60)
    finally:
        supervisor.close()
    assert not marker.exists()
    assert code != 0 and "missing.json" in (tmp_path / "logs" / "iv_0.log").read_text()  # the real agent refused the config
    assert os.getcwd() == str(decoy.parent)


def _wait_for_text(path: Path, text: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.is_file() and text in path.read_text(errors="replace"):
            return True
        time.sleep(0.05)
    return False


def test_a_restart_takes_the_waiting_standby_and_its_output_goes_to_the_vehicles_log(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    supervisor = Supervisor(logs)
    try:
        first = supervisor.spawn("iv_0", "vehicle_agent", tmp_path / "missing.json")
        assert first.popen.wait(timeout=60) != 0
        supervisor.start_standby("vehicle_agent")
        assert _wait_for_text(logs / "standby.log", "standby_ready", timeout_s=60.0), (logs / "standby.log").read_text()
        again = supervisor.restart("iv_0")
        assert supervisor.standbys_used == 1 and again.starts == 2 and again.pid != first.pid
        assert again.popen.wait(timeout=30) == 2  # the standby became iv_0 and refused the missing config
    finally:
        supervisor.close()
    vehicle_log = (logs / "iv_0.log").read_text()
    assert "standby_activated" in vehicle_log and "no config file" in vehicle_log
    assert "standby_activated" not in (logs / "standby.log").read_text()


def test_an_unused_standby_exits_cleanly_when_the_supervisor_closes(tmp_path: Path) -> None:
    supervisor = Supervisor(tmp_path / "logs")
    supervisor.start_standby("vehicle_agent")
    standby = supervisor._standby
    assert standby is not None
    supervisor.start_standby("vehicle_agent")  # one waiting is enough
    assert supervisor._standby is standby
    supervisor.close()
    assert standby.popen.returncode is not None and standby.log_file.closed


def test_the_agent_takes_exactly_one_of_config_and_standby(tmp_path: Path) -> None:
    config = tmp_path / "c.json"
    config.write_text("{}")
    for args in ([], ["--standby", "--config", str(config)]):
        done = subprocess.run([sys.executable, "-m", "vehicle_agent", *args], check=False, capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and "exactly one of --config FILE and --standby" in done.stderr, args
