"""Shared builders of random, physically plausible forecast packets for the codec tests."""

from __future__ import annotations

import numpy as np

from vehicle_agent.codec.packet import VARIANCE_MAX_M2, VARIANCE_MIN_M2, ForecastPacket
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.scenario.model import ObjectClass

SENDER_POSE = (1234.25, -845.5, 0.75)


def random_forecasts(
    rng: np.random.Generator,
    n_targets: int,
    n_steps: int,
    step_s: float = 0.1,
    *,
    origin_xy_m: tuple[float, float] = SENDER_POSE[:2],
    spread_m: float = 150.0,
) -> ForecastSet:
    """Targets within 500 m of `origin_xy_m`, smooth-ish forecasts within `spread_m` of their state."""
    state = np.asarray(origin_xy_m) + rng.uniform(-500.0, 500.0, size=(n_targets, 2))
    velocity = rng.normal(scale=12.0, size=(n_targets, 2))
    times_s = np.arange(1, n_steps + 1) * step_s
    drift = velocity[:, None, :] * times_s[None, :, None] + rng.normal(scale=0.5, size=(n_targets, n_steps, 2)).cumsum(axis=1)
    mean = state[:, None, :] + np.clip(drift, -spread_m, spread_m)
    return ForecastSet(
        prediction_time_ns=int(rng.integers(0, 2**62)),
        step_s=step_s,
        target_id=rng.integers(0, 2**32, size=n_targets, dtype=np.int64),
        target_class=rng.integers(0, len(ObjectClass), size=n_targets, dtype=np.int64),
        size_m=rng.uniform(0.3, 20.0, size=(n_targets, 3)),
        state_xy_m=state,
        velocity_mps=velocity,
        yaw_rad=rng.uniform(-np.pi, np.pi, size=n_targets),
        mean_xy_m=mean,
        # Log-uniform over the representable range.
        var_xy_m2=np.exp(rng.uniform(np.log(VARIANCE_MIN_M2), np.log(VARIANCE_MAX_M2), size=(n_targets, n_steps, 2))),
    )


def make_packet(forecasts: ForecastSet, **overrides: object) -> ForecastPacket:
    fields: dict[str, object] = {
        "sender_id": "iv_0",
        "sequence": 17,
        "gps_send_time_ns": 1_700_000_000_123_456_789,
        "sender_pose": SENDER_POSE,
        "forecasts": forecasts,
    }
    fields.update(overrides)
    return ForecastPacket(**fields)  # type: ignore[arg-type]
