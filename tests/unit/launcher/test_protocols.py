"""The paper's protocols 12 / 23, the dataset's own frame rate, and the --detector override."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from launcher.evaluation.evaluate import EvaluationConfig, score_record
from launcher.fleet import FleetSpec, check_detectors, fleet_vehicles, resolve_agent_configs, scenario_rate_settings, with_detector
from launcher.protocols import PROTOCOLS, protocol_named, with_protocol
from launcher.run import RunOptions
from launcher.scoring import perception_entry
from vehicle_agent.config import AgentConfig, DetectorKind
from vehicle_agent.scenario.model import PartyViews, Scenario
from vehicle_agent.transport.messages import ForecastRecord


def _scenario(rate_hz: float = 10.0, t: int = 60, first_valid: int = 0, views: bool = False) -> Scenario:
    """Ego IV 0 at the origin; target 1 parked at (10, 0), present from frame `first_valid` on."""
    n = 2
    position = np.zeros((t, n, 3))
    position[:, 1, 0] = 10.0
    valid = np.ones((t, n), dtype=bool)
    valid[:first_valid, 1] = False
    seen = np.zeros((t, 1, n), dtype=bool)
    seen[:, 0, 1] = valid[:, 1]
    return Scenario(
        name="test:protocol",
        timestamps_ns=np.round(np.arange(t) * 1e9 / rate_hz).astype(np.int64),
        object_ids=np.arange(n, dtype=np.int64),
        object_class=np.zeros(n, dtype=np.int64),
        size_m=np.tile([4.0, 2.0, 1.5], (n, 1)),
        position_m=position,
        yaw_rad=np.zeros((t, n)),
        velocity_mps=np.zeros((t, n, 2)),
        valid=valid,
        iv_ids=(0,),
        views=PartyViews(party_ids=np.array([0]), seen=seen, source="test: its labels") if views else None,
    )


def _configs(scenario: Scenario, fleet: dict | None = None) -> list[AgentConfig]:
    vehicles = fleet_vehicles(FleetSpec.parse(fleet), scenario)
    return resolve_agent_configs(
        vehicles, run_id="r", scenario_path=Path("/s.npz"), router_endpoint="tcp/127.0.0.1:7447", mode="lockstep", seed=0
    )


def _parked_record(frame: int, scenario: Scenario, n_steps: int, step_s: float) -> ForecastRecord:
    return ForecastRecord(
        vehicle="iv_0",
        setting="individual",
        tick=frame,
        gps_ns=int(scenario.timestamps_ns[frame]),
        frame_index=frame,
        prediction_time_ns=int(scenario.timestamps_ns[frame]),
        step_s=step_s,
        target_id=np.array([1]),
        target_class=np.zeros(1, dtype=np.int8),
        size_m=np.array([[4.0, 2.0, 1.5]], dtype=np.float32),
        state_xy_m=np.array([[10.0, 0.0]]),
        yaw_rad=np.zeros(1, dtype=np.float32),
        mean_xy_m=np.tile([10.0, 0.0], (1, n_steps, 1)).astype(np.float32),
    )


def test_the_protocols_are_the_papers() -> None:
    assert (PROTOCOLS["12"].history_s, PROTOCOLS["12"].horizon_s) == (1.0, 2.0)
    assert (PROTOCOLS["23"].history_s, PROTOCOLS["23"].horizon_s) == (2.0, 3.0)
    with pytest.raises(ValueError, match=r"unknown evaluation protocol '34'.*12 \(1 s of history, 2 s horizon\)"):
        protocol_named("34")


@pytest.mark.parametrize("name", ["12", "23"])
def test_a_protocol_sets_every_horizon_and_the_evaluations_history(name: str) -> None:
    protocol = PROTOCOLS[name]
    configs = with_protocol(_configs(_scenario(), {"defaults": {"prediction": {"horizon_s": 5.0}}}), protocol)
    assert {c.prediction.horizon_s for c in configs} == {protocol.horizon_s}
    assert {c.prediction.horizon_steps for c in configs} == {round(protocol.horizon_s * 10)}
    options = RunOptions(protocol=name)
    assert options.evaluation.min_history_s == protocol.history_s and options.evaluation.protocol == name
    with pytest.raises(ValueError, match="unknown evaluation protocol"):
        RunOptions(protocol="99")


def test_a_protocol_whose_horizon_is_no_whole_number_of_steps_is_refused() -> None:
    configs = _configs(_scenario(), {"defaults": {"prediction": {"step_s": 0.4}}})
    with pytest.raises(ValueError, match=r"protocol 23 forecasts 3.0 s, which is no whole number of vehicle 'iv_0'"):
        with_protocol(configs, PROTOCOLS["23"])


@pytest.mark.parametrize(("history_s", "first_scored"), [(0.0, 20), (1.0, 30), (2.0, 40)])
def test_an_agent_is_scored_only_once_it_has_the_protocols_history(history_s: float, first_scored: int) -> None:
    scenario = _scenario(first_valid=20)
    config = EvaluationConfig(min_history_s=history_s)
    scored = [f for f in range(50) if score_record(scenario, 0, _parked_record(f, scenario, 10, 0.1), 50.0, config)["individual"].n_gt]
    assert scored[0] == first_scored and scored == list(range(first_scored, 50))
    with pytest.raises(ValueError, match="min_history_s"):
        EvaluationConfig(min_history_s=-1.0)


def test_a_dataset_at_another_frame_rate_sets_the_vehicles_rates_unless_the_fleet_does() -> None:
    assert scenario_rate_settings(_scenario(10.0)) == {}
    assert scenario_rate_settings(_scenario(10.04)) == {}  # a recording's jitter around 10 Hz
    (config,) = _configs(_scenario(2.5))
    assert config.perception.frame_rate_hz == 2.5 and config.link.broadcast_rate_hz == 2.5
    assert config.prediction.rate_hz == 2.5 and config.prediction.step_s == pytest.approx(0.4)
    assert config.prediction.horizon_steps == 5
    (own,) = _configs(_scenario(2.5), {"defaults": {"prediction": {"step_s": 0.2, "rate_hz": 5.0}}})
    assert own.prediction.step_s == 0.2 and own.prediction.rate_hz == 5.0 and own.perception.frame_rate_hz == 2.5


def test_the_detector_override_and_its_check_against_the_scenario() -> None:
    with_views = _scenario(views=True)
    configs = with_detector(_configs(with_views), "dataset")
    assert {c.perception.detector for c in configs} == {DetectorKind.DATASET}
    check_detectors(configs, with_views)
    assert perception_entry(configs[0], with_views) == {"detector": "dataset", "range_m": 50.0, "visibility": "test: its labels"}
    with pytest.raises(ValueError, match=r"vehicle 'iv_0': perception.detector 'dataset' .* records no such views"):
        check_detectors(configs, _scenario())
    with pytest.raises(ValueError, match=r"--detector replay: vehicle 'iv_0': .*replay.path"):
        with_detector(_configs(with_views), "replay")
    ray_cast = dataclasses.replace(configs[0], perception=_configs(with_views)[0].perception)
    assert perception_entry(ray_cast, with_views)["detector"] == "gt_occ"


def test_trackers_assume_the_noise_of_a_noisy_reference_unless_the_fleet_sets_it() -> None:
    noisy = dataclasses.replace(_scenario(), reference_noise_m=0.12)
    (gt_id,) = _configs(noisy)
    assert gt_id.tracker.measurement_std_m == pytest.approx(np.hypot(0.05, 0.12), abs=1e-4)
    (mot,) = _configs(noisy, {"defaults": {"tracker": {"kind": "mot"}}})
    assert mot.tracker.measurement_std_m == pytest.approx(np.hypot(0.2, 0.12), abs=1e-4)
    (own,) = _configs(noisy, {"defaults": {"tracker": {"measurement_std_m": 0.5}}})
    assert own.tracker.measurement_std_m == 0.5
    (exact,) = _configs(_scenario())
    assert exact.tracker.measurement_std_m == 0.05
