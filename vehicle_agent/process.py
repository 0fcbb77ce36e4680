"""Process plumbing shared by the agent and the collector: structured logs and SIGTERM."""

from __future__ import annotations

import json
import signal
import sys
import time
from typing import Any


def event_line(event: str, **fields: Any) -> str:
    """One structured log line: a JSON object with the wall time and the event name first."""
    return json.dumps({"t_wall": round(time.time(), 6), "event": event, **fields}, default=str)


def log(event: str, **fields: Any) -> None:
    """One JSON line per event on stderr (the launcher keeps it as the process's log)."""
    print(event_line(event, **fields), file=sys.stderr, flush=True)


def _exit_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def install_sigterm_exit() -> None:
    """Turn SIGTERM into SystemExit so `finally` blocks close Zenoh sessions and files."""
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
