"""The launcher's waits on its processes. Start-up: the timeout counts from the last process that
came up, so a large fleet on few cores that comes up one process after another is not failed, and
a fleet in which nothing comes up for that long is. Shutdown: the grace is extended while the
collector still stores records, so a saturated run's backlog is not cut off."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from unittest import mock

import pytest
from rich.console import Console

from launcher.run import RunFailure, RunOptions, _Launcher, _Liveliness

NAMES = {f"iv_{i}" for i in range(6)}


def _launcher(tmp_path: Path, timeout_s: float) -> _Launcher:
    return _Launcher(RunOptions(out_dir=tmp_path / "run", startup_timeout_s=timeout_s), Console(quiet=True))


def _come_up(launcher: _Launcher, names: list[str], every_s: float) -> threading.Thread:
    def feed() -> None:
        for name in names:
            time.sleep(every_s)
            launcher.messages.put(_Liveliness(name, True))

    thread = threading.Thread(target=feed, daemon=True)
    thread.start()
    return thread


def test_a_fleet_coming_up_one_by_one_for_longer_than_the_timeout_is_waited_for(tmp_path: Path) -> None:
    launcher = _launcher(tmp_path, timeout_s=0.5)
    supervisor = mock.Mock(failures=mock.Mock(return_value={}))
    feeder = _come_up(launcher, sorted(NAMES), every_s=0.25)  # 1.5 s in all, three times the timeout
    started = time.monotonic()
    launcher._wait_ready(NAMES, supervisor)
    assert time.monotonic() - started > 1.0 and launcher.ready == NAMES
    feeder.join()


def test_a_fleet_in_which_none_came_up_for_the_timeout_fails_naming_the_missing(tmp_path: Path) -> None:
    launcher = _launcher(tmp_path, timeout_s=0.5)
    supervisor = mock.Mock(failures=mock.Mock(return_value={}))
    up = sorted(NAMES)[:4]
    feeder = _come_up(launcher, up, every_s=0.1)
    started = time.monotonic()
    with pytest.raises(RunFailure, match=r"\['iv_4', 'iv_5'\] did not come up within 0.5 s \(of the last process that did\)"):
        launcher._wait_ready(NAMES, supervisor)
    waited_s = time.monotonic() - started
    assert 0.4 + 0.5 <= waited_s < 0.4 + 0.5 + 1.0  # the timeout after the fourth, not after the start
    feeder.join()


class _ExitsAt:
    """A supervisor whose collector exits `exit_after_s` after it was made (the vehicles at once)."""

    def __init__(self, exit_after_s: float) -> None:
        self.exits_at = time.monotonic() + exit_after_s

    def wait_all(self, timeout_s: float) -> dict[str, int | None]:
        time.sleep(min(timeout_s, max(self.exits_at - time.monotonic(), 0.0)))
        return {"iv_0": 0, "collector": 0 if time.monotonic() >= self.exits_at else None}


def _store_for(path: Path, seconds: float) -> threading.Thread:
    def write() -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            with path.open("ab") as records:
                records.write(b"x" * 100)
            time.sleep(0.1)

    thread = threading.Thread(target=write, daemon=True)
    thread.start()
    return thread


def test_the_shutdown_waits_past_its_grace_while_the_collector_still_stores(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("launcher.run.SHUTDOWN_GRACE_S", 0.5)
    monkeypatch.setattr("launcher.run.SHUTDOWN_PROGRESS_S", 0.5)
    launcher = _launcher(tmp_path, timeout_s=1.0)
    writer = _store_for(launcher.run_dir / "collected" / "iv_0.rec", seconds=1.5)  # three graces of storing
    codes = launcher._wait_exits(_ExitsAt(1.8))  # type: ignore[arg-type]
    assert codes == {"iv_0": 0, "collector": 0}
    writer.join()


def test_the_shutdown_ends_at_its_grace_when_nothing_is_stored(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("launcher.run.SHUTDOWN_GRACE_S", 0.5)
    monkeypatch.setattr("launcher.run.SHUTDOWN_PROGRESS_S", 0.5)
    launcher = _launcher(tmp_path, timeout_s=1.0)
    started = time.monotonic()
    codes = launcher._wait_exits(_ExitsAt(30.0))  # type: ignore[arg-type]
    assert codes["collector"] is None and time.monotonic() - started < 2.0
