"""End to end: `launch-scenario experiment` on a 3 s excerpt with two IVs, two seeds, two cells at a
time, over the paper's first three settings as a TOML file (the preset's five settings cost four
runs a seed; its planning is unit-tested, and its ten-seed run is measured in the README);
interrupted (SIGINT) after its first cell finished, then resumed by the same command."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.integration.support import builtin_excerpt, launch, launcher_event, wait_for

pytestmark = pytest.mark.integration

from launcher.experiment import PAPER

SETTINGS = ["no_occlusion", "individual", "fusion"]  # two runs a seed: individual and fusion share one
N_CELLS = 4


def _experiment_file(path: Path) -> Path:
    """The paper preset's first three settings, with their recipes as the preset has them."""
    lines = ["[experiment]", 'seeds = "0-1"']
    for name in SETTINGS:
        lines.append(f"[settings.{name}]")
        lines += [f'{key} = "{value}"' for key, value in PAPER["settings"][name].items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def _finished_cells(out: Path) -> dict[str, tuple[int, bytes]]:
    """The cells whose run completed and whose recipe was stored: metrics.json's mtime and content."""
    finished = {}
    for cell in sorted((out / "cells").glob("*")) if (out / "cells").is_dir() else []:
        metrics = cell / "metrics.json"
        if (cell / "cell.json").is_file() and metrics.is_file() and json.loads(metrics.read_text()).get("status") == "complete":
            finished[cell.name] = (metrics.stat().st_mtime_ns, metrics.read_bytes())
    return finished


def _cells_in_clock_loop(out: Path) -> list[str]:
    """The cells whose fleet is ready and whose lockstep is not done (their launcher log says so)."""
    if not (out / "cells").is_dir():
        return []
    return [
        cell.name
        for cell in (out / "cells").glob("*")
        if launcher_event(cell, "all_ready") is not None and launcher_event(cell, "lockstep_done") is None
    ]


def _started_cells(out: Path) -> list[str]:
    """The cells with a run directory whose run is not complete: still running, or stopped (before
    its scoring, without metrics.json, or after it, with status "interrupted")."""
    if not (out / "cells").is_dir():
        return []
    started = []
    for cell in (out / "cells").glob("*"):
        metrics = cell / "metrics.json"
        if not metrics.is_file() or json.loads(metrics.read_text()).get("status") != "complete":
            started.append(cell.name)
    return started


def test_paper_experiment_is_interrupted_and_resumed(tmp_path: Path) -> None:
    # two vehicles: cells start faster; 6 s, so that the clock loop the interrupt is aimed at lasts
    # well beyond the signal's way to it
    scenario = builtin_excerpt(tmp_path / "urban3.npz", 6.0, n_ivs=2)
    out = tmp_path / "experiment"
    experiment = _experiment_file(tmp_path / "paper3.toml")
    args = ["experiment", str(experiment), "--jobs", "2", "--scenario", f"file:{scenario}", "--out", str(out)]
    args.append("--no-progress")
    first = subprocess.Popen(
        [sys.executable, "-m", "launcher", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True
    )
    try:
        # interrupt once a cell finished and a later one is in its clock loop (its fleet ready, its
        # lockstep not done): the interrupt then lands in that run, never in its scoring, which a
        # run completes (a cell merely started, or scoring, could still finish as complete)
        in_loop = lambda: (bool(_finished_cells(out)) and bool(_cells_in_clock_loop(out))) or first.poll() is not None
        assert wait_for(in_loop, timeout_s=300.0)
        first.send_signal(signal.SIGINT)
        _, stderr = first.communicate(timeout=180)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 130, stderr[-3000:]
    assert "rerun the same command to resume" in stderr
    finished = _finished_cells(out)
    stopped = _started_cells(out)
    assert 1 <= len(finished) < N_CELLS and stopped
    assert not (out / "experiment.json").exists()

    second = launch(args, timeout_s=900.0)
    assert second.returncode == 0, second.stderr[-3000:]
    assert f"{len(finished)} of {N_CELLS} cells already complete" in second.stderr
    # the finished cells were kept as they were, not run again
    assert {name: _finished_cells(out)[name] for name in finished} == finished
    assert len(_finished_cells(out)) == N_CELLS
    # a cell stopped mid-run was moved aside, not deleted, and run again
    moved_aside = sorted(path for path in (out / "unfinished").glob("*") if path.is_dir())
    assert [path.name for path in moved_aside] == sorted(f"{name}-1" for name in stopped)
    for moved in moved_aside:
        assert moved.name.removesuffix("-1") in _finished_cells(out) and moved.name not in finished
        if (moved / "metrics.json").is_file():
            assert json.loads((moved / "metrics.json").read_text())["status"] != "complete"

    results = json.loads((out / "experiment.json").read_text())
    assert list(results["settings"]) == SETTINGS and results["interval"] == "t" and results["incomplete"] == []
    for name in SETTINGS:
        entry = results["settings"][name]
        assert entry["n_seeds"] == 2
        for metric in ("ade_m", "fde_m", "mr", "tsr_0_5"):
            lo, hi = entry["ci95"][metric]
            assert lo <= entry["mean"][metric] <= hi
        assert entry["by_class"] and all(c["n_seeds"] >= 1 for c in entry["by_class"].values())
    assert results["settings"]["no_occlusion"]["mean"]["mr"] < results["settings"]["individual"]["mean"]["mr"]
    assert set(results["settings"]["fusion"]["by_node"]) == {"L_ego", "L_fused", "S"}
    assert results["recovery_ratio"]["n_seeds"] + results["recovery_ratio"]["n_excluded"] == 2
    report = (out / "report.md").read_text()
    fusion = results["settings"]["fusion"]
    half = (fusion["ci95"]["tsr_0_5"][1] - fusion["ci95"]["tsr_0_5"][0]) / 2
    assert f"{fusion['mean']['tsr_0_5']:.3f} ± {half:.3f}" in report
    for name in SETTINGS:
        assert f"| {name} |" in second.stdout
    assert (out / "ade_by_step.png").stat().st_size > 0 and (out / "by_class.png").stat().st_size > 0
