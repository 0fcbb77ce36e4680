"""Helpers for tests that start real launcher, agent and collector processes on loopback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def wait_for(predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.05) -> bool:
    """Poll `predicate` until it holds or `timeout_s` passes; never a fixed sleep."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return predicate()


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie still answers kill(0); it is gone for our purposes once reaped or defunct.
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split()[2] != "Z"
    except OSError:
        return False


def logged_pids(run_dir: Path) -> dict[str, int]:
    """pid of every process of a run, from the structured logs (`alive` / `run_start` events)."""
    pids: dict[str, int] = {}
    for log in (run_dir / "logs").glob("*.log"):
        for line in log.read_text().splitlines():
            try:
                event = json.loads(line)
            except ValueError:
                continue
            if event.get("event") in ("alive", "run_start") and "pid" in event:
                pids[log.stem] = int(event["pid"])
    return pids


def launch(args: list[str], timeout_s: float = 240.0, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """`python -m launcher ARGS` with extra environment variables `env`."""
    full_env = {**os.environ, **env} if env else None
    return subprocess.run(
        [sys.executable, "-m", "launcher", *args],
        capture_output=True,
        text=True,
        check=False,
        timeout=timeout_s,
        stdin=subprocess.DEVNULL,
        env=full_env,
    )


def read_metrics(run_dir: Path) -> dict[str, Any]:
    return json.loads((run_dir / "metrics.json").read_text())
