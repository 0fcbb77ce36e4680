"""Fixtures shared by the integration tests (real processes, real Zenoh on loopback)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from tests.integration.support import launch


@pytest.fixture(scope="session")
def lockstep_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[subprocess.CompletedProcess[str], Path]]:
    """The default scenario in lockstep with GP fusion on: seed 0 twice, seeds 1 and 2 once."""
    runs = {}
    for name, seed in (("seed0_a", 0), ("seed0_b", 0), ("seed1", 1), ("seed2", 2)):
        out = tmp_path_factory.mktemp(name)
        result = launch(["run", "--seed", str(seed), "--mode", "lockstep", "--fusion", "gp", "--out", str(out), "--no-progress"])
        runs[name] = (result, out)
    return runs
