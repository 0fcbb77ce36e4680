"""The launcher as the run's authority: certificates for the fleet, revocation lists from the
fleet file and --revoke, and a new key and certificate for a restarted vehicle."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from launcher.certificates import FleetCertificates, Revocation, reissued_for_incarnation
from launcher.fleet import FleetSpec, fleet_vehicles, resolve_agent_configs
from tests.unit.launcher.test_fleet import _scenario
from vehicle_agent.codec.certificates import Authority, CertificateStore, certificate_from_hex, digest_to_hex
from vehicle_agent.codec.signing import public_key_of
from vehicle_agent.config import AgentConfig

AUTHORITY = Authority(bytes(range(32)))
DIGEST = "00112233445566ff"


def _configs(fleet: FleetSpec | None = None, revoke: tuple[str, ...] = ()) -> list[AgentConfig]:
    scenario = _scenario()
    revocation = (fleet.revocation if fleet else Revocation()).with_vehicles(revoke)
    return resolve_agent_configs(
        fleet_vehicles(fleet, scenario),
        run_id="run-1",
        scenario_path=Path("/runs/scenario.npz"),
        router_endpoint="tcp/127.0.0.1:7447",
        mode="realtime",
        seed=4,
        certificates=FleetCertificates.for_scenario(scenario, AUTHORITY, revocation),
    )


def test_certificates_are_the_authority_s_and_span_the_scenario() -> None:
    scenario = _scenario()
    for config in _configs():
        assert config.link.certificate_hex is not None and config.link.authority_public_key_hex == AUTHORITY.public_key_bytes.hex()
        certificate = certificate_from_hex(config.link.certificate_hex)
        assert certificate.valid_at(int(scenario.timestamps_ns[0])) and certificate.valid_at(int(scenario.timestamps_ns[-1]))
        assert CertificateStore(AUTHORITY.public_key_bytes).add(config.vehicle_id, certificate.encode())[1] is None
        assert config.link.revoked_vehicles == [] and config.link.revoked_certificates == []


def test_revocation_from_the_fleet_file_and_the_command_line_reaches_every_vehicle() -> None:
    fleet = FleetSpec.parse({"revocation": {"vehicles": ["iv_1"], "certificates": [DIGEST.upper()]}})
    for config in _configs(fleet, revoke=("iv_2",)):
        assert config.link.revoked_vehicles == ["iv_1", "iv_2"] and config.link.revoked_certificates == [DIGEST]


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"vehicles": "iv_1"}, "list of vehicle ids"),
        ({"certificates": ["xyz"]}, "16 hex digits"),
        ({"digests": []}, "unknown keys"),
        ("iv_1", "must be a table"),
    ],
)
def test_a_bad_revocation_table_is_refused_with_its_place(table: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        FleetSpec.parse({"revocation": table}, "fleet file f.toml")


def test_revoking_a_vehicle_that_is_not_in_the_fleet_is_an_error() -> None:
    with pytest.raises(ValueError, match=r"revoked vehicles \['iv_7'\] are not in the fleet"):
        _configs(revoke=("iv_7",))


def test_a_restarted_vehicle_gets_a_new_key_and_a_certificate_of_its_incarnation() -> None:
    config = _configs()[1]
    reborn = reissued_for_incarnation(dataclasses.replace(config, incarnation=1), AUTHORITY)
    assert reborn.link.signing_key_hex is not None and reborn.link.certificate_hex is not None
    first, second = certificate_from_hex(config.link.certificate_hex or ""), certificate_from_hex(reborn.link.certificate_hex)
    assert reborn.link.signing_key_hex != config.link.signing_key_hex and second.serial == 1
    assert second.public_key == public_key_of(bytes.fromhex(reborn.link.signing_key_hex)) != first.public_key
    assert (second.valid_from_ns, second.valid_until_ns) == (first.valid_from_ns, first.valid_until_ns)
    assert digest_to_hex(second.digest) != digest_to_hex(first.digest)
    again = reissued_for_incarnation(dataclasses.replace(config, incarnation=1), AUTHORITY)
    assert again.link.certificate_hex == reborn.link.certificate_hex  # reproducible
