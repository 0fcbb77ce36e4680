"""Scenario specs: schemes, options, bare .npz paths, conversion and clear errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from launcher.cli import app
from launcher.scenarios import SOURCES, convert_scenario, resolve_scenario, spec_with_option, split_spec
from tests.unit.vehicle_agent.scenario.raw_fixtures import REAL_AV2_LOG, REAL_L5KIT, real, write_av2_log, write_eth_ucy, write_l5kit_zarr
from vehicle_agent.perception.occlusion_summary import iv_occlusion
from vehicle_agent.scenario.model import Scenario


def _tiny() -> Scenario:
    t, n = 3, 2
    return Scenario(
        name="test:tiny",
        timestamps_ns=np.arange(t, dtype=np.int64) * 100_000_000,
        object_ids=np.array([0, 1], dtype=np.int64),
        object_class=np.zeros(n, dtype=np.int64),
        size_m=np.ones((n, 3)),
        position_m=np.zeros((t, n, 3)),
        yaw_rad=np.zeros((t, n)),
        velocity_mps=np.zeros((t, n, 2)),
        valid=np.ones((t, n), dtype=bool),
        iv_ids=(0,),
    )


def test_file_scheme_and_bare_path_load_a_saved_scenario(tmp_path: Path) -> None:
    path = tmp_path / "scene.npz"
    _tiny().save(path)
    for spec in (f"file:{path}", str(path)):
        loaded = resolve_scenario(spec, seed=0)
        assert loaded.name == "test:tiny" and loaded.iv_ids == (0,)
        np.testing.assert_array_equal(loaded.timestamps_ns, _tiny().timestamps_ns)


@pytest.mark.parametrize(
    "spec", ["nope:thing", "builtin:", "urban", "builtin:highway"], ids=["unknown-scheme", "empty-argument", "no-scheme", "unknown-builtin"]
)
def test_bad_specs_name_what_is_wrong(spec: str) -> None:
    with pytest.raises(ValueError, match="scenario"):
        resolve_scenario(spec, seed=0)


def test_missing_file_is_reported(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        resolve_scenario(f"file:{tmp_path / 'missing.npz'}", seed=0)


def test_corrupt_file_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "bad.npz"
    path.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a valid scenario archive"):
        resolve_scenario(str(path), seed=0)


# --- real-data schemes, options and conversion -------------------------------------------------


@pytest.fixture
def raw(tmp_path: Path) -> dict[str, Path]:
    return {
        "av2": write_av2_log(tmp_path / "log"),
        "l5kit": write_l5kit_zarr(tmp_path / "l5" / "scene.zarr").parent,
        "ethucy": write_eth_ucy(tmp_path / "walkers.txt"),
    }


def test_real_data_schemes_resolve(raw: dict[str, Path]) -> None:
    assert resolve_scenario(f"av2:{raw['av2']}", seed=0).iv_ids[0] == 0
    assert resolve_scenario(f"l5kit:{raw['l5kit']}", seed=0).name == "l5kit:scene.zarr/0"
    assert resolve_scenario(f"ethucy:{raw['ethucy']}", seed=0).iv_ids == ()


def test_ivs_and_scene_options(raw: dict[str, Path]) -> None:
    assert len(resolve_scenario(f"av2:{raw['av2']}?ivs=2", seed=0).iv_ids) == 2
    assert resolve_scenario(f"l5kit:{raw['l5kit']}?ivs=1&scene=0", seed=0).iv_ids == (0,)
    source, argument, options = split_spec(f"l5kit:{raw['l5kit']}?scene=0&ivs=3")
    assert source.scheme == "l5kit" and argument == str(raw["l5kit"]) and options == {"scene": "0", "ivs": "3"}


@pytest.mark.parametrize(
    ("suffix", "message"),
    [
        ("?ivs=0", "ivs must be at least 1"),
        ("?ivs=many", "ivs must be an integer"),
        ("?color=red", "unknown option 'color'"),
        ("?ivs=2&ivs=3", "given twice"),
        ("?ivs", "name=value"),
        ("?scene=4", "scene index 4 does not exist"),
    ],
    ids=["zero-ivs", "text-ivs", "unknown-option", "twice", "no-value", "bad-scene"],
)
def test_bad_options_name_what_is_wrong(raw: dict[str, Path], suffix: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        resolve_scenario(f"l5kit:{raw['l5kit']}{suffix}", seed=0)


def test_spec_with_option() -> None:
    assert spec_with_option("av2:/data/log", "ivs", 3) == "av2:/data/log?ivs=3"
    assert spec_with_option("l5kit:/d?scene=1", "ivs", 2) == "l5kit:/d?scene=1&ivs=2"
    assert spec_with_option("av2:/d?ivs=2", "ivs", 2) == "av2:/d?ivs=2"
    with pytest.raises(ValueError, match="conflicts"):
        spec_with_option("av2:/d?ivs=2", "ivs", 3)
    with pytest.raises(ValueError, match="takes no option 'ivs'"):
        spec_with_option("ethucy:/d.txt", "ivs", 3)


def test_missing_raw_input_is_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="Argoverse 2 log directory"):
        resolve_scenario(f"av2:{tmp_path / 'nope'}", seed=0)
    with pytest.raises(FileNotFoundError, match="Lyft L5 zarr directory"):
        resolve_scenario(f"l5kit:{tmp_path / 'nope'}", seed=0)
    with pytest.raises(FileNotFoundError, match="ETH/UCY trajectory file"):
        resolve_scenario(f"ethucy:{tmp_path / 'nope.txt'}", seed=0)


def test_convert_writes_a_file_that_the_file_scheme_loads(raw: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "out" / "log.npz"
    stages: list[float] = []
    written = convert_scenario(f"av2:{raw['av2']}", out, n_ivs=2, progress=lambda stage, done: stages.append(done))
    assert len(written.iv_ids) == 2 and stages[-1] == 1.0 and stages == sorted(stages)
    loaded = resolve_scenario(f"file:{out}", seed=0)
    assert loaded.iv_ids == written.iv_ids and loaded.name == written.name
    np.testing.assert_array_equal(loaded.position_m, written.position_m)
    assert sorted(p.name for p in out.parent.iterdir()) == ["log.npz"]  # no partial file left behind


def test_convert_refuses_to_overwrite_and_needs_npz(raw: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "taken.npz"
    out.write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="already exists"):
        convert_scenario(f"av2:{raw['av2']}", out)
    assert out.read_bytes() == b"precious"
    with pytest.raises(ValueError, match="must end in .npz"):
        convert_scenario(f"av2:{raw['av2']}", tmp_path / "scene.bin")


def test_cli_convert_then_list(raw: dict[str, Path], tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "l5.npz"
    result = runner.invoke(app, ["convert", f"l5kit:{raw['l5kit']}", str(out), "--ivs", "2"])
    assert result.exit_code == 0, result.output
    assert "wrote" in result.output and "occluded" in result.output and f"file:{out}" in result.output
    assert Scenario.load(out).iv_ids == (0, 1)
    again = runner.invoke(app, ["convert", f"l5kit:{raw['l5kit']}", str(out)])
    assert again.exit_code == 1 and "already exists" in again.output
    bad = runner.invoke(app, ["convert", f"av2:{tmp_path / 'missing'}", str(tmp_path / "x.npz")])
    assert bad.exit_code == 2 and "does not exist" in bad.output and not (tmp_path / "x.npz").exists()
    walkers = runner.invoke(app, ["convert", f"ethucy:{raw['ethucy']}", str(tmp_path / "w.npz")])
    assert walkers.exit_code == 0 and "no IVs" in walkers.output
    listing = runner.invoke(app, ["list"])
    assert listing.exit_code == 0
    for scheme in SOURCES:
        assert f"{scheme}:" in listing.output


# --- the acceptance figure: how much of each IV's in-range ground truth is occluded ----------------

MIN_OCCLUDED_FRACTION = 0.10


@pytest.mark.parametrize("spec", ["av2", "l5kit"])
def test_real_recordings_give_at_least_three_ivs_with_occluded_views(spec: str) -> None:
    path = real(REAL_AV2_LOG if spec == "av2" else REAL_L5KIT)
    scenario = resolve_scenario(f"{spec}:{path}", seed=0)
    assert len(scenario.iv_ids) >= 3
    # The agents' defaults: 50 m perception range, 16 rays, boxes scoring above 0.75 are missed.
    summaries = iv_occlusion(scenario, perception_range_m=50.0, n_rays=16, occlusion_threshold=0.75)
    for summary in summaries:
        print(
            f"{scenario.name} IV {summary.object_id}: {summary.n_occluded}/{summary.n_in_range} in-range boxes occluded "
            f"= {summary.occluded_fraction:.1%}"
        )
        assert summary.n_in_range > 0 and not math.isnan(summary.occluded_fraction)
        assert summary.occluded_fraction >= MIN_OCCLUDED_FRACTION


def test_builtin_urban_takes_the_number_of_ivs() -> None:
    assert resolve_scenario("builtin:urban?ivs=6", 0).iv_ids == tuple(range(6))
    assert resolve_scenario("builtin:urban", 0).iv_ids == tuple(range(4))
    with pytest.raises(ValueError, match="at most 8 IVs"):
        resolve_scenario("builtin:urban?ivs=9", 0)
    with pytest.raises(ValueError, match="at least 1"):
        resolve_scenario("builtin:urban?ivs=0", 0)
