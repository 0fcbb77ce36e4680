"""End to end on the real excerpts (../shared/datasets): `launch-scenario run` on an Argoverse 2 log
and a Lyft L5 scene in lockstep with virtual IVs, and `convert` then `file:`; the AV2 run's fusion
cycles are recorded and replayed against scikit-learn. Skipped when the excerpts are not on this
machine."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from tests.integration.support import launch, launch_concurrently, read_metrics
from tests.unit.vehicle_agent.collaboration.fusion import test_recorded_cycles as replay
from vehicle_agent.collaboration.recording import RECORD_ENV, read_cycle
from vehicle_agent.perception.occlusion_summary import iv_occlusion
from vehicle_agent.scenario.model import Scenario

pytestmark = pytest.mark.integration

REAL_DATASETS = (Path(__file__).resolve().parents[2] / ".." / "shared" / "datasets").resolve()
RECORDINGS = {
    "av2": REAL_DATASETS / "av2" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede",
    "l5kit": REAL_DATASETS / "lyft_l5kit_single_scene",
}
MIN_IVS = 3
MIN_OCCLUDED_FRACTION = 0.10  # of each IV's in-range ground truth (occlusion score > 0.75)


def _recording(scheme: str) -> Path:
    path = RECORDINGS[scheme]
    if not path.exists():
        pytest.skip(f"real dataset excerpt {path} is not on this machine")
    return path


@pytest.fixture(scope="module")
def real_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[subprocess.CompletedProcess[str], Path]]:
    """One lockstep run per recording (fusion on, the default), side by side; the AV2 run records
    its fusion cycles under <out>/cycles."""
    plan = {scheme: (path, tmp_path_factory.mktemp(f"real_{scheme}")) for scheme, path in RECORDINGS.items() if path.exists()}
    command = ["run", "--mode", "lockstep", "--no-progress"]
    results = launch_concurrently(
        [[*command, "--scenario", f"{scheme}:{path}", "--out", str(out)] for scheme, (path, out) in plan.items()],
        envs=[{RECORD_ENV: str(out / "cycles")} if scheme == "av2" else None for scheme, (_, out) in plan.items()],
    )
    return {scheme: (result, out) for (scheme, (_, out)), result in zip(plan.items(), results, strict=True)}


@pytest.mark.parametrize("scheme", list(RECORDINGS))
def test_real_recording_runs_with_every_virtual_iv(real_runs, scheme: str) -> None:
    _recording(scheme)
    result, out = real_runs[scheme]
    assert result.returncode == 0, result.stderr[-3000:]
    scenario = Scenario.load(out / "scenario.npz")
    metrics = read_metrics(out)
    assert metrics["scenario"] == scenario.name and metrics["scenario"].startswith(f"{scheme}:") and metrics["mode"] == "lockstep"
    vehicles = metrics["vehicles"]
    assert len(scenario.iv_ids) >= MIN_IVS
    assert sorted(v["object_id"] for v in vehicles.values()) == sorted(scenario.iv_ids)  # every IV ran and was scored
    for name, vehicle in vehicles.items():
        individual = vehicle["settings"]["individual"]
        assert individual["n_gt"] > 0 and individual["n_matched"] > 0, name
        assert vehicle["packets"]["sent"] > 0 and set(vehicle["packets"]["received_by_sender"]) == set(vehicles) - {name}
    print(f"\n{scenario.name}: {len(vehicles)} IVs, launcher timing {metrics['timing']}")


@pytest.mark.parametrize("scheme", list(RECORDINGS))
def test_every_real_iv_has_occluded_ground_truth(real_runs, scheme: str) -> None:
    _recording(scheme)
    result, out = real_runs[scheme]
    assert result.returncode == 0, result.stderr[-3000:]
    scenario = Scenario.load(out / "scenario.npz")
    # The run's own perception settings (every vehicle has the defaults: 50 m, 16 rays, > 0.75 missed).
    config = json.loads((out / "configs" / "iv_0.json").read_text())
    perception = config["perception"]
    for summary in iv_occlusion(scenario, perception["range_m"], perception["n_rays"], perception["occlusion_threshold"]):
        print(f"{scenario.name} IV {summary.object_id}: {summary.occluded_fraction:.1%} of {summary.n_in_range} in-range boxes occluded")
        assert summary.occluded_fraction >= MIN_OCCLUDED_FRACTION, summary


def test_av2_fusion_cycles_replay_to_the_independent_optimum(real_runs) -> None:
    """The AV2 log's recorded cycles (its shares are ~1 ms off the receivers' grid: real
    timestamps jitter): the largest pools fuse to scikit-learn's optimum and posterior."""
    _recording("av2")
    result, out = real_runs["av2"]
    assert result.returncode == 0, result.stderr[-3000:]
    files = sorted((out / "cycles").glob("*.npz"))
    assert files, "the AV2 run recorded no fusion cycle"
    cycles = [read_cycle(f) for f in files]
    largest = sorted(cycles, key=lambda c: -(c.local.pooled.n_real.sum() + c.shared.pooled.n_real.sum()))[:6]
    replay.check_cycles(largest, "av2")


def test_converted_log_runs_from_its_file(tmp_path: Path) -> None:
    path = _recording("av2")
    scene = tmp_path / "av2.npz"
    converted = launch(["convert", f"av2:{path}", str(scene), "--ivs", "3"])
    assert converted.returncode == 0, converted.stderr[-3000:]
    assert "occluded" in converted.stdout and scene.is_file()
    refused = launch(["convert", f"av2:{path}", str(scene)])
    assert refused.returncode == 1 and "already exists" in refused.stderr
    result = launch(["run", "--scenario", f"file:{scene}", "--out", str(tmp_path / "run"), "--no-progress"])
    assert result.returncode == 0, result.stderr[-3000:]
    assert len(read_metrics(tmp_path / "run")["vehicles"]) == 3


def test_av2_forecasting_scenario_converts(tmp_path: Path) -> None:
    """The Austin forecasting scenario (a predictor training source) resolves through the launcher's spec."""
    path = REAL_DATASETS / "av2" / "forecasting_scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    if not path.exists():
        pytest.skip(f"real dataset excerpt {path} is not on this machine")
    scene = tmp_path / "forecasting.npz"
    converted = launch(["convert", f"av2-forecasting:{path}", str(scene), "--ivs", "2"])
    assert converted.returncode == 0, converted.stderr[-3000:]
    scenario = Scenario.load(scene)
    assert scenario.name.startswith("av2-forecasting:") and scenario.n_frames == 110 and len(scenario.iv_ids) == 2
