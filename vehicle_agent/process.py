"""Process plumbing shared by the agent and the collector: structured logs, SIGTERM, and an exit
when the process that started them is gone."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from typing import Any

ORPHAN_CHECK_S = 1.0  # how often a process looks whether its parent is still there
ORPHAN_EXIT_GRACE_S = 30.0  # after its own SIGTERM, the most its graceful exit may take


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


def exit_when_orphaned(check_s: float = ORPHAN_CHECK_S, grace_s: float = ORPHAN_EXIT_GRACE_S, delay_s: float = 0.0) -> threading.Thread:
    """Exit once the parent process (the launcher or a host daemon) is gone: the process was
    started in its own session (a Ctrl-C reaches only the launcher), so nothing else would stop it
    when the launcher is killed, and it would wait for a clock that never comes. A daemon thread
    notices the parent's pid change (the process was handed to init or a subreaper), logs
    `parent_gone` and sends this process SIGTERM (install_sigterm_exit: the graceful path, so the
    final record still goes to a collector that is alive), `delay_s` after it noticed (the
    collector's: time for the agents' final records); one that has not exited `grace_s` later is
    ended at once."""
    parent_pid = os.getppid()

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(check_s)
        log("parent_gone", parent_pid=parent_pid, pid=os.getpid())
        time.sleep(delay_s)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(grace_s)
        os._exit(128 + signal.SIGTERM)

    thread = threading.Thread(target=watch, name="orphan-watch", daemon=True)
    thread.start()
    return thread
