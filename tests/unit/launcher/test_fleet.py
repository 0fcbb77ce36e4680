"""Fleet files -> validated vehicles -> one AgentConfig per vehicle."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from launcher.fleet import FUSION_OFF, FleetSpec, FleetVehicle, FusionChoice, fleet_vehicles, resolve_agent_configs
from vehicle_agent.config import FUSION_METHODS, AgentConfig, ClockConfig, RunMode
from vehicle_agent.scenario.model import Scenario

IV_IDS = (10, 20, 30)


def _scenario(iv_ids: tuple[int, ...] = IV_IDS) -> Scenario:
    """Two frames, three IVs and one non-IV target, all at rest."""
    object_ids = np.array([10, 20, 30, 5], dtype=np.int64)
    t, n = 2, object_ids.size
    position = np.zeros((t, n, 3))
    position[:, :, 0] = np.arange(n) * 10.0
    return Scenario(
        name="test:tiny",
        timestamps_ns=np.array([0, 100_000_000], dtype=np.int64),
        object_ids=object_ids,
        object_class=np.zeros(n, dtype=np.int64),
        size_m=np.tile([4.5, 1.8, 1.5], (n, 1)),
        position_m=position,
        yaw_rad=np.zeros((t, n)),
        velocity_mps=np.zeros((t, n, 2)),
        valid=np.ones((t, n), dtype=bool),
        iv_ids=iv_ids,
    )


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return _scenario()


def _resolve(vehicles: list[FleetVehicle]) -> list[AgentConfig]:
    return resolve_agent_configs(
        vehicles,
        run_id="run-7",
        scenario_path=Path("/runs/run-7/scenario.npz"),
        router_endpoint="tcp/127.0.0.1:7447",
        mode="lockstep",
        seed=3,
    )


@pytest.mark.parametrize(
    "fleet", [None, {}, {"defaults": {}}, {"vehicle": []}], ids=["none", "empty", "defaults-only", "empty-vehicle-list"]
)
def test_no_vehicles_runs_every_iv(fleet: dict[str, Any] | None, scenario: Scenario) -> None:
    vehicles = fleet_vehicles(FleetSpec.parse(fleet), scenario)
    assert [(v.vehicle_id, v.object_id) for v in vehicles] == [("iv_0", 10), ("iv_1", 20), ("iv_2", 30)]
    assert all(v.settings == {} for v in vehicles)


def test_defaults_apply_and_vehicle_overrides_win(scenario: Scenario) -> None:
    fleet = {
        "defaults": {"perception": {"range_m": 60.0}, "prediction": {"horizon_s": 2.0}, "clock": {"offset_s": 0.01, "drift_ppm": 5.0}},
        "vehicle": [
            {"id": "north", "iv_index": 0, "prediction": {"horizon_s": 3.0}, "clock": {"drift_ppm": 20.0}},
            {"id": "south", "iv_index": 2},
        ],
    }
    north, south = fleet_vehicles(FleetSpec.parse(fleet), scenario)
    assert (north.vehicle_id, north.object_id) == ("north", 10)
    assert (south.vehicle_id, south.object_id) == ("south", 30)
    assert north.settings == {
        "perception": {"range_m": 60.0},
        "prediction": {"horizon_s": 3.0},
        "clock": {"offset_s": 0.01, "drift_ppm": 20.0},
    }
    assert south.settings == fleet["defaults"]
    # The merge must not write the override back into the shared defaults.
    assert fleet["defaults"]["clock"] == {"offset_s": 0.01, "drift_ppm": 5.0}
    configs = _resolve([north, south])
    assert configs[0].clock == ClockConfig(offset_s=0.01, drift_ppm=20.0)
    assert configs[0].prediction.horizon_s == 3.0 and configs[1].prediction.horizon_s == 2.0
    assert configs[0].perception.range_m == configs[1].perception.range_m == 60.0


def test_select_by_object_id(scenario: Scenario) -> None:
    vehicles = fleet_vehicles(FleetSpec.parse({"vehicle": [{"id": "a", "object_id": 30}, {"id": "b", "object_id": 10}]}), scenario)
    assert [(v.vehicle_id, v.object_id) for v in vehicles] == [("a", 30), ("b", 10)]
    assert all("object_id" not in v.settings for v in vehicles)


def test_vehicle_without_id_is_named_by_position(scenario: Scenario) -> None:
    vehicles = fleet_vehicles(FleetSpec.parse({"vehicle": [{"iv_index": 1}, {"id": "x", "iv_index": 0}]}), scenario)
    assert [v.vehicle_id for v in vehicles] == ["iv_0", "x"]
    assert vehicles[0].object_id == 20


@pytest.mark.parametrize(
    ("fleet", "match"),
    [
        ({"vehicle": [{"id": "a", "iv_index": 0, "object_id": 10}]}, "not both"),
        ({"vehicle": [{"id": "a", "object_id": 5}]}, "not an IV"),
        ({"vehicle": [{"id": "a", "object_id": 99}]}, "not an IV"),
        ({"vehicle": [{"id": "a", "iv_index": 3}]}, "iv_index"),
        ({"vehicle": [{"id": "a", "iv_index": -1}]}, "iv_index"),
        ({"vehicle": [{"id": "a"}]}, "iv_index"),
        ({"defaults": {"run_id": "mine"}}, "run_id"),
        ({"defaults": {"seed": 4}, "vehicle": [{"id": "a", "iv_index": 0}]}, "seed"),
        ({"vehicle": [{"id": "a", "iv_index": 0, "peers": ["b"]}]}, "peers"),
        ({"vehicle": [{"id": "a", "iv_index": 0, "vehicle_id": "b"}]}, "vehicle_id"),
        ({"vehicle": [{"id": "a", "iv_index": 0}, {"id": "a", "iv_index": 1}]}, "unique"),
        ({"vehicle": [{"id": "a", "iv_index": 0}, {"id": "b", "object_id": 10}]}, "same scenario object"),
        ({"vehicles": [{"id": "a", "iv_index": 0}]}, "unknown top-level"),
        ({"default": {}}, "unknown top-level"),
    ],
    ids=[
        "index-and-object",
        "object-not-iv",
        "object-unknown",
        "index-too-large",
        "index-negative",
        "no-selector",
        "reserved-in-defaults",
        "seed-reserved",
        "peers-reserved-in-vehicle",
        "vehicle-id-reserved",
        "duplicate-ids",
        "same-object",
        "typo-vehicles",
        "typo-defaults",
    ],
)
def test_invalid_fleets_rejected(fleet: dict[str, Any], match: str, scenario: Scenario) -> None:
    with pytest.raises(ValueError, match=match):
        fleet_vehicles(FleetSpec.parse(fleet), scenario)


def test_scenario_without_ivs_rejected() -> None:
    with pytest.raises(ValueError, match="no intelligent vehicles"):
        fleet_vehicles(None, _scenario(iv_ids=()))


@pytest.mark.parametrize(
    ("fleet", "match"),
    [
        ({"defaults": {"frame_rat_hz": 20.0}}, r"fleet file f.toml \[defaults\]: unknown key 'frame_rat_hz'; the keys of a vehicle: \["),
        (
            {"defaults": {"clock": {"offset": 0.1}}},
            r"fleet file f.toml \[defaults\]: unknown key 'clock.offset'; the keys of clock: \['drift_ppm'",
        ),
        (
            {"vehicle": [{"id": "a", "iv_index": 0}, {"id": "b", "iv_index": 1, "fusion": {"metod": "ivw"}}]},
            r"\[\[vehicle\]\] #2: unknown key 'fusion.metod'",
        ),
    ],
    ids=["typo-defaults", "typo-nested", "typo-vehicle-nested"],
)
def test_unknown_keys_name_the_file_the_table_and_the_key(fleet: dict[str, Any], match: str, scenario: Scenario) -> None:
    with pytest.raises(ValueError, match=match) as error:
        fleet_vehicles(FleetSpec.parse(fleet, "fleet file f.toml"), scenario)
    assert "run_id" not in str(error.value) and "peers" not in str(error.value)  # the launcher's keys are no settings


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        (
            {"perception": {"detector": "lidar"}},
            r"\[defaults\] \(vehicle 'iv_0'\)\.perception\.detector: 'lidar' is not one of",
        ),
        ({"perception": {"frame_rate_hz": 0.0}}, r"\[defaults\] \(vehicle 'iv_0'\)\.perception: perception\.frame_rate_hz"),
    ],
    ids=["bad-enum", "invalid-value"],
)
def test_bad_agent_settings_rejected_at_resolve(settings: dict[str, Any], match: str, scenario: Scenario) -> None:
    vehicles = fleet_vehicles(FleetSpec.parse({"defaults": settings}), scenario)
    with pytest.raises(ValueError, match=match):
        _resolve(vehicles)


def test_resolve_gives_each_vehicle_the_others_as_peers(scenario: Scenario) -> None:
    configs = _resolve(fleet_vehicles(None, scenario))
    assert [c.vehicle_id for c in configs] == ["iv_0", "iv_1", "iv_2"]
    assert [c.peers for c in configs] == [("iv_1", "iv_2"), ("iv_0", "iv_2"), ("iv_0", "iv_1")]
    assert [c.object_id for c in configs] == list(IV_IDS)
    for config in configs:
        assert config.run_id == "run-7" and config.seed == 3
        assert config.mode is RunMode.LOCKSTEP
        assert config.scenario_path == "/runs/run-7/scenario.npz"
        assert config.router_endpoint == "tcp/127.0.0.1:7447"


def test_single_vehicle_has_no_peers(scenario: Scenario) -> None:
    (config,) = _resolve(fleet_vehicles(FleetSpec.parse({"vehicle": [{"id": "solo", "object_id": 20}]}), scenario))
    assert config.peers == ()
    assert config.object_id == 20


def test_load_fleet_file(tmp_path: Path, scenario: Scenario) -> None:
    path = tmp_path / "fleet.toml"
    path.write_text(
        "[defaults]\n"
        "perception = { range_m = 40.0 }\n"
        "\n"
        "[[vehicle]]\n"
        'id = "iv_north"\n'
        "iv_index = 0\n"
        "clock = { offset_s = 0.05, drift_ppm = 20.0 }\n"
        "\n"
        "[[vehicle]]\n"
        'id = "iv_east"\n'
        "object_id = 30\n"
    )
    fleet = FleetSpec.load(path)
    assert fleet.source == f"fleet file {path}" and [v.vehicle_id for v in fleet.vehicles] == ["iv_north", "iv_east"]
    configs = _resolve(fleet_vehicles(fleet, scenario))
    assert [(c.vehicle_id, c.object_id) for c in configs] == [("iv_north", 10), ("iv_east", 30)]
    assert configs[0].clock == ClockConfig(offset_s=0.05, drift_ppm=20.0)
    assert configs[1].clock == ClockConfig()
    assert all(c.perception.range_m == 40.0 for c in configs)


def test_load_fleet_file_invalid_toml(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[[vehicle]\nid = \n")
    with pytest.raises(ValueError, match="not valid TOML"):
        FleetSpec.load(path)


def test_load_fleet_file_missing(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        FleetSpec.load(tmp_path / "missing.toml")


def test_every_vehicle_gets_its_own_key_and_a_certificate_of_it(scenario: Scenario) -> None:
    from vehicle_agent.codec.certificates import Authority, CertificateStore, certificate_from_hex
    from vehicle_agent.codec.signing import public_key_of

    configs = _resolve(fleet_vehicles(None, scenario))
    private = {c.vehicle_id: c.link.signing_key_hex for c in configs}
    assert all(private.values()) and len(set(private.values())) == len(configs)
    authority = Authority.from_seed(3)  # _resolve's seed
    for config in configs:
        assert config.link.authority_public_key_hex == authority.public_key_bytes.hex()
        assert config.link.certificate_hex is not None and config.link.signing_key_hex is not None
        certificate = certificate_from_hex(config.link.certificate_hex)
        assert certificate.vehicle_id == config.vehicle_id and certificate.serial == 0
        assert certificate.public_key == public_key_of(bytes.fromhex(config.link.signing_key_hex))
        assert CertificateStore(authority.public_key_bytes).add(config.vehicle_id, certificate.encode()) == (certificate.digest, None)
    # Derived keys are a function of (seed, vehicle id): the same fleet resolves to the same keys.
    assert [c.link.signing_key_hex for c in _resolve(fleet_vehicles(None, scenario))] == list(private.values())


def test_fleet_file_key_is_used_and_a_shared_key_is_refused(scenario: Scenario) -> None:
    key = "11" * 32
    fleet = {"vehicle": [{"id": "a", "iv_index": 0, "link": {"signing_key_hex": key}}, {"id": "b", "iv_index": 1}]}
    a, b = _resolve(fleet_vehicles(FleetSpec.parse(fleet), scenario))
    assert a.link.signing_key_hex == key and b.link.signing_key_hex != key
    with pytest.raises(ValueError, match="share a signing key"):
        _resolve(fleet_vehicles(FleetSpec.parse({"defaults": {"link": {"signing_key_hex": key}}}), scenario))
    with pytest.raises(ValueError, match="certificate_hex is set by the launcher"):
        fleet_vehicles(FleetSpec.parse({"vehicle": [{"id": "a", "iv_index": 0, "link": {"certificate_hex": "00"}}]}), scenario)
    with pytest.raises(ValueError, match="64 hex digits"):
        _resolve(fleet_vehicles(FleetSpec.parse({"vehicle": [{"id": "a", "iv_index": 0, "link": {"signing_key_hex": "abc"}}]}), scenario))


def test_with_channel_sets_every_vehicle_profile(scenario: Scenario) -> None:
    from launcher.fleet import with_channel

    fleet = {"vehicle": [{"id": "a", "iv_index": 0, "link": {"channel_profile": "none"}}, {"id": "b", "iv_index": 1}]}
    configs = _resolve(fleet_vehicles(FleetSpec.parse(fleet), scenario))
    overridden = with_channel(configs, "paper-delay")
    assert [c.link.channel_profile for c in overridden] == ["paper-delay", "paper-delay"]
    assert [c.link.channel_profile for c in configs] == ["none", "none"]  # the resolved configs are not modified
    assert [c.link.signing_key_hex for c in overridden] == [c.link.signing_key_hex for c in configs]


@pytest.mark.parametrize(("choice", "enabled", "method"), [("ivw", True, "ivw"), ("gp-exact", True, "gp-exact"), ("off", False, "none")])
def test_with_fusion_sets_every_vehicle_fuser(choice: str, enabled: bool, method: str, scenario: Scenario) -> None:
    from launcher.fleet import with_fusion

    fleet = {"vehicle": [{"id": "a", "iv_index": 0, "fusion": {"method": "none", "min_streak": 3}}, {"id": "b", "iv_index": 1}]}
    configs = with_fusion(_resolve(fleet_vehicles(FleetSpec.parse(fleet), scenario)), choice)
    assert [c.fusion.enabled for c in configs] == [enabled, enabled]
    if enabled:
        assert [c.fusion.method for c in configs] == [method, method]
    assert configs[0].fusion.min_streak == 3  # the vehicle's other fusion settings stay


def test_fusion_choices_are_the_fusers_and_off() -> None:
    assert [choice.value for choice in FusionChoice] == [*FUSION_METHODS, FUSION_OFF]


def test_a_bad_fleet_file_is_refused_before_any_scenario(tmp_path: Path) -> None:
    path = tmp_path / "fleet.toml"
    path.write_text("[defaults]\nperception = { rang_m = 40.0 }\n")
    with pytest.raises(ValueError, match=rf"fleet file {path} \[defaults\]: unknown key 'perception.rang_m'"):
        FleetSpec.load(path)  # no scenario is needed to find it


def test_a_bad_value_in_a_vehicle_table_names_that_table(scenario: Scenario) -> None:
    tables = {
        "defaults": {"perception": {"frame_rate_hz": 20.0}},
        "vehicle": [{"id": "a", "iv_index": 0}, {"id": "b", "iv_index": 1, "perception": {"frame_rate_hz": -1.0}}],
    }
    fleet = FleetSpec.parse(tables, "fleet file f.toml")
    with pytest.raises(
        ValueError,
        match=r"f.toml \[\[vehicle\]\] #2 \(vehicle 'b', with \[defaults\]\)\.perception: perception\.frame_rate_hz must be positive",
    ):
        _resolve(fleet_vehicles(fleet, scenario))


def test_fleet_file_clock_sync_tables_merge_key_by_key(tmp_path: Path, scenario: Scenario) -> None:
    from vehicle_agent.config import ClockSyncConfig, SyncModel

    path = tmp_path / "fleet.toml"
    path.write_text(
        "[defaults.clock]\n"
        "drift_ppm = 4.0\n"
        "[defaults.clock.sync]\n"
        'model = "ntp"\n'
        "bias_ms = 1.5\n"
        "\n"
        "[[vehicle]]\n"
        'id = "a"\n'
        "iv_index = 0\n"
        "[vehicle.clock.sync]\n"
        "error_std_ms = 50\n"
        "\n"
        "[[vehicle]]\n"
        'id = "b"\n'
        "iv_index = 1\n"
        "[vehicle.clock]\n"
        "offset_s = 0.2\n"
        'sync = { model = "custom", error_std_ms = 2.0 }\n'
        "\n"
        "[[vehicle]]\n"
        'id = "c"\n'
        "iv_index = 2\n"
    )
    a, b, c = _resolve(fleet_vehicles(FleetSpec.load(path), scenario))
    assert a.clock == ClockConfig(drift_ppm=4.0, sync=ClockSyncConfig(model=SyncModel.NTP, bias_ms=1.5, error_std_ms=50))
    assert b.clock == ClockConfig(offset_s=0.2, drift_ppm=4.0, sync=ClockSyncConfig(model=SyncModel.CUSTOM, bias_ms=1.5, error_std_ms=2.0))
    assert c.clock == ClockConfig(drift_ppm=4.0, sync=ClockSyncConfig(model=SyncModel.NTP, bias_ms=1.5))


def test_fleet_file_clock_sync_errors_name_the_place(tmp_path: Path, scenario: Scenario) -> None:
    with pytest.raises(ValueError, match=r"f.toml \[defaults\]: unknown key 'clock.sync.std_ms'"):
        FleetSpec.parse({"defaults": {"clock": {"sync": {"std_ms": 1}}}}, "fleet file f.toml")
    fleet = FleetSpec.parse({"vehicle": [{"id": "a", "iv_index": 0, "clock": {"sync": {"model": "custom"}}}]}, "fleet file f.toml")
    with pytest.raises(ValueError, match=r"\[\[vehicle\]\] #1 \(vehicle 'a'\)\.clock\.sync: clock\.sync\.error_std_ms is required"):
        _resolve(fleet_vehicles(fleet, scenario))


def _profile(tmp_path: Path, text: str) -> str:
    path = tmp_path / "profile.toml"
    path.write_text(text)
    return str(path)


def test_with_channel_applies_the_profile_clock_over_every_vehicle(tmp_path: Path, scenario: Scenario) -> None:
    from launcher.fleet import with_channel
    from vehicle_agent.config import ClockSyncConfig, SyncModel

    fleet = {
        "vehicle": [
            {
                "id": "a",
                "iv_index": 0,
                "clock": {"offset_s": 0.1, "drift_ppm": 3.0, "sync": {"model": "custom", "error_std_ms": 2.0, "bias_ms": 0.5}},
            },
            {"id": "b", "iv_index": 1, "clock": {"offset_known": False}},
        ]
    }
    configs = _resolve(fleet_vehicles(FleetSpec.parse(fleet), scenario))
    profile = _profile(
        tmp_path, '[model]\ndelay_scale = 2.0\n[clock]\ndrift_ppm = 20.0\n[clock.sync]\nmodel = "ntp"\ncorrelation_s = 100.0\n'
    )
    a, b = with_channel(configs, profile)
    assert a.link.channel_profile == b.link.channel_profile == str(Path(profile).resolve())
    # Merged over each vehicle's own clock, the sync keys one by one (a keeps its std and bias).
    assert a.clock == ClockConfig(
        offset_s=0.1, drift_ppm=20.0, sync=ClockSyncConfig(model=SyncModel.NTP, error_std_ms=2.0, bias_ms=0.5, correlation_s=100.0)
    )
    assert b.clock == ClockConfig(drift_ppm=20.0, offset_known=False, sync=ClockSyncConfig(model=SyncModel.NTP, correlation_s=100.0))
    assert configs[0].clock.drift_ppm == 3.0  # the resolved configs are not modified
    assert a.link.signing_key_hex == configs[0].link.signing_key_hex


def test_with_channel_without_clock_table_keeps_the_clocks(tmp_path: Path, scenario: Scenario) -> None:
    from launcher.fleet import with_channel

    fleet = {"vehicle": [{"id": "a", "iv_index": 0, "clock": {"offset_s": 0.1, "sync": {"model": "ptp"}}}]}
    configs = _resolve(fleet_vehicles(FleetSpec.parse(fleet), scenario))
    for profile in ("paper-delay", _profile(tmp_path, "[model]\nrange_m = 100.0\n")):
        assert [c.clock for c in with_channel(configs, profile)] == [c.clock for c in configs]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[clock.sync]\nerror_std_ms = -1.0\n", r"\[clock\]\.sync: clock\.sync\.error_std_ms must be a non-negative number"),
        ('[clock.sync]\nmodel = "sundial"\n', r"\[clock\]\.sync\.model: 'sundial' is not one of"),
        ('[clock.sync]\nmodel = "custom"\n', r"\[clock\]\.sync: clock\.sync\.error_std_ms is required .*vehicle 'b'"),
        ("[clock]\ndrift_ppm = -2e6\n", r"\[clock\]: clock\.drift_ppm must be a finite number above"),
    ],
    ids=["negative-std", "unknown-model", "custom-without-std", "drift"],
)
def test_with_channel_bad_clock_values_name_the_profile_and_key(tmp_path: Path, text: str, match: str, scenario: Scenario) -> None:
    from launcher.fleet import with_channel

    fleet = {"vehicle": [{"id": "a", "iv_index": 0, "clock": {"sync": {"error_std_ms": 1.0}}}, {"id": "b", "iv_index": 1}]}
    configs = _resolve(fleet_vehicles(FleetSpec.parse(fleet), scenario))
    profile = _profile(tmp_path, text)
    with pytest.raises(ValueError, match=match) as error:
        with_channel(configs, profile)
    assert f"channel profile {Path(profile).resolve()} [clock]" in str(error.value)


def test_with_channel_bad_clock_keys_are_refused_by_netem(tmp_path: Path, scenario: Scenario) -> None:
    from launcher.fleet import with_channel
    from netem.profile import ProfileError

    configs = _resolve(fleet_vehicles(None, scenario))
    profile = _profile(tmp_path, "[clock.sync]\nstd_ms = 1.0\n")
    with pytest.raises(ProfileError, match=r"profile.toml: \[clock.sync\]: unknown key 'std_ms'"):
        with_channel(configs, profile)


def test_phases_are_set_per_vehicle_and_drawn_from_the_seed(scenario: Scenario) -> None:
    from launcher.fleet import with_phases, with_resolved_phases

    fleet = {
        "defaults": {"cycle": {"latency_median_ms": 25.0}},
        "vehicle": [{"id": "a", "iv_index": 0, "cycle": {"phase_s": 0.03}}, {"id": "b", "iv_index": 1}, {"id": "c", "iv_index": 2}],
    }
    configs = _resolve(fleet_vehicles(FleetSpec.parse(fleet), scenario))
    resolved = with_resolved_phases(configs)
    phases = [c.cycle.phase_s for c in resolved]
    assert phases[0] == 0.03 and all(isinstance(p, float) and 0.0 <= p < 0.1 for p in phases) and phases[1] != phases[2]
    assert [c.cycle.phase_s for c in with_resolved_phases(configs)] == phases  # the same seed, the same phases
    assert all(c.cycle.latency_median_ms == 25.0 for c in resolved)
    aligned = with_phases(configs, "aligned")
    assert all(c.cycle.aligned and c.cycle.latency_ms == (0.0, 0.0) for c in aligned)
    redrawn = with_resolved_phases(with_phases(configs, "random"))
    assert redrawn[0].cycle.phase_s != 0.03 and redrawn[0].cycle.latency_median_ms == 25.0  # --phases random overrides a fixed phase
    with pytest.raises(ValueError, match="sometimes"):
        with_phases(configs, "sometimes")


def test_a_bad_cycle_table_names_the_vehicle(scenario: Scenario) -> None:
    fleet = {"vehicle": [{"id": "a", "iv_index": 0, "cycle": {"phase_s": 0.2}}]}
    with pytest.raises(ValueError, match="cycle.phase_s 0.2 is not below the cycle period"):
        _resolve(fleet_vehicles(FleetSpec.parse(fleet), scenario))


def test_a_vehicles_own_profile_file_sets_its_clock(tmp_path: Path, scenario: Scenario) -> None:
    profile = tmp_path / "ntp-link.toml"
    profile.write_text('[model]\ndrop = false\n[clock.sync]\nmodel = "ntp"\n')
    fleet = {"vehicle": [{"id": "a", "iv_index": 0, "link": {"channel_profile": str(profile)}}, {"id": "b", "iv_index": 1}]}
    configs = _resolve(fleet_vehicles(FleetSpec.parse(fleet), scenario))
    assert [c.clock.sync.model.value for c in configs] == ["ntp", "gnss"]
