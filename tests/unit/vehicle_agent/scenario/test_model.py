"""The unified scenario model: validation names the bad field; save/load round-trips."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from vehicle_agent.scenario.model import ObjectClass, Scenario


def _fields() -> dict:
    t, n = 4, 3
    position = np.zeros((t, n, 3))
    position[:, :, 0] = np.arange(n) * 10.0
    return {
        "name": "test:model",
        "timestamps_ns": np.arange(t, dtype=np.int64) * 100_000_000 + 5,
        "object_ids": np.array([7, 8, 9], dtype=np.int64),
        "object_class": np.array([0, 3, 5], dtype=np.int64),
        "size_m": np.tile([4.5, 1.9, 1.5], (n, 1)),
        "position_m": position,
        "yaw_rad": np.zeros((t, n)),
        "velocity_mps": np.zeros((t, n, 2)),
        "valid": np.ones((t, n), dtype=bool),
        "iv_ids": (7,),
    }


def test_properties() -> None:
    scenario = Scenario(**_fields())
    assert scenario.n_frames == 4 and scenario.n_objects == 3
    assert scenario.dt_s == pytest.approx(0.1) and scenario.duration_s == pytest.approx(0.3)
    assert scenario.is_iv.tolist() == [True, False, False]
    assert scenario.index_of(9) == 2
    assert scenario.frame_at(5) == 0 and scenario.frame_at(100_000_004) == 0 and scenario.frame_at(100_000_005) == 1
    assert scenario.frame_at(-10) == 0 and scenario.frame_at(10**12) == 3
    with pytest.raises(KeyError, match="42"):
        scenario.index_of(42)


def test_save_load_round_trip(tmp_path: Path) -> None:
    scenario = Scenario(**_fields())
    scenario.save(tmp_path / "s.npz")
    loaded = Scenario.load(tmp_path / "s.npz")
    assert loaded.name == scenario.name and loaded.iv_ids == scenario.iv_ids
    for field in dataclasses.fields(Scenario):
        value = getattr(scenario, field.name)
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(getattr(loaded, field.name), value)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("timestamps_ns", np.array([0, 2, 1, 3], dtype=np.int64), "strictly increasing"),
        ("timestamps_ns", np.arange(4, dtype=np.float64), "dtype"),
        ("object_ids", np.array([7, 7, 9], dtype=np.int64), "unique"),
        ("object_class", np.array([0, 3, 17], dtype=np.int64), "ObjectClass"),
        ("size_m", np.zeros((3, 3)), "positive"),
        ("position_m", np.zeros((4, 2, 3)), "position_m has shape"),
        ("iv_ids", (99,), "iv_ids"),
    ],
    ids=["unordered-time", "float-time", "duplicate-ids", "unknown-class", "zero-size", "wrong-shape", "unknown-iv"],
)
def test_validation_names_the_field(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Scenario(**{**_fields(), field: value})


def test_nan_in_a_valid_slot_is_rejected_but_allowed_where_invalid() -> None:
    fields = _fields()
    fields["position_m"][2, 1, 0] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        Scenario(**fields)
    fields["valid"][2, 1] = False
    Scenario(**fields)


def test_class_parse() -> None:
    assert ObjectClass.parse("Pedestrian") is ObjectClass.PEDESTRIAN
    with pytest.raises(ValueError, match="known classes"):
        ObjectClass.parse("tram")


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        Scenario.load(tmp_path / "missing.npz")
