"""Fleet files: which IVs run and with which per-vehicle settings, resolved into agent configs.

A fleet file is TOML:

    [defaults]                    # any AgentConfig field, for every vehicle
    perception = { range_m = 50.0, detector = "gt_occ" }

    [[vehicle]]
    id = "iv_north"
    iv_index = 0                  # the scenario's first IV (or: object_id = 17)
    prediction = { horizon_s = 3.0 }
    clock = { offset_s = 0.05, drift_ppm = 20.0, sync = { model = "ntp" } }
    cycle = { phase_s = 0.025, latency_median_ms = 30.0 }   # vehicle_agent/schedule.py
    link = { signing_key_hex = "<64 hex digits>" }   # this vehicle's Ed25519 private key
    join_s = 4.0                  # its lifetime in scenario time (launcher/lifetimes.py); default:
    leave_s = 8.0                 # while its scenario object exists

Under the file's settings lie the scenario's: a dataset recorded at another frame rate than the
agents' default 10 Hz gets its own rate for perception, prediction steps and broadcasts
(`scenario_rate_settings`), unless the file sets them; on a scenario whose reference boxes are
noisy themselves (Lyft L5's perception tracks) the trackers assume that noise too
(`reference_noise_settings`).

Command-line overrides (--fusion, --netem, --phases, --detector, --protocol) apply to the resolved
configs (`with_fusion`, `with_channel`, `with_phases`, `with_detector`, launcher/protocols.py),
after the file's own settings are checked; then every "random" phase is drawn
(`with_resolved_phases`), so each agent config states its phase.

Every vehicle signs its packets with its own Ed25519 key: the one its [[vehicle]] table (or
[defaults], for a one-vehicle fleet) names in `link.signing_key_hex`, otherwise one derived from
the run seed and the vehicle id. The launcher, the run's authority, certifies each vehicle's key
(launcher/certificates.py); peers fetch each other's certificates at run time. A top-level
table revokes certificates:

    [revocation]
    vehicles = ["iv_3"]                      # every certificate of these vehicles
    certificates = ["<16 hex digits>"]       # single certificates, by digest

Without a fleet file (or without [[vehicle]] tables) every IV of the scenario runs as
`iv_<k>` with the defaults.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import tomllib
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from launcher.certificates import FleetCertificates, Revocation, with_fleet_certificates
from launcher.lifetimes import Lifetime, resolve_lifetime
from netem.channel import profile_clock_overrides
from vehicle_agent.codec.certificates import Authority
from vehicle_agent.config import (
    DEFAULT_MEASUREMENT_STD_M,
    PHASE_ALIGNED,
    PHASE_RANDOM,
    AgentConfig,
    ClockConfig,
    CycleConfig,
    DetectorKind,
    FusionMethod,
    PerceptionConfig,
    TrackerConfig,
    from_mapping,
    moved_key_message,
    read_structured_file,
)
from vehicle_agent.scenario.model import Scenario
from vehicle_agent.schedule import resolved_phase

# Fields the launcher owns; a fleet file setting them would break the run's wiring.
RESERVED_FIELDS = frozenset({"run_id", "vehicle_id", "object_id", "scenario_path", "router_endpoint", "peers", "mode", "seed", "join_s"})


@dataclasses.dataclass(frozen=True)
class VehicleEntry:
    """One [[vehicle]] table of a fleet file, its keys checked: the vehicle's id, the IV it drives
    (by object id or by index among the scenario's IVs) and its own settings."""

    where: str  # "<source> [[vehicle]] #n", for error messages
    vehicle_id: str
    object_id: int | None
    iv_index: int | None
    settings: Mapping[str, Any]
    join_s: float | None = None  # None: when its scenario object appears
    leave_s: float | None = None  # None: when its scenario object disappears (or the scenario ends)


@dataclasses.dataclass(frozen=True)
class FleetSpec:
    """A fleet file parsed once (`FleetSpec.load`), every key checked: the [defaults] settings and
    the [[vehicle]] tables (none: every IV of the scenario as iv_<k> with the defaults). What needs
    the scenario (the IVs the tables name) is resolved by `fleet_vehicles`; the settings become typed
    AgentConfigs in `resolve_agent_configs`, where command-line overrides then apply (`with_fusion`,
    `with_channel`)."""

    source: str  # what errors call it: "fleet file <path>"
    defaults: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    vehicles: tuple[VehicleEntry, ...] = ()
    revocation: Revocation = dataclasses.field(default_factory=Revocation)  # the file's [revocation] table

    @classmethod
    def load(cls, path: Path) -> FleetSpec:
        return cls.parse(read_structured_file(path, "fleet file", tomllib.loads, tomllib.TOMLDecodeError, "TOML"), f"fleet file {path}")

    @classmethod
    def parse(cls, data: Mapping[str, Any] | None, source: str = "fleet file") -> FleetSpec:
        """The fleet in `data` (a parsed TOML document); ValueError naming the source, the table and the key."""
        data = data or {}
        unknown = set(data) - {"defaults", "vehicle", "revocation"}
        if unknown:
            raise ValueError(f"{source}: unknown top-level keys {sorted(unknown)}; expected [defaults], [[vehicle]] and [revocation]")
        revocation = Revocation.parse(data["revocation"], source) if "revocation" in data else Revocation()
        defaults = dict(data.get("defaults", {}))
        for key in sorted(LIFETIME_KEYS & set(defaults)):
            raise ValueError(f"{source} [defaults]: {key} is a vehicle's own; give it in its [[vehicle]] table")
        _check_reserved(defaults, f"{source} [defaults]")
        _check_keys(defaults, AgentConfig, f"{source} [defaults]", RESERVED_FIELDS)
        entries = []
        for n, table in enumerate(data.get("vehicle") or []):
            where = f"{source} [[vehicle]] #{n + 1}"
            settings = dict(table)
            vehicle_id = str(settings.pop("id", f"iv_{n}"))
            if "object_id" in settings and "iv_index" in settings:
                raise ValueError(f"{where}: give either object_id or iv_index, not both")
            object_id = int(settings.pop("object_id")) if "object_id" in settings else None
            iv_index = int(settings.pop("iv_index")) if "iv_index" in settings else None
            if object_id is None and iv_index is None:
                raise ValueError(f"{where}: name the IV it drives with iv_index (or object_id)")
            join_s, leave_s = (_seconds(settings.pop(key, None), key, where) for key in ("join_s", "leave_s"))
            _check_reserved(settings, where)
            _check_keys(settings, AgentConfig, where, RESERVED_FIELDS)
            entries.append(VehicleEntry(where, vehicle_id, object_id, iv_index, settings, join_s, leave_s))
        ids = [entry.vehicle_id for entry in entries]
        if len(set(ids)) != len(ids):
            raise ValueError(f"{source}: vehicle ids must be unique, got {ids}")
        return cls(source, defaults, tuple(entries), revocation)


@dataclasses.dataclass(frozen=True)
class FleetVehicle:
    vehicle_id: str
    object_id: int
    settings: dict[str, Any]  # the vehicle's table over [defaults]
    source: str = "fleet file"  # where its settings were read, for error messages: "<file> [[vehicle]] #2 (with [defaults])"
    lifetime: Lifetime = dataclasses.field(default_factory=Lifetime)  # when it joins and leaves the run (launcher/lifetimes.py)


def fleet_vehicles(fleet: FleetSpec | None, scenario: Scenario) -> list[FleetVehicle]:
    """The vehicles of a fleet on `scenario` (no fleet, or one without [[vehicle]] tables: every
    IV of the scenario), each vehicle's table merged over the defaults."""
    fleet = fleet or FleetSpec("fleet")
    if not scenario.iv_ids:
        raise ValueError(f"scenario {scenario.name!r} has no intelligent vehicles to run")
    entries = fleet.vehicles or tuple(
        VehicleEntry(f"{fleet.source} [defaults]", f"iv_{k}", None, k, {}) for k in range(len(scenario.iv_ids))
    )
    vehicles: list[FleetVehicle] = []
    base = scenario_rate_settings(scenario)
    for entry in entries:
        object_id = _object_id(entry, scenario)
        with_defaults = ", with [defaults]" if fleet.defaults and fleet.vehicles else ""
        origin = f"{entry.where} (vehicle {entry.vehicle_id!r}{with_defaults})"
        lifetime = resolve_lifetime(scenario, object_id, entry.join_s, entry.leave_s, entry.where)
        settings = _merge(base, _merge(dict(fleet.defaults), dict(entry.settings)))
        settings = _merge(reference_noise_settings(scenario, settings), settings)
        vehicles.append(FleetVehicle(entry.vehicle_id, object_id, settings, origin, lifetime))
    objects = [v.object_id for v in vehicles]
    if len(set(objects)) != len(objects):
        raise ValueError(f"{fleet.source}: two vehicles drive the same scenario object: {objects}")
    return vehicles


# The agents' own rates when nothing else says (vehicle_agent/config.py), and how far a dataset's
# frame rate may be from them before the scenario's rate replaces them (a recording's timestamps
# jitter around its nominal rate).
AGENT_DEFAULT_RATE_HZ = PerceptionConfig().frame_rate_hz
RATE_TOLERANCE = 0.01


def scenario_rate_settings(scenario: Scenario) -> dict[str, Any]:
    """The settings that make every vehicle perceive, forecast (one step per frame) and broadcast at
    the scenario's own frame rate, or none when that is the agents' default rate."""
    rate_hz = round(1.0 / scenario.dt_s, 3)
    if abs(rate_hz - AGENT_DEFAULT_RATE_HZ) <= RATE_TOLERANCE * AGENT_DEFAULT_RATE_HZ:
        return {}
    return {
        "perception": {"frame_rate_hz": rate_hz},
        "prediction": {"rate_hz": rate_hz, "step_s": round(1.0 / rate_hz, 6)},
        "link": {"broadcast_rate_hz": rate_hz},
    }


def reference_noise_settings(scenario: Scenario, settings: Mapping[str, Any]) -> dict[str, Any]:
    """The tracker's measurement noise on a scenario whose reference boxes are themselves noisy
    (`Scenario.reference_noise_m`, e.g. Lyft L5's perception tracks): the noise the tracker assumes
    for its kind, combined with the reference's, unless `settings` (a vehicle's) set it."""
    tracker = settings.get("tracker") or {}
    if scenario.reference_noise_m <= 0.0 or not isinstance(tracker, Mapping) or "measurement_std_m" in tracker:
        return {}
    own_std_m = DEFAULT_MEASUREMENT_STD_M.get(str(tracker.get("kind", TrackerConfig().kind.value)))
    if own_std_m is None:  # an unknown kind: the config's own check names it
        return {}
    return {"tracker": {"measurement_std_m": round(math.hypot(own_std_m, scenario.reference_noise_m), 4)}}


FUSION_OFF = "off"


class FusionChoice(enum.StrEnum):
    """--fusion: every vehicle's fuser (config.FusionMethod), or off: no collaboration layer."""

    GP = FusionMethod.GP.value
    GP_EXACT = FusionMethod.GP_EXACT.value
    IVW = FusionMethod.IVW.value
    NONE = FusionMethod.NONE.value
    OFF = FUSION_OFF


def with_fusion(configs: list[AgentConfig], choice: str) -> list[AgentConfig]:
    """Every vehicle fusing with the fuser `choice`, or not fusing for "off" (the --fusion option):
    the command line wins over the fleet file's fusion settings."""
    if choice == FUSION_OFF:
        return [dataclasses.replace(c, fusion=dataclasses.replace(c.fusion, enabled=False)) for c in configs]
    method = FusionMethod(choice)
    return [dataclasses.replace(c, fusion=dataclasses.replace(c.fusion, enabled=True, method=method)) for c in configs]


def with_detector(configs: list[AgentConfig], detector: str) -> list[AgentConfig]:
    """Every vehicle perceiving with `detector` (the --detector option: the command line wins over
    the fleet file); each config is checked again (e.g. replay needs its file)."""
    kind = DetectorKind(detector)
    configured = []
    for config in configs:
        try:
            perception = dataclasses.replace(config.perception, detector=kind)
            configured.append(dataclasses.replace(config, perception=perception))
        except ValueError as error:
            raise ValueError(f"--detector {kind.value}: vehicle {config.vehicle_id!r}: {error}") from None
    return configured


def check_detectors(configs: list[AgentConfig], scenario: Scenario) -> None:
    """ValueError, naming the vehicle, for a detector that `scenario` cannot serve (the dataset
    detector on a scenario without recorded views, or for an IV the dataset has no view of)."""
    from vehicle_agent.perception.dataset_views import DatasetViewDetector

    for config in configs:
        if config.perception.detector is DetectorKind.DATASET:
            try:
                DatasetViewDetector(scenario, config.object_id, config.perception.range_m)
            except ValueError as error:
                raise ValueError(f"vehicle {config.vehicle_id!r}: {error}") from None


def with_channel(configs: list[AgentConfig], profile: str) -> list[AgentConfig]:
    """Every vehicle receiving through channel `profile` (the --netem option): the command line wins
    over the fleet file's link.channel_profile. A profile file's [clock] table overrides every
    vehicle's clock (`with_profile_clock`)."""
    clock_overrides = profile_clock_overrides(profile)  # None for a built-in profile or no [clock]
    if Path(profile).is_file():
        profile = str(Path(profile).resolve())  # agents may run from another directory
    configured = []
    for config in configs:
        config = dataclasses.replace(config, link=dataclasses.replace(config.link, channel_profile=profile))
        configured.append(with_profile_clock(config, clock_overrides))
    return configured


def with_profile_clock(config: AgentConfig, clock_overrides: dict[str, Any] | None) -> AgentConfig:
    """`config` with its channel profile's [clock] table (`netem.profile_clock_overrides`) merged
    over its own clock settings ([clock.sync] key by key) and checked as a ClockConfig; a bad
    value raises ValueError naming the profile file and the key."""
    if not clock_overrides:
        return config
    clock = config.clock
    own = {field.name: getattr(clock, field.name) for field in dataclasses.fields(clock)}
    own["sync"] = dataclasses.asdict(clock.sync)
    profile = config.link.channel_profile
    try:
        merged = from_mapping(ClockConfig, _merge(own, clock_overrides), f"channel profile {profile} [clock]")
    except ValueError as error:
        raise ValueError(f"{error} (the profile's [clock] merged over the clock settings of vehicle {config.vehicle_id!r})") from None
    return dataclasses.replace(config, clock=merged)


def resolve_agent_configs(
    vehicles: list[FleetVehicle],
    *,
    run_id: str,
    scenario_path: Path,
    router_endpoint: str,
    mode: str,
    seed: int,
    certificates: FleetCertificates | None = None,
) -> list[AgentConfig]:
    """certificates: the authority and window the vehicles' certificates get (None: the seed's
    authority, valid at any time: for tools and tests)."""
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
            "join_s": vehicle.lifetime.join_s,
        }
        config = from_mapping(AgentConfig, data, vehicle.source)
        # a profile file the fleet gives this vehicle sets its clock as --netem would
        configs.append(with_profile_clock(config, profile_clock_overrides(config.link.channel_profile)))
    if certificates is None:
        certificates = FleetCertificates(Authority.from_seed(seed), -(2**63), 2**63 - 1)
    return with_fleet_certificates(configs, seed, certificates)


def _object_id(entry: VehicleEntry, scenario: Scenario) -> int:
    """The scenario object the entry drives, checked against the scenario's IVs."""
    if entry.object_id is not None:
        if entry.object_id not in scenario.iv_ids:
            raise ValueError(f"{entry.where}: object_id {entry.object_id} is not an IV of {scenario.name!r} (IVs: {list(scenario.iv_ids)})")
        return entry.object_id
    index = -1 if entry.iv_index is None else entry.iv_index
    if not 0 <= index < len(scenario.iv_ids):
        raise ValueError(f"{entry.where}: iv_index must be in 0..{len(scenario.iv_ids) - 1} for {scenario.name!r}")
    return int(scenario.iv_ids[index])


LIFETIME_KEYS = frozenset({"join_s", "leave_s"})


def _seconds(value: Any, key: str, where: str) -> float | None:
    """A [[vehicle]] table's join_s / leave_s: a number of seconds (None when not given)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{where}: {key} must be a number of seconds in scenario time, got {value!r}")
    return float(value)


def _check_reserved(settings: dict[str, Any], where: str) -> None:
    reserved = RESERVED_FIELDS & set(settings)
    if reserved:
        raise ValueError(f"{where}: {sorted(reserved)} are set by the launcher, not the fleet file")
    link = settings.get("link")
    launcher_set = sorted({"certificate_hex", "authority_public_key_hex"} & set(link)) if isinstance(link, dict) else []
    if launcher_set:
        raise ValueError(
            f"{where}: link.{launcher_set[0]} is set by the launcher, the run's authority (revoke certificates in [revocation])"
        )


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


class PhaseChoice(enum.StrEnum):
    """--phases: every vehicle's cycle phase (vehicle_agent.config.CycleConfig.phase_s)."""

    RANDOM = PHASE_RANDOM
    ALIGNED = PHASE_ALIGNED


def with_phases(configs: list[AgentConfig], choice: str) -> list[AgentConfig]:
    """Every vehicle at phase `choice` (the --phases option): "random" draws each vehicle's phase
    from the seed, keeping its latency settings; "aligned" is the synchronous world (no latency)."""
    choice = PhaseChoice(choice).value
    if choice == PHASE_ALIGNED:
        return [dataclasses.replace(config, cycle=CycleConfig(phase_s=PHASE_ALIGNED)) for config in configs]
    return [dataclasses.replace(config, cycle=dataclasses.replace(config.cycle, phase_s=PHASE_RANDOM)) for config in configs]


def with_resolved_phases(configs: list[AgentConfig]) -> list[AgentConfig]:
    """Each vehicle's "random" phase replaced by the number drawn for it (vehicle_agent.schedule),
    so its config file states the phase it runs at."""
    resolved = []
    for config in configs:
        phase = resolved_phase(config.cycle, config.seed, config.vehicle_id, config.cycle_rate_hz)
        resolved.append(dataclasses.replace(config, cycle=dataclasses.replace(config.cycle, phase_s=phase)))
    return resolved
