"""Process plumbing shared by the agent and the collector: structured logs and SIGTERM."""

from __future__ import annotations

import json
import signal
import sys
import time
from typing import Any


def log(event: str, **fields: Any) -> None:
    """One JSON line per event on stderr (the launcher keeps it as the process's log)."""
    record = {"t_wall": round(time.time(), 6), "event": event, **fields}
    print(json.dumps(record, default=str), file=sys.stderr, flush=True)


def _exit_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def install_sigterm_exit() -> None:
    """Turn SIGTERM into SystemExit so `finally` blocks close Zenoh sessions and files."""
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
