"""AgentConfig: JSON persistence, strict parsing and validation with the field named."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest

from vehicle_agent.config import AgentConfig, ClockConfig, DetectorKind, PredictorKind, RunMode, TrackerConfig


def _base(**overrides: Any) -> dict[str, Any]:
    data: dict[str, Any] = dict(
        run_id="run-1",
        vehicle_id="iv_0",
        object_id=7,
        scenario_path="/tmp/scenario.npz",
        router_endpoint="tcp/127.0.0.1:7447",
        peers=("iv_1", "iv_2"),
    )
    data.update(overrides)
    return data


def _config(**overrides: Any) -> AgentConfig:
    return AgentConfig(**_base(**overrides))


def test_save_load_round_trip_with_nested_configs_and_enums(tmp_path: Path) -> None:
    config = _config(
        mode=RunMode.REALTIME,
        detector=DetectorKind.GT,
        predictor=PredictorKind.KALMAN,
        eval_range_m=80.0,
        prediction_horizon_s=3.0,
        clock=ClockConfig(offset_s=0.05, drift_ppm=-12.5),
        tracker=TrackerConfig(lifetime_frames=3, size_ema_alpha=0.5, cov_trace_history=20),
    )
    path = tmp_path / "iv_0.json"
    config.save(path)
    loaded = AgentConfig.load(path)
    assert loaded == config
    assert isinstance(loaded.mode, RunMode) and loaded.mode is RunMode.REALTIME
    assert isinstance(loaded.clock, ClockConfig) and loaded.clock.drift_ppm == -12.5
    assert isinstance(loaded.tracker, TrackerConfig) and loaded.tracker.lifetime_frames == 3
    assert loaded.peers == ("iv_1", "iv_2")


def test_saved_json_is_plain(tmp_path: Path) -> None:
    path = tmp_path / "cfg.json"
    _config(mode=RunMode.LOCKSTEP).save(path)
    data = json.loads(path.read_text())
    # Enums are written by value and nested dataclasses as objects: readable by non-Python tools.
    assert data["mode"] == "lockstep" and data["detector"] == "gt_occ" and data["predictor"] == "kf"
    assert data["peers"] == ["iv_1", "iv_2"]
    assert data["clock"] == {"offset_s": 0.0, "drift_ppm": 0.0, "offset_known": True}
    assert data["tracker"]["lifetime_frames"] == 5
    assert data["eval_range_m"] is None


def test_from_json_defaults_for_missing_optional_fields() -> None:
    config = AgentConfig.from_json({**_base(), "peers": ["iv_1"], "clock": {"offset_s": 0.1}})
    assert config.peers == ("iv_1",)
    assert config.clock == ClockConfig(offset_s=0.1, drift_ppm=0.0)
    assert config.tracker == TrackerConfig()
    assert config.mode is RunMode.LOCKSTEP


@pytest.mark.parametrize(
    "field",
    [
        "frame_rate_hz",
        "prediction_rate_hz",
        "broadcast_rate_hz",
        "prediction_horizon_s",
        "prediction_step_s",
        "perception_range_m",
        "position_quantum_m",
    ],
)
@pytest.mark.parametrize("value", [0.0, -1.0], ids=["zero", "negative"])
def test_non_positive_values_rejected(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        _config(**{field: value})


def test_horizon_shorter_than_step_rejected() -> None:
    with pytest.raises(ValueError, match="prediction_step_s"):
        _config(prediction_horizon_s=0.05, prediction_step_s=0.1)


def test_horizon_equal_to_step_is_one_step() -> None:
    assert _config(prediction_horizon_s=0.5, prediction_step_s=0.5).horizon_steps == 1


@pytest.mark.parametrize("threshold", [-0.01, 1.01], ids=["below", "above"])
def test_occlusion_threshold_outside_unit_interval_rejected(threshold: float) -> None:
    with pytest.raises(ValueError, match="occlusion_threshold"):
        _config(occlusion_threshold=threshold)


@pytest.mark.parametrize("threshold", [0.0, 1.0], ids=["zero", "one"])
def test_occlusion_threshold_bounds_accepted(threshold: float) -> None:
    assert _config(occlusion_threshold=threshold).occlusion_threshold == threshold


def test_vehicle_listing_itself_as_peer_rejected() -> None:
    with pytest.raises(ValueError, match="iv_0.*peers"):
        _config(peers=("iv_1", "iv_0"))


@pytest.mark.parametrize("vehicle_id", ["", "iv/0", "iv*"], ids=["empty", "slash", "wildcard"])
def test_vehicle_id_must_be_a_key_segment(vehicle_id: str) -> None:
    with pytest.raises(ValueError, match="vehicle_id"):
        _config(vehicle_id=vehicle_id, peers=())


def test_unknown_key_rejected_with_its_name() -> None:
    with pytest.raises(ValueError, match="frame_rat_hz"):
        AgentConfig.from_json({**_base(peers=["iv_1"]), "frame_rat_hz": 20.0})


def test_unknown_nested_key_rejected_with_its_path() -> None:
    with pytest.raises(ValueError, match=r"clock.*drift_pmm"):
        AgentConfig.from_json({**_base(peers=["iv_1"]), "clock": {"drift_pmm": 3.0}})


@pytest.mark.parametrize(
    ("field", "value"), [("mode", "fast"), ("detector", "yolo"), ("predictor", "lstm")], ids=["mode", "detector", "predictor"]
)
def test_bad_enum_value_rejected_with_field_name(field: str, value: str) -> None:
    with pytest.raises(ValueError, match=field):
        AgentConfig.from_json({**_base(peers=["iv_1"]), field: value})


def test_missing_required_field_is_value_error() -> None:
    data = _base(peers=["iv_1"])
    del data["router_endpoint"]
    with pytest.raises(ValueError, match="router_endpoint"):
        AgentConfig.from_json(data)


def test_invalid_nested_tracker_value_named() -> None:
    with pytest.raises(ValueError, match="tracker.*size_ema_alpha"):
        AgentConfig.from_json({**_base(peers=["iv_1"]), "tracker": {"size_ema_alpha": 0.0}})


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("lifetime_frames", -1),
        ("measurement_std_m", 0.0),
        ("accel_noise_std_mps2", -1.0),
        ("size_ema_alpha", 1.5),
        ("cov_trace_history", 0),
    ],
    ids=["lifetime", "meas-std", "accel-noise", "alpha", "history"],
)
def test_tracker_config_validation(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        TrackerConfig(**{field: value})


def test_load_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        AgentConfig.load(tmp_path / "nope.json")


def test_load_invalid_json(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        AgentConfig.load(path)


def test_non_mapping_rejected() -> None:
    with pytest.raises(ValueError, match="mapping"):
        AgentConfig.from_json(["run-1"])  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("horizon_s", "step_s", "steps"),
    [(2.0, 0.1, 20), (3.0, 0.1, 30), (1.0, 0.25, 4), (0.3, 0.1, 3)],
    ids=["2s", "3s", "quarter-steps", "float-rounding"],
)
def test_horizon_steps(horizon_s: float, step_s: float, steps: int) -> None:
    assert _config(prediction_horizon_s=horizon_s, prediction_step_s=step_s).horizon_steps == steps


def test_evaluation_range_defaults_to_perception_range() -> None:
    assert _config(perception_range_m=70.0).evaluation_range_m == 70.0
    assert _config(perception_range_m=70.0, eval_range_m=100.0).evaluation_range_m == 100.0


def test_config_is_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        _config().seed = 3  # type: ignore[misc]
