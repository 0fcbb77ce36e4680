"""The individual stack on a tiny scene: rates on the local clock and forecast anchoring."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle_agent.config import AgentConfig, ClockConfig
from vehicle_agent.scenario.model import Scenario
from vehicle_agent.stack import VehicleStack

DT_NS = 100_000_000


def _scene(t: int = 30) -> Scenario:
    """Ego IV 0 parked at the origin; target 1 drives +x at 5 m/s from (10, 3)."""
    n = 2
    position = np.zeros((t, n, 3))
    position[:, 1, 0] = 10.0 + 5.0 * np.arange(t) * 0.1
    position[:, 1, 1] = 3.0
    velocity = np.zeros((t, n, 2))
    velocity[:, 1, 0] = 5.0
    return Scenario(
        name="test:stack", timestamps_ns=np.arange(t, dtype=np.int64) * DT_NS, object_ids=np.array([0, 1], dtype=np.int64),
        object_class=np.zeros(n, dtype=np.int64), size_m=np.tile([4.5, 1.9, 1.5], (n, 1)), position_m=position,
        yaw_rad=np.zeros((t, n)), velocity_mps=velocity, valid=np.ones((t, n), dtype=bool), iv_ids=(0,),
    )


def _config(**overrides: object) -> AgentConfig:
    return AgentConfig(run_id="t", vehicle_id="iv_0", object_id=0, scenario_path="-", router_endpoint="-", peers=(), **overrides)  # type: ignore[arg-type]


def test_every_tick_perceives_and_predicts_at_10_hz() -> None:
    scene = _scene()
    stack = VehicleStack(_config(), scene)
    outputs = [stack.step(int(t)) for t in scene.timestamps_ns]
    assert all(o.frame_index == k for k, o in enumerate(outputs))
    assert all(o.forecasts is not None and o.forecasts.n_targets == 1 for o in outputs)
    last = outputs[-1].forecasts
    assert last.n_steps == 20 and last.step_s == pytest.approx(0.1)
    # After 3 s of constant-velocity measurements the forecast follows the truth closely.
    truth_end = 10.0 + 5.0 * (29 * 0.1 + 2.0)
    assert last.mean_xy_m[0, -1, 0] == pytest.approx(truth_end, abs=0.3)
    assert np.all(np.diff(last.var_xy_m2[0, :, 0]) > 0)


def test_lower_rates_skip_ticks() -> None:
    scene = _scene()
    stack = VehicleStack(_config(frame_rate_hz=5.0, prediction_rate_hz=2.5), scene)
    outputs = [stack.step(int(t)) for t in scene.timestamps_ns]
    frames = [o.frame_index for o in outputs if o.frame_index is not None]
    predictions = [k for k, o in enumerate(outputs) if o.forecasts is not None]
    assert frames == list(range(0, 30, 2))
    assert predictions == list(range(0, 30, 4))
    # A forecast is anchored at the last perceived frame, not at the tick that made it.
    assert all(outputs[k].forecast_frame_index == k - k % 2 for k in predictions)


def test_clock_offset_stamps_forecasts_with_local_time() -> None:
    scene = _scene()
    stack = VehicleStack(_config(clock=ClockConfig(offset_s=0.25)), scene)
    output = stack.step(int(scene.timestamps_ns[3]))
    assert output.local_time_ns == scene.timestamps_ns[3] + 250_000_000
    assert output.forecasts is not None and output.forecasts.prediction_time_ns == scene.timestamps_ns[3] + 250_000_000


def test_ego_missing_from_a_frame_skips_perception() -> None:
    scene = _scene()
    valid = scene.valid.copy()
    valid[2, 0] = False
    position = scene.position_m.copy()
    broken = Scenario(**{**{f: getattr(scene, f) for f in ("name", "timestamps_ns", "object_ids", "object_class", "size_m", "yaw_rad", "velocity_mps", "iv_ids")}, "valid": valid, "position_m": position})
    stack = VehicleStack(_config(), broken)
    outputs = [stack.step(int(t)) for t in broken.timestamps_ns[:4]]
    assert outputs[2].frame_index is None and stack.ego_missing_frames == 1
    assert outputs[3].frame_index == 3
