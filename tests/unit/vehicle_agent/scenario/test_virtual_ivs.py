"""Virtual IVs: which recorded vehicles become IVs."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle_agent.scenario.model import ObjectClass, Scenario
from vehicle_agent.scenario.virtual_ivs import IvSelection, choose_virtual_ivs, with_virtual_ivs

T = 10


def _scene() -> Scenario:
    """Recording car 0 drives along x; others: see the comments (distances to car 0)."""
    t = np.arange(T, dtype=np.float64)
    #           id: class                 y offset  valid frames
    layout = {
        10: (ObjectClass.CAR, 10.0, range(10)),  # near, whole recording
        11: (ObjectClass.TRUCK, 20.0, range(10)),  # near, whole recording, farther than 10
        12: (ObjectClass.BUS, 5.0, range(7)),  # near, shorter-lived
        13: (ObjectClass.PEDESTRIAN, 2.0, range(10)),  # not a vehicle
        14: (ObjectClass.CAR, 80.0, range(10)),  # never near
        15: (ObjectClass.VAN, 10.0, range(4)),  # near for 4 of 10 frames only (< 50%)
    }
    ids = [0, *layout]
    n = len(ids)
    position = np.zeros((T, n, 3))
    valid = np.zeros((T, n), dtype=bool)
    position[:, :, 0] = t[:, None] * 5.0
    valid[:, 0] = True
    classes = [int(ObjectClass.CAR)]
    for k, (cls, offset_m, frames) in enumerate(layout.values(), start=1):
        position[:, k, 1] = offset_m
        valid[list(frames), k] = True
        classes.append(int(cls))
    return Scenario(
        name="test:ivs",
        timestamps_ns=np.arange(T, dtype=np.int64) * 100_000_000,
        object_ids=np.array(ids, dtype=np.int64),
        object_class=np.array(classes, dtype=np.int64),
        size_m=np.tile([4.5, 1.9, 1.5], (n, 1)),
        position_m=np.where(valid[..., None], position, 0.0),
        yaw_rad=np.zeros((T, n)),
        velocity_mps=np.zeros((T, n, 2)),
        valid=valid,
        iv_ids=(0,),
    )


@pytest.mark.parametrize(
    ("n_ivs", "expected"),
    [(1, (0,)), (2, (0, 10)), (3, (0, 10, 11)), (4, (0, 10, 11, 12)), (9, (0, 10, 11, 12))],
    ids=["only-recording", "longest-nearest", "tie-broken-by-distance", "shorter-lived-last", "fewer-than-asked"],
)
def test_recording_vehicle_then_longest_lived_nearby_vehicles(n_ivs: int, expected: tuple[int, ...]) -> None:
    assert choose_virtual_ivs(_scene(), 0, IvSelection(n_ivs=n_ivs)) == expected


def test_nearness_rule_and_eligibility_are_configurable() -> None:
    scene = _scene()
    assert choose_virtual_ivs(scene, 0, IvSelection(n_ivs=9, near_radius_m=100.0)) == (0, 10, 11, 14, 12)
    assert choose_virtual_ivs(scene, 0, IvSelection(n_ivs=9, near_fraction=0.4)) == (0, 10, 11, 12, 15)
    eligible = np.ones(scene.n_objects, dtype=bool)
    eligible[scene.index_of(10)] = False
    assert choose_virtual_ivs(scene, 0, IvSelection(n_ivs=3), eligible) == (0, 11, 12)
    assert with_virtual_ivs(scene, 0, IvSelection(n_ivs=2)).iv_ids == (0, 10)


@pytest.mark.parametrize("n_ivs", [0, -1, 2.5, True], ids=["zero", "negative", "float", "bool"])
def test_fewer_than_one_iv_is_an_error(n_ivs: object) -> None:
    with pytest.raises(ValueError, match="at least 1"):
        IvSelection(n_ivs=n_ivs)  # type: ignore[arg-type]


def test_bad_nearness_settings_are_errors() -> None:
    with pytest.raises(ValueError, match="near_radius_m"):
        IvSelection(near_radius_m=0.0)
    with pytest.raises(ValueError, match="near_fraction"):
        IvSelection(near_fraction=1.5)
