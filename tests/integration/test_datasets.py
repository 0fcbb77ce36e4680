"""The paper's cooperative datasets end to end: raw files in each dataset's own layout (written by
the unit tests' fixture writers) -> `launch-scenario run` as a lockstep fleet with GP fusion and
the `dataset` detector -> metrics; `convert` writes the scenario the run used, and a run of the
converted file gives the same metrics as the run of the raw spec."""

from __future__ import annotations

import dataclasses
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from launcher.scenarios import convert_scenario
from tests.integration.support import launch_concurrently, read_metrics
from tests.unit.vehicle_agent.scenario.raw_deepaccident import write_deepaccident_fixture
from tests.unit.vehicle_agent.scenario.raw_opv2v import write_opv2v_fixture, write_v2v4real_fixture
from tests.unit.vehicle_agent.scenario.raw_v2x_seq import write_v2x_seq_fixture
from vehicle_agent.scenario.model import Scenario

pytestmark = pytest.mark.integration

WRITERS: dict[str, Callable[[Path], Any]] = {
    "opv2v": write_opv2v_fixture,
    "v2v4real": write_v2v4real_fixture,
    "deepaccident": write_deepaccident_fixture,
    "v2x-seq": write_v2x_seq_fixture,
}
REPLAYED = "opv2v"  # the dataset whose converted file is run again
# The fixtures are 2-3 s long: a 1 s horizon leaves anchors whose future is known.
COMMAND = ["run", "--mode", "lockstep", "--no-progress", "--detector", "dataset", "--fusion", "gp"]
FLEET = '[defaults]\nprediction = { horizon_s = 1.0 }\ntracker = { kind = "gt_id" }\n'


@dataclasses.dataclass(frozen=True)
class DatasetRun:
    spec: str
    out: Path
    result: subprocess.CompletedProcess[str]
    converted: Path
    convert_result: Scenario


@pytest.fixture(scope="module")
def dataset_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, DatasetRun]:
    """Each dataset's fleet run, and one more of REPLAYED's converted file (`REPLAYED + "-file"`)."""
    root = tmp_path_factory.mktemp("datasets")
    fleet = root / "fleet.toml"
    fleet.write_text(FLEET)
    specs = {name: writer(root / name).spec for name, writer in WRITERS.items()}
    converted = {name: root / f"{name}.npz" for name in specs}
    # `convert` as the command line does it, in this process (its CLI is tested with the real excerpts)
    converts = {name: convert_scenario(spec, converted[name]) for name, spec in specs.items()}
    replayed = f"{REPLAYED}-file"
    specs_run = {**specs, replayed: f"file:{converted[REPLAYED]}"}
    outs = {name: root / f"run_{name}" for name in specs_run}
    commands = [[*COMMAND, "--fleet", str(fleet), "--scenario", spec, "--out", str(outs[name])] for name, spec in specs_run.items()]
    results = dict(zip(specs_run, launch_concurrently(commands), strict=True))
    runs = {name: DatasetRun(specs[name], outs[name], results[name], converted[name], converts[name]) for name in specs}
    runs[replayed] = DatasetRun(specs_run[replayed], outs[replayed], results[replayed], converted[REPLAYED], converts[REPLAYED])
    return runs


@pytest.mark.parametrize("name", list(WRITERS))
def test_each_dataset_runs_as_a_fleet_that_fuses_what_its_parties_saw(dataset_runs: dict[str, DatasetRun], name: str) -> None:
    run = dataset_runs[name]
    assert run.result.returncode == 0, run.result.stderr[-3000:]
    scenario = Scenario.load(run.out / "scenario.npz")
    assert scenario.views is not None and len(scenario.iv_ids) >= 2
    metrics = read_metrics(run.out)
    vehicles = metrics["vehicles"]
    assert sorted(v["object_id"] for v in vehicles.values()) == sorted(scenario.iv_ids)
    fused_shares = 0
    for vehicle_id, vehicle in vehicles.items():
        assert vehicle["perception"]["detector"] == "dataset" and vehicle["perception"]["visibility"] == scenario.views.source
        assert vehicle["tracking"]["detector"] == "dataset"
        assert vehicle["packets"]["sent"] > 0, vehicle_id
        fusion = vehicle["settings"].get("fusion")
        assert fusion is not None and fusion["n_gt"] > 0, vehicle_id
        fused_shares += vehicle["settings"].get("fusion_S", {}).get("n_matched", 0)
    # Some vehicle scored a target it knew only from a peer's share: the views differ between parties.
    assert fused_shares > 0, {v: s["settings"].keys() for v, s in vehicles.items()}


@pytest.mark.parametrize("name", list(WRITERS))
def test_convert_writes_the_scenario_the_run_replayed(dataset_runs: dict[str, DatasetRun], name: str) -> None:
    run = dataset_runs[name]
    assert run.convert_result.name.startswith(f"{name}:")  # the scenario names its dataset
    converted, replayed = Scenario.load(run.converted), Scenario.load(run.out / "scenario.npz")
    assert converted.name == replayed.name and converted.iv_ids == replayed.iv_ids
    for field in ("timestamps_ns", "object_ids", "object_class", "size_m", "position_m", "yaw_rad", "velocity_mps", "valid"):
        np.testing.assert_array_equal(getattr(converted, field), getattr(replayed, field), err_msg=field)
    assert converted.views is not None and replayed.views is not None and converted.views.source == replayed.views.source
    for field in ("party_ids", "seen", "position_m", "yaw_rad"):
        np.testing.assert_array_equal(getattr(converted.views, field), getattr(replayed.views, field), err_msg=f"views.{field}")


def test_a_converted_dataset_replays_identically(dataset_runs: dict[str, DatasetRun]) -> None:
    run, replay = dataset_runs[REPLAYED], dataset_runs[f"{REPLAYED}-file"]
    assert run.result.returncode == 0 and replay.result.returncode == 0, replay.result.stderr[-3000:]
    original, replayed = read_metrics(run.out), read_metrics(replay.out)
    for vehicle_id, vehicle in original["vehicles"].items():
        assert replayed["vehicles"][vehicle_id]["settings"] == vehicle["settings"], vehicle_id
