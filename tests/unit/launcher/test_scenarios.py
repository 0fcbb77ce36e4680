"""Scenario specs: schemes, bare .npz paths and clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from launcher.scenarios import resolve_scenario
from vehicle_agent.scenario.model import Scenario


def _tiny() -> Scenario:
    t, n = 3, 2
    return Scenario(
        name="test:tiny", timestamps_ns=np.arange(t, dtype=np.int64) * 100_000_000, object_ids=np.array([0, 1], dtype=np.int64),
        object_class=np.zeros(n, dtype=np.int64), size_m=np.ones((n, 3)), position_m=np.zeros((t, n, 3)),
        yaw_rad=np.zeros((t, n)), velocity_mps=np.zeros((t, n, 2)), valid=np.ones((t, n), dtype=bool), iv_ids=(0,),
    )


def test_file_scheme_and_bare_path_load_a_saved_scenario(tmp_path: Path) -> None:
    path = tmp_path / "scene.npz"
    _tiny().save(path)
    for spec in (f"file:{path}", str(path)):
        loaded = resolve_scenario(spec, seed=0)
        assert loaded.name == "test:tiny" and loaded.iv_ids == (0,)
        np.testing.assert_array_equal(loaded.timestamps_ns, _tiny().timestamps_ns)


@pytest.mark.parametrize("spec", ["nope:thing", "builtin:", "urban", "builtin:highway"], ids=["unknown-scheme", "empty-argument", "no-scheme", "unknown-builtin"])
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
