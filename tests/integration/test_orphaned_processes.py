"""exit_when_orphaned: a process started in its own session (an agent, the collector) exits once
its parent is gone, gracefully."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from tests.integration.support import launcher_event, logged_pids, pid_alive, wait_for

REPO = Path(__file__).resolve().parents[2]

# a parent that starts a child in its own session (as the launcher does) and prints its pid
_PARENT = """
import subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", sys.argv[1]], start_new_session=True)
print(child.pid, flush=True)
time.sleep(600)
"""
_CHILD = """
import time
from vehicle_agent.process import exit_when_orphaned, install_sigterm_exit, log
install_sigterm_exit()
exit_when_orphaned(check_s=0.05)
try:
    time.sleep(600)
finally:
    log("cleaned_up")
"""


def test_a_process_whose_parent_was_killed_exits_gracefully(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    log_path = tmp_path / "child.log"
    with open(log_path, "wb") as log_file:
        parent = subprocess.Popen([sys.executable, "-c", _PARENT, _CHILD], stdout=subprocess.PIPE, stderr=log_file, env=env, text=True)
        assert parent.stdout is not None
        child_pid = int(parent.stdout.readline())
        time.sleep(0.5)
        assert pid_alive(child_pid)  # its parent is there: it runs on
        parent.kill()  # SIGKILL: the parent can pass nothing on
        parent.wait()
        assert wait_for(lambda: not pid_alive(child_pid), timeout_s=20.0), "the orphaned child never exited"
    events = log_path.read_text()
    assert '"parent_gone"' in events and '"cleaned_up"' in events  # through its finally blocks, not killed


def test_a_fleet_whose_launcher_was_killed_exits_and_keeps_what_it_collected(tmp_path: Path) -> None:
    """SIGKILL of the launcher mid-run (its router goes with it): every agent and the collector
    notice their parent is gone and exit on their own, and the records stored so far stay."""
    out = tmp_path / "run"
    command = [sys.executable, "-m", "launcher", "run", "--mode", "realtime", "--out", str(out), "--no-progress"]
    launcher = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    try:
        assert wait_for(lambda: launcher_event(out, "realtime_start") is not None, timeout_s=90.0), "the run never started"
        time.sleep(2.0)  # a few cycles' records stored
        pids = {name: pid for name, pid in logged_pids(out).items() if name != "launcher"}
        assert len(pids) == 5, pids  # four vehicles and the collector
        launcher.kill()
        launcher.wait()
        assert wait_for(lambda: not [pid for pid in pids.values() if pid_alive(pid)], timeout_s=60.0), {
            name: pid for name, pid in pids.items() if pid_alive(pid)
        }
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
        for pid in logged_pids(out).values():
            if pid_alive(pid):
                os.kill(pid, 9)
    for name in pids:
        events = (out / "logs" / f"{name}.log").read_text()
        assert '"parent_gone"' in events, name
    records = sorted((out / "collected").glob("*.rec"))
    assert [path.stem for path in records] == ["iv_0", "iv_1", "iv_2", "iv_3"]
    assert all(path.stat().st_size > 0 for path in records)
