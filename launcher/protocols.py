"""The paper's evaluation protocols, selectable on every scenario (`run --protocol 12|23`).

A protocol fixes how much past a scored agent must have and how far every vehicle forecasts:
"12" is 1 s of history and a 2 s horizon, "23" 2 s and 3 s (the paper's two settings on OPV2V,
V2V4Real and DeepAccident). The horizon becomes every vehicle's `prediction.horizon_s` (over
the fleet file's); the history becomes the evaluation's `min_history_s`: a ground-truth agent is
scored at an anchor time only if it exists at every forecast step back over the history, as a
dataset's prediction split keeps only agents with a full past. Forecast steps stay each
vehicle's `prediction.step_s`, which follows the dataset's own frame rate (launcher/fleet.py).
"""

from __future__ import annotations

import dataclasses

from vehicle_agent.config import AgentConfig


@dataclasses.dataclass(frozen=True)
class Protocol:
    name: str
    history_s: float
    horizon_s: float
    summary: str


PROTOCOLS: dict[str, Protocol] = {
    "12": Protocol("12", 1.0, 2.0, "1 s of history, 2 s horizon"),
    "23": Protocol("23", 2.0, 3.0, "2 s of history, 3 s horizon"),
}


def protocol_named(name: str) -> Protocol:
    """The protocol `name` ("12" or "23"); ValueError listing the known ones."""
    protocol = PROTOCOLS.get(str(name).strip())
    if protocol is None:
        known = ", ".join(f"{p.name} ({p.summary})" for p in PROTOCOLS.values())
        raise ValueError(f"unknown evaluation protocol {name!r}; known protocols: {known}")
    return protocol


def with_protocol(configs: list[AgentConfig], protocol: Protocol) -> list[AgentConfig]:
    """Every vehicle forecasting the protocol's horizon (the command line wins over the fleet file).
    ValueError, naming the vehicle, where its forecast step does not divide the horizon."""
    configured = []
    for config in configs:
        step_s = config.prediction.step_s
        steps = protocol.horizon_s / step_s
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(
                f"protocol {protocol.name} forecasts {protocol.horizon_s} s, which is no whole number of vehicle "
                f"{config.vehicle_id!r}'s forecast steps (prediction.step_s {step_s} s)"
            )
        configured.append(dataclasses.replace(config, prediction=dataclasses.replace(config.prediction, horizon_s=protocol.horizon_s)))
    return configured
