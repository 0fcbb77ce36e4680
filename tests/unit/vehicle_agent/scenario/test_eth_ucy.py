"""ETH/UCY adapter: pedestrians-only scenarios with no IVs, on files written here and on the real benchmark files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tests.unit.vehicle_agent.scenario.raw_fixtures import REAL_ETH_UCY, real, write_eth_ucy
from vehicle_agent.scenario.conversion import RawDataError
from vehicle_agent.scenario.eth_ucy import PEDESTRIAN_SIZE_M, load_eth_ucy
from vehicle_agent.scenario.model import ObjectClass, Scenario


def test_walkers_on_a_regular_timeline_with_no_ivs(tmp_path: Path) -> None:
    scenario = load_eth_ucy(write_eth_ucy(tmp_path / "zara_tiny.txt"))
    assert scenario.name == "ethucy:zara_tiny" and scenario.iv_ids == ()
    # Frames 0..70 step 10 at 0.04 s per frame id; frame 50 has nobody but stays on the timeline.
    np.testing.assert_array_equal(scenario.timestamps_ns, np.arange(8) * 400_000_000)
    assert scenario.dt_s == pytest.approx(0.4)
    assert scenario.object_ids.tolist() == [1, 2]
    assert (scenario.object_class == ObjectClass.PEDESTRIAN).all()
    np.testing.assert_allclose(scenario.size_m, np.tile(PEDESTRIAN_SIZE_M, (2, 1)))
    assert scenario.valid[:, 0].tolist() == [True] * 4 + [False] * 4
    assert scenario.valid[:, 1].tolist() == [False, True, True, True, True, False, True, True]
    np.testing.assert_allclose(scenario.xy[3, 1], [5.0, 5.8])
    # 0.5 m per 0.4 s east, 0.4 m per 0.4 s north; the gap splits walker 2's track in two runs.
    np.testing.assert_allclose(scenario.velocity_mps[:4, 0], np.broadcast_to([1.25, 0.0], (4, 2)))
    np.testing.assert_allclose(scenario.velocity_mps[[1, 2, 3, 4, 6, 7], 1], np.broadcast_to([0.0, 1.0], (6, 2)))
    np.testing.assert_allclose(scenario.yaw_rad[:4, 0], 0.0)
    np.testing.assert_allclose(scenario.yaw_rad[[1, 4, 7], 1], 0.5 * math.pi)


def test_frame_period_is_configurable(tmp_path: Path) -> None:
    scenario = load_eth_ucy(write_eth_ucy(tmp_path / "a.txt"), frame_period_s=0.1)
    assert scenario.dt_s == pytest.approx(1.0)
    with pytest.raises(ValueError, match="frame_period_s"):
        load_eth_ucy(tmp_path / "a.txt", frame_period_s=0.0)


def test_zero_iv_scenario_round_trips(tmp_path: Path) -> None:
    scenario = load_eth_ucy(write_eth_ucy(tmp_path / "a.txt"))
    scenario.save(tmp_path / "a.npz")
    loaded = Scenario.load(tmp_path / "a.npz")
    assert loaded.iv_ids == () and loaded.n_objects == 2 and not loaded.is_iv.any()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "has no rows"),
        ("0\t1\t0.0\n10\t1\t0.5\n", "3 columns per line"),
        ("0\t1\t0.0\t0.0\n10\t1\t0.5\n", "not a whitespace-separated"),
        ("0\t1\tnorth\t0.0\n", "not a whitespace-separated"),
        ("0\t1.5\t0.0\t0.0\n10\t1.5\t0.5\t0.0\n", "ped_id must hold non-negative integers"),
        ("-10\t1\t0.0\t0.0\n10\t1\t0.5\t0.0\n", "frame_id must hold non-negative integers"),
        ("0\t1\t0.0\t0.0\n0\t2\t1.0\t0.0\n", "1 distinct frame"),
        ("0\t1\t0.0\t0.0\n10\t1\t0.5\t0.0\n10\t1\t0.6\t0.0\n", "ped_id 1 appears twice in frame_id 10"),
        ("0\t1\tnan\t0.0\n10\t1\t0.5\t0.0\n", "data row 1 has a non-finite value"),
    ],
    ids=["empty", "three-columns", "ragged", "text", "fractional-id", "negative-frame", "one-frame", "duplicate", "nan"],
)
def test_bad_files_name_what_is_wrong(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(RawDataError, match=message):
        load_eth_ucy(path)


def test_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="ETH/UCY trajectory file .*missing.txt"):
        load_eth_ucy(tmp_path / "missing.txt")


# --- the real benchmark files --------------------------------------------------------------------

REAL_FILES = {  # name: (rows, pedestrians) as listed in the excerpt's SOURCE.md
    "biwi_eth": (5492, 360),
    "biwi_hotel": (6543, 389),
    "crowds_zara01": (5153, 148),
    "crowds_zara02": (9722, 204),
    "crowds_zara03": (5005, 137),
    "students001": (21813, 415),
    "students003": (17953, 434),
    "uni_examples": (2747, 118),
}


@pytest.mark.parametrize("name", list(REAL_FILES))
def test_real_files_convert(name: str) -> None:
    scenario = load_eth_ucy(real(REAL_ETH_UCY / f"{name}.txt"))
    rows, pedestrians = REAL_FILES[name]
    assert scenario.n_objects == pedestrians and int(scenario.valid.sum()) == rows and scenario.iv_ids == ()
    assert scenario.dt_s == pytest.approx(0.4)
    # Walking speeds: the median moving walker is between a stroll and a run (biwi_eth is the known fast file).
    speed = np.linalg.norm(scenario.velocity_mps[scenario.valid], axis=1)
    assert 0.3 < np.median(speed) < 3.0
