"""The launcher as the run's certificate authority: every vehicle's certificate, the revocation
list, and a new certificate for a restarted vehicle.

The authority's key is the user's (--authority-key FILE: the 32-byte Ed25519 seed as 64 hex
digits) or, for reproducible test fleets, derived from the run seed. Each vehicle gets its own
private key and its certificate (vehicle id, incarnation as the serial, public key, validity
window), the authority's public key and the revocation list; it fetches its peers' certificates
at run time. A restarted vehicle (--restart) gets a new key and a new certificate for its
incarnation: the dead process's key is retired with it (a process that died may have been
compromised), and the peers learn the new key the way any late joiner's is learned.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Iterable, Mapping
from typing import Any

from vehicle_agent.codec.certificates import Authority, certificate_from_hex, digest_from_hex, digest_to_hex
from vehicle_agent.codec.signing import derive_private_key, key_from_hex, key_to_hex, public_key_of
from vehicle_agent.config import AgentConfig
from vehicle_agent.scenario.model import Scenario

_INCARNATION_KEY_DOMAIN = b"collab-late-fusion/v2v-incarnation-key/v1"
VALID_BEFORE_S = 60.0  # certificates are valid from this long before the scenario's first frame ...
VALID_AFTER_S = 3600.0  # ... to this long after its last (clocks may be off; runs may be slowed)
NS_PER_S = 1_000_000_000


@dataclasses.dataclass(frozen=True)
class Revocation:
    """Refused certificates: every certificate of `vehicles`, and single ones by digest."""

    vehicles: tuple[str, ...] = ()
    certificates: tuple[str, ...] = ()  # digests, 16 hex digits

    @classmethod
    def parse(cls, table: Any, where: str) -> Revocation:
        """A fleet file's [revocation] table: vehicles = ["iv_3"], certificates = ["<16 hex digits>"]."""
        if not isinstance(table, Mapping):
            raise ValueError(f"{where}: [revocation] must be a table with `vehicles` and/or `certificates`")
        unknown = set(table) - {"vehicles", "certificates"}
        if unknown:
            raise ValueError(f"{where} [revocation]: unknown keys {sorted(unknown)}; expected vehicles, certificates")
        vehicles, digests = table.get("vehicles", []), table.get("certificates", [])
        if not isinstance(vehicles, list) or not all(isinstance(v, str) and v for v in vehicles):
            raise ValueError(f"{where} [revocation]: vehicles must be a list of vehicle ids, got {vehicles!r}")
        if not isinstance(digests, list):
            raise ValueError(f"{where} [revocation]: certificates must be a list of digests (16 hex digits), got {digests!r}")
        try:
            normalized = tuple(digest_to_hex(digest_from_hex(d)) for d in digests)
        except ValueError as error:
            raise ValueError(f"{where} [revocation] certificates: {error}") from None
        return cls(tuple(vehicles), normalized)

    def with_vehicles(self, vehicles: Iterable[str]) -> Revocation:
        return dataclasses.replace(self, vehicles=tuple(dict.fromkeys((*self.vehicles, *vehicles))))


@dataclasses.dataclass(frozen=True)
class FleetCertificates:
    """What the launcher issues certificates with: the authority, the validity window (GPS ns)
    and the revocation list every vehicle is given."""

    authority: Authority
    valid_from_ns: int
    valid_until_ns: int
    revocation: Revocation = Revocation()

    @classmethod
    def for_scenario(cls, scenario: Scenario, authority: Authority, revocation: Revocation = Revocation()) -> FleetCertificates:
        first_ns, last_ns = int(scenario.timestamps_ns[0]), int(scenario.timestamps_ns[-1])
        return cls(authority, first_ns - int(VALID_BEFORE_S * NS_PER_S), last_ns + int(VALID_AFTER_S * NS_PER_S), revocation)


def with_fleet_certificates(configs: list[AgentConfig], seed: int, certificates: FleetCertificates) -> list[AgentConfig]:
    """Every vehicle with a signing key (its own or one derived from the seed), its certificate,
    the authority's public key and the revocation list."""
    private = {c.vehicle_id: c.link.signing_key_hex or key_to_hex(derive_private_key(seed, c.vehicle_id)) for c in configs}
    if len(set(private.values())) != len(private):
        raise ValueError("fleet file: two vehicles share a signing key (link.signing_key_hex); every vehicle needs its own")
    unknown = sorted(set(certificates.revocation.vehicles) - set(private))
    if unknown:
        raise ValueError(f"revoked vehicles {unknown} are not in the fleet (its vehicles: {sorted(private)})")
    return [_certified(config, private[config.vehicle_id], certificates) for config in configs]


def reissued_for_incarnation(config: AgentConfig, authority: Authority) -> AgentConfig:
    """`config` (already of its new incarnation) with a new key and a new certificate: the key
    derived from the previous life's key and the incarnation, the window as before."""
    if config.link.signing_key_hex is None or config.link.certificate_hex is None:
        raise ValueError(f"vehicle {config.vehicle_id!r} has no key and certificate to renew")
    previous = certificate_from_hex(config.link.certificate_hex)
    digest = hashlib.sha256()
    for part in (_INCARNATION_KEY_DOMAIN, key_from_hex(config.link.signing_key_hex), config.incarnation.to_bytes(4, "big")):
        digest.update(len(part).to_bytes(4, "big") + part)
    private = digest.digest()
    public = public_key_of(private)
    certificate = authority.issue(config.vehicle_id, public, previous.valid_from_ns, previous.valid_until_ns, config.incarnation)
    link = dataclasses.replace(config.link, signing_key_hex=key_to_hex(private), certificate_hex=certificate.encode().hex())
    return dataclasses.replace(config, link=link)


def _certified(config: AgentConfig, private_hex: str, certificates: FleetCertificates) -> AgentConfig:
    public = public_key_of(key_from_hex(private_hex))
    certificate = certificates.authority.issue(
        config.vehicle_id, public, certificates.valid_from_ns, certificates.valid_until_ns, config.incarnation
    )
    link = dataclasses.replace(
        config.link,
        signing_key_hex=private_hex,
        certificate_hex=certificate.encode().hex(),
        authority_public_key_hex=key_to_hex(certificates.authority.public_key_bytes),
        revoked_vehicles=sorted({*config.link.revoked_vehicles, *certificates.revocation.vehicles}),
        revoked_certificates=sorted({*config.link.revoked_certificates, *certificates.revocation.certificates}),
    )
    return dataclasses.replace(config, link=link)
