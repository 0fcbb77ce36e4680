"""The V2V link end to end: signed packets within the budget, and the paper channel model between
real agent processes (paper Table 6 and Figs. 4-9)."""

from __future__ import annotations

import dataclasses
import json
import queue
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from tests.integration.support import launch, read_metrics, wait_for
from vehicle_agent.codec.packet import decode_packet, encode_packet
from vehicle_agent.transport.keys import RunKeys
from vehicle_agent.transport.session import client_config

pytestmark = pytest.mark.integration

PROFILES = ("none", "paper-delay", "paper-delay-drop")


@pytest.fixture(scope="module")
def table6_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[subprocess.CompletedProcess[str], Path]:
    out = tmp_path_factory.mktemp("table6")
    result = launch(
        ["run", "--seed", "0", "--fusion", "gp", "--netem", ",".join(PROFILES), "--out", str(out), "--no-progress"], timeout_s=600
    )
    return result, out


def test_comparison_merges_the_fused_setting_of_every_profile(table6_run) -> None:
    result, out = table6_run
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = read_metrics(out)
    assert set(metrics["runs"]) == set(PROFILES)
    for name, vehicle in metrics["vehicles"].items():
        settings = vehicle["settings"]
        assert {"individual", "fusion", "fusion_delay", "fusion_delay_drop"} <= set(settings), name
        # Delayed and lost shares cannot make the fused map see more than the ideal link.
        assert settings["fusion_delay_drop"]["n_matched"] <= settings["fusion"]["n_matched"] + 50, name
        assert settings["fusion_delay_drop"]["mr"] < settings["individual"]["mr"], name
    assert "fusion_delay_drop" in (out / "metrics.md").read_text()


def test_every_packet_fits_the_budget_and_is_accepted(table6_run) -> None:
    result, out = table6_run
    assert result.returncode == 0, result.stderr[-3000:]
    for profile in PROFILES:
        for name, vehicle in read_metrics(out / profile)["vehicles"].items():
            packets = vehicle["packets"]
            assert 0 < packets["bytes_max"] <= 1500, (profile, name)
            assert sum(packets["rejected"].values()) == 0, (profile, name, packets["rejected"])  # honest peers only
            assert packets["received"] == 3 * packets["sent"], (profile, name)


def test_paper_channel_delays_and_drops_match_the_model(table6_run) -> None:
    result, out = table6_run
    assert result.returncode == 0, result.stderr[-3000:]
    ideal = read_metrics(out / "none")
    assert all(v["packets"]["dropped"] == 0 and v["packets"]["delay_ms_p95"] == 0 for v in ideal["vehicles"].values())
    delayed = read_metrics(out / "paper-delay")
    assert all(v["packets"]["dropped"] == 0 and v["packets"]["delay_ms_p50"] > 20 for v in delayed["vehicles"].values())
    check = read_metrics(out / "paper-delay-drop")["channel"]["model_check"]
    assert check["pass"], check
    measured = [entry for entry in check["classes"].values() if entry["n"] >= check["min_samples"]]
    assert len(measured) >= 2  # the run's packets span more than one size class
    for entry in measured:
        assert entry["p50_pass"] and entry["p95_pass"] and entry["drop_pass"], entry
    for plot in ("packet_sizes.png", "delay_vs_size.png", "delay_by_size_class.png"):
        assert (out / "paper-delay-drop" / plot).stat().st_size > 0


def test_same_seed_gives_identical_deliveries(table6_run, tmp_path: Path) -> None:
    result, out = table6_run
    assert result.returncode == 0, result.stderr[-3000:]
    again = launch(["run", "--seed", "0", "--fusion", "gp", "--netem", "paper-delay-drop", "--out", str(tmp_path), "--no-progress"])
    assert again.returncode == 0, again.stderr[-3000:]
    first, second = read_metrics(out / "paper-delay-drop"), read_metrics(tmp_path)
    for name in first["vehicles"]:
        a, b = first["vehicles"][name], second["vehicles"][name]
        assert a["settings"] == b["settings"], name
        for key in ("dropped", "out_of_range", "delay_ms_p50", "delay_ms_p95", "bytes_mean", "left_out_targets"):
            assert a["packets"][key] == b["packets"][key], (name, key)


def test_a_bad_channel_profile_is_refused_before_anything_starts(tmp_path: Path) -> None:
    bad = tmp_path / "link.toml"
    bad.write_text("[model]\nrange_m = -3\n")
    result = launch(["run", "--netem", str(bad), "--out", str(tmp_path / "run"), "--no-progress"])
    assert result.returncode == 2 and "range_m" in result.stderr
    assert not (tmp_path / "run").exists()
    unknown = launch(["run", "--netem", "carrier-pigeon", "--out", str(tmp_path / "run"), "--no-progress"])
    assert unknown.returncode == 2 and "carrier-pigeon" in unknown.stderr
    fleet = tmp_path / "fleet.toml"  # the same profile from a fleet file: refused as early
    fleet.write_text(f'[defaults]\nlink = {{ channel_profile = "{bad}" }}\n')
    from_fleet = launch(["run", "--fleet", str(fleet), "--out", str(tmp_path / "run"), "--no-progress"])
    assert from_fleet.returncode == 2 and "range_m" in from_fleet.stderr
    assert not (tmp_path / "run").exists()


def _launcher_event(run_dir: Path, event: str) -> dict | None:
    log = run_dir / "logs" / "launcher.log"
    if not log.is_file():
        return None
    for line in log.read_text().splitlines():
        try:
            entry = json.loads(line)
        except ValueError:
            continue
        if entry.get("event") == event:
            return entry
    return None


def test_attacks_on_a_live_run_are_rejected_counted_and_harmless(tmp_path: Path) -> None:
    """An intruder on the run's router sends garbage, a forged copy and a replay of a genuine
    packet and an unknown sender's packet; every agent keeps running and counts each by reason."""
    out = tmp_path / "run"
    command = [sys.executable, "-m", "launcher", "run", "--mode", "realtime", "--out", str(out), "--no-progress"]
    run = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    try:
        assert wait_for(lambda: _launcher_event(out, "all_ready") is not None, timeout_s=90.0), "the run never got ready"
        start = _launcher_event(out, "run_start")
        keys = RunKeys(start["run_id"])
        captured: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        session = zenoh.open(client_config(start["router"]))
        try:
            subscriber = session.declare_subscriber(
                keys.pred_all, lambda sample: captured.put((RunKeys.last_segment(sample.key_expr), sample.payload.to_bytes()))
            )
            sender, genuine = captured.get(timeout=30.0)
            forged = bytearray(genuine)
            forged[-10] ^= 0x40  # inside the signature
            unknown = encode_packet(dataclasses.replace(decode_packet(genuine), sender_id="iv_9"))
            attacks = [b"", b"\x00" * 40, bytes(range(200)), bytes(forged), genuine, unknown]
            for payload in attacks:
                session.put(keys.pred(sender), payload)
            subscriber.undeclare()
        finally:
            session.close()
        _stdout, stderr = run.communicate(timeout=120.0)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    assert run.returncode == 0, stderr[-3000:]
    vehicles = read_metrics(out)["vehicles"]
    receivers = [name for name in vehicles if name != sender]
    for name in receivers:
        rejected = vehicles[name]["packets"]["rejected"]
        assert rejected["undecodable"] >= 2, (name, rejected)  # empty and zero buffers at least
        assert rejected["bad_signature"] >= 1 and rejected["replayed"] >= 1, (name, rejected)
        assert sum(rejected.values()) == len(attacks), (name, rejected)
        assert vehicles[name]["callback_errors"] == 0
