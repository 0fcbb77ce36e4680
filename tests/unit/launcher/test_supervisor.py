"""The supervisor's children run the launcher's own package copy, whatever the working directory holds."""

from __future__ import annotations

import os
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
