"""Fixtures shared by the integration tests (real processes, real Zenoh on loopback)."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

import pytest

from tests.integration.support import AttackedRun, launch, launch_killing_collector, run_concurrently, run_realtime_under_attack


@pytest.fixture(scope="session")
def lockstep_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[subprocess.CompletedProcess[str], Path]]:
    """The default scenario in lockstep with GP fusion on: seed 0 twice, seed 1 once (two at a
    time: the two seed-0 runs share the machine with different neighbours, and must agree).
    In seed0_b the collector is SIGKILLed mid-run and restarted: it must lose nothing either."""
    plan = {name: (seed, tmp_path_factory.mktemp(name)) for name, seed in (("seed0_a", 0), ("seed1", 1), ("seed0_b", 0))}
    command = ["run", "--mode", "lockstep", "--fusion", "gp", "--no-progress"]
    jobs = []
    for name, (seed, out) in plan.items():
        args = [*command, "--seed", str(seed), "--out", str(out)]
        jobs.append(functools.partial(launch_killing_collector, args, out) if name == "seed0_b" else functools.partial(launch, args))
    results = run_concurrently(jobs)
    return {name: (result, out) for (name, (_, out)), result in zip(plan.items(), results, strict=True)}


@pytest.fixture(scope="session")
def attacked_realtime_run(tmp_path_factory: pytest.TempPathFactory) -> AttackedRun:
    """The default scenario in realtime with an intruder's six packets in it (one realtime run
    serves the pace checks and the attack checks)."""
    return run_realtime_under_attack(tmp_path_factory.mktemp("realtime") / "run")
