"""Certificates between real agent processes: every agent starts with an empty cache and fetches
its peers' certificates from their queryables at run time (as each peer appears); a revoked vehicle's packets are
refused by reason; the authority's key can be the user's. (The late joiner, a restarted vehicle,
is in test_lifecycle.py; hostile certificates in the attack test of test_v2v_link.py.)"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.integration.support import builtin_excerpt, launch, read_metrics
from vehicle_agent.codec.certificates import Authority

pytestmark = pytest.mark.integration

EXCERPT_S = 4.0
AUTHORITY_SEED_HEX = "5a" * 32


def test_agents_fetch_certificates_at_run_time_and_refuse_a_revoked_vehicle(tmp_path: Path) -> None:
    scene = builtin_excerpt(tmp_path / "scene.npz", EXCERPT_S)
    key_file = tmp_path / "authority.key"
    key_file.write_text(AUTHORITY_SEED_HEX + "\n")
    out = tmp_path / "run"
    args = ["run", "--scenario", f"file:{scene}", "--out", str(out), "--no-progress", "--authority-key", str(key_file)]
    result = launch([*args, "--revoke", "iv_3"])
    assert result.returncode == 0, result.stderr[-3000:]
    authority_hex = Authority(bytes.fromhex(AUTHORITY_SEED_HEX)).public_key_bytes.hex()
    vehicles = read_metrics(out)["vehicles"]
    sent = {name: vehicle["packets"]["sent"] for name, vehicle in vehicles.items()}
    for name, vehicle in vehicles.items():
        config = json.loads((out / "configs" / f"{name}.json").read_text())
        assert config["link"]["authority_public_key_hex"] == authority_hex and config["link"]["revoked_vehicles"] == ["iv_3"]
        packets, certificates = vehicle["packets"], vehicle["packets"]["certificates"]
        trusted = [peer for peer in vehicles if peer not in (name, "iv_3")]
        # an empty cache at the start: one fetch per trusted peer (when it appeared), each answered
        # and cached; none for iv_3; the packets that came before an answer were held, not lost
        assert certificates["fetches"] == certificates["fetched"] == certificates["cached"] == len(trusted), (name, certificates)
        assert certificates["fetch_failed"] == 0 and certificates["hold_full"] == 0, (name, certificates)
        assert packets["received"] == sum(sent[peer] for peer in trusted), name  # nothing held was lost
        refused = {reason: n for reason, n in packets["rejected"].items() if n}
        assert refused == ({} if name == "iv_3" else {"revoked_certificate": sent["iv_3"]}), (name, refused)
        assert sum(vehicle["packets"]["received_by_sender"].values()) == packets["received"]


def test_a_bad_authority_key_file_is_refused_before_anything_starts(tmp_path: Path) -> None:
    key_file = tmp_path / "authority.key"
    key_file.write_text("not a key")
    result = launch(["run", "--authority-key", str(key_file), "--out", str(tmp_path / "run"), "--no-progress"])
    assert result.returncode == 2 and "must hold 64 hex digits" in result.stderr, result.stderr[-2000:]
    assert not (tmp_path / "run").exists()
    result = launch(["run", "--revoke", "iv_42", "--out", str(tmp_path / "run"), "--no-progress"])
    assert result.returncode == 2 and "iv_42" in result.stderr, result.stderr[-2000:]
