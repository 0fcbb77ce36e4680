"""Fleet files: which IVs run and with which per-vehicle settings, resolved into agent configs.

A fleet file is TOML:

    [defaults]                    # any AgentConfig field, for every vehicle
    perception = { range_m = 50.0, detector = "gt_occ" }

    [[vehicle]]
    id = "iv_north"
    iv_index = 0                  # the scenario's first IV (or: object_id = 17)
    prediction_horizon_s = 3.0
    clock = { offset_s = 0.05, drift_ppm = 20.0 }
    link = { signing_key_hex = "<64 hex digits>" }   # this vehicle's Ed25519 private key

Every vehicle signs its packets with its own Ed25519 key: the one its [[vehicle]] table (or
[defaults], for a one-vehicle fleet) names in `link.signing_key_hex`, otherwise one derived from
the run seed and the vehicle id. Each vehicle is given the public keys of all its peers.

Without a fleet file (or without [[vehicle]] tables) every IV of the scenario runs as
`iv_<k>` with the defaults.
"""

from __future__ import annotations

import dataclasses
import enum
import tomllib
import typing
from pathlib import Path
from typing import Any

from vehicle_agent.codec.signing import derive_private_key, key_from_hex, key_to_hex, public_key_of
from vehicle_agent.config import AgentConfig, FusionMethod, from_mapping, moved_key_message, read_structured_file
from vehicle_agent.scenario.model import Scenario

# Fields the launcher owns; a fleet file setting them would break the run's wiring.
RESERVED_FIELDS = frozenset({"run_id", "vehicle_id", "object_id", "scenario_path", "router_endpoint", "peers", "mode", "seed"})


@dataclasses.dataclass(frozen=True)
class FleetVehicle:
    vehicle_id: str
    object_id: int
    settings: dict[str, Any]
    source: str = "fleet file"  # where its settings were read, for error messages: "<file> [[vehicle]] #2 (with [defaults])"


def load_fleet_file(path: Path) -> dict[str, Any]:
    return read_structured_file(path, "fleet file", tomllib.loads, tomllib.TOMLDecodeError, "TOML")


def fleet_vehicles(fleet: dict[str, Any] | None, scenario: Scenario, source: str = "fleet file") -> list[FleetVehicle]:
    """The vehicles of a parsed fleet file (or all of the scenario's IVs), validated. source: what
    the errors call the file ("fleet file <path>"); an error names it, the table and the key."""
    fleet = fleet or {}
    unknown = set(fleet) - {"defaults", "vehicle"}
    if unknown:
        raise ValueError(f"{source}: unknown top-level keys {sorted(unknown)}; expected [defaults] and [[vehicle]]")
    defaults = dict(fleet.get("defaults", {}))
    _check_reserved(defaults, f"{source} [defaults]")
    _check_keys(defaults, AgentConfig, f"{source} [defaults]", RESERVED_FIELDS)
    entries = fleet.get("vehicle") or [{"id": f"iv_{k}", "iv_index": k} for k in range(len(scenario.iv_ids))]
    if not scenario.iv_ids:
        raise ValueError(f"scenario {scenario.name!r} has no intelligent vehicles to run")
    vehicles: list[FleetVehicle] = []
    for n, entry in enumerate(entries):
        where = f"{source} [[vehicle]] #{n + 1}"
        entry = dict(entry)
        vehicle_id = str(entry.pop("id", f"iv_{n}"))
        object_id = _object_id(entry, scenario, where)
        _check_reserved(entry, where)
        _check_keys(entry, AgentConfig, where, RESERVED_FIELDS)
        settings = _merge(defaults, entry)
        origin = f"{where} (id {vehicle_id!r}{', with [defaults]' if defaults else ''})"
        vehicles.append(FleetVehicle(vehicle_id, object_id, settings, origin))
    ids = [v.vehicle_id for v in vehicles]
    if len(set(ids)) != len(ids):
        raise ValueError(f"{source}: vehicle ids must be unique, got {ids}")
    objects = [v.object_id for v in vehicles]
    if len(set(objects)) != len(objects):
        raise ValueError(f"{source}: two vehicles drive the same scenario object: {objects}")
    return vehicles


FUSION_OFF = "off"


class FusionChoice(enum.StrEnum):
    """--fusion: every vehicle's fuser (config.FusionMethod), or off: no collaboration layer."""

    GP = FusionMethod.GP.value
    GP_EXACT = FusionMethod.GP_EXACT.value
    IVW = FusionMethod.IVW.value
    NONE = FusionMethod.NONE.value
    OFF = FUSION_OFF


def with_fusion(fleet: dict[str, Any] | None, method: str) -> dict[str, Any]:
    """The fleet with every vehicle fusing with `method`, or not fusing for "off" (the --fusion option).

    The command line wins over per-vehicle fusion settings of the fleet file.
    """
    fleet = dict(fleet or {})
    setting = {"enabled": False} if method == FUSION_OFF else {"enabled": True, "method": method}
    defaults = dict(fleet.get("defaults", {}))
    defaults["fusion"] = {**defaults.get("fusion", {}), **setting}
    fleet["defaults"] = defaults
    if fleet.get("vehicle"):
        fleet["vehicle"] = [
            {**entry, "fusion": {**entry["fusion"], **setting}} if isinstance(entry.get("fusion"), dict) else dict(entry)
            for entry in fleet["vehicle"]
        ]
    return fleet


def with_channel(fleet: dict[str, Any] | None, profile: str) -> dict[str, Any]:
    """The fleet with every vehicle receiving through channel `profile` (the --netem option)."""
    fleet = dict(fleet or {})
    if Path(profile).is_file():
        profile = str(Path(profile).resolve())  # agents may run from another directory
    fleet["defaults"] = {**fleet.get("defaults", {}), "channel_profile": profile}
    vehicles = [dict(entry) for entry in fleet.get("vehicle", [])]
    for entry in vehicles:
        entry.pop("channel_profile", None)  # the command line wins over per-vehicle profiles
    if vehicles:
        fleet["vehicle"] = vehicles
    return fleet


def resolve_agent_configs(
    vehicles: list[FleetVehicle],
    *,
    run_id: str,
    scenario_path: Path,
    router_endpoint: str,
    mode: str,
    seed: int,
) -> list[AgentConfig]:
    ids = tuple(v.vehicle_id for v in vehicles)
    configs = []
    for vehicle in vehicles:
        data = {
            **vehicle.settings,
            "run_id": run_id,
            "vehicle_id": vehicle.vehicle_id,
            "object_id": vehicle.object_id,
            "scenario_path": str(scenario_path),
            "router_endpoint": router_endpoint,
            "peers": [peer for peer in ids if peer != vehicle.vehicle_id],
            "mode": mode,
            "seed": seed,
        }
        configs.append(from_mapping(AgentConfig, data, vehicle.source))
    return _with_fleet_keys(configs, seed)


def _with_fleet_keys(configs: list[AgentConfig], seed: int) -> list[AgentConfig]:
    """Give every vehicle a signing key (its own or a derived one) and all its peers' public keys."""
    private = {c.vehicle_id: c.link.signing_key_hex or key_to_hex(derive_private_key(seed, c.vehicle_id)) for c in configs}
    if len(set(private.values())) != len(private):
        raise ValueError("fleet file: two vehicles share a signing key (link.signing_key_hex); every vehicle needs its own")
    public = {vehicle: key_to_hex(public_key_of(key_from_hex(key))) for vehicle, key in private.items()}
    keyed = []
    for config in configs:
        peers_public = {peer: public[peer] for peer in config.peers}
        link = dataclasses.replace(config.link, signing_key_hex=private[config.vehicle_id], peer_public_keys=peers_public)
        keyed.append(dataclasses.replace(config, link=link))
    return keyed


def _object_id(entry: dict[str, Any], scenario: Scenario, where: str) -> int:
    if "object_id" in entry and "iv_index" in entry:
        raise ValueError(f"{where}: give either object_id or iv_index, not both")
    if "object_id" in entry:
        object_id = int(entry.pop("object_id"))
        if object_id not in scenario.iv_ids:
            raise ValueError(f"{where}: object_id {object_id} is not an IV of {scenario.name!r} (IVs: {list(scenario.iv_ids)})")
        return object_id
    index = int(entry.pop("iv_index", -1))
    if not 0 <= index < len(scenario.iv_ids):
        raise ValueError(f"{where}: iv_index must be in 0..{len(scenario.iv_ids) - 1} for {scenario.name!r}")
    return int(scenario.iv_ids[index])


def _check_reserved(settings: dict[str, Any], where: str) -> None:
    reserved = RESERVED_FIELDS & set(settings)
    if reserved:
        raise ValueError(f"{where}: {sorted(reserved)} are set by the launcher, not the fleet file")
    link = settings.get("link")
    if isinstance(link, dict) and "peer_public_keys" in link:
        raise ValueError(f"{where}: link.peer_public_keys is set by the launcher from the vehicles' signing keys")


def _check_keys(settings: dict[str, Any], cls: Any, where: str, reserved: frozenset[str] = frozenset(), prefix: str = "") -> None:
    """Every key of a settings table (and of its nested tables) names a field of `cls` a fleet file may set."""
    fields = {field.name for field in dataclasses.fields(cls)} - reserved
    hints = typing.get_type_hints(cls)
    for key, value in settings.items():
        moved = moved_key_message([key]) if not prefix and cls is AgentConfig else None
        if moved:
            raise ValueError(f"{where}: {moved}")
        if key not in fields:
            raise ValueError(f"{where}: unknown key {prefix + key!r}; the keys of {prefix.rstrip('.') or 'a vehicle'}: {sorted(fields)}")
        if dataclasses.is_dataclass(hints[key]) and isinstance(value, dict):
            _check_keys(value, hints[key], where, prefix=f"{prefix}{key}.")


def _merge(defaults: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """`overrides` over `defaults`, table by table at every depth (neither is modified)."""
    merged = dict(defaults)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged
