"""Scenario specs the launcher understands, e.g. `builtin:urban` or `file:path/to/scene.npz`."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from vehicle_agent.scenario.model import Scenario


@dataclasses.dataclass(frozen=True)
class ScenarioSource:
    scheme: str
    summary: str
    load: Callable[[str, int], Scenario]  # (argument after the scheme, run seed) -> scenario


def _builtin(name: str, seed: int) -> Scenario:
    from vehicle_agent.scenario.procedural import generate_urban

    if name != "urban":
        raise ValueError(f"unknown built-in scenario {name!r}; available: builtin:urban")
    return generate_urban(seed)


def _file(path: str, seed: int) -> Scenario:
    return Scenario.load(Path(path))


SOURCES: dict[str, ScenarioSource] = {
    "builtin": ScenarioSource("builtin", "builtin:urban - seeded procedural signalised intersection (the default)", _builtin),
    "file": ScenarioSource("file", "file:<scene.npz> - a unified scenario written by a converter", _file),
}

DEFAULT_SCENARIO = "builtin:urban"


def resolve_scenario(spec: str, seed: int) -> Scenario:
    """Load the scenario named by `spec` ("scheme:argument"; a bare .npz path means file:)."""
    scheme, sep, argument = spec.partition(":")
    if not sep and spec.endswith(".npz"):
        scheme, argument = "file", spec
    source = SOURCES.get(scheme)
    if source is None or not argument:
        known = ", ".join(f"{name}:..." for name in SOURCES)
        raise ValueError(f"cannot resolve scenario {spec!r}; use one of {known}")
    return source.load(argument, seed)
