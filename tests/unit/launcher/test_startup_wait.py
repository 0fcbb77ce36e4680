"""The launcher's wait for its fleet to come up: the start-up timeout counts from the last process
that came up, so a large fleet on few cores that comes up one process after another is not failed,
and a fleet in which nothing comes up for that long is."""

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
