"""The V2V link end to end: signed packets within the budget, and the paper channel model between
real agent processes (paper Table 6 and Figs. 4-9)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from tests.integration.support import AttackedRun, launch, launch_concurrently, read_metrics

pytestmark = pytest.mark.integration

PROFILES = ("none", "paper-delay", "paper-delay-drop")


@pytest.fixture(scope="module")
def table6_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[subprocess.CompletedProcess[str], Path]]:
    """Seed 0 with every profile of PROFILES in one comparison ("table6"), and the lossy profile
    alone again ("again"), run side by side."""
    plan = {
        "table6": (",".join(PROFILES), tmp_path_factory.mktemp("table6")),
        "again": ("paper-delay-drop", tmp_path_factory.mktemp("again")),
    }
    command = ["run", "--seed", "0", "--fusion", "gp", "--no-progress"]
    results = launch_concurrently([[*command, "--netem", profiles, "--out", str(out)] for profiles, out in plan.values()], timeout_s=600)
    return {name: (result, out) for (name, (_, out)), result in zip(plan.items(), results, strict=True)}


@pytest.fixture(scope="module")
def table6_run(table6_runs) -> tuple[subprocess.CompletedProcess[str], Path]:
    return table6_runs["table6"]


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


def test_a_comparison_is_scored_again_to_the_same_table(table6_run) -> None:
    """`launch-scenario score` on a comparison's directory rescores each profile's run and merges them again."""
    result, out = table6_run
    assert result.returncode == 0, result.stderr[-3000:]
    before = read_metrics(out)
    rescored = launch(["score", str(out)])
    assert rescored.returncode == 0, rescored.stderr[-3000:]
    after = read_metrics(out)
    assert after["runs"] == before["runs"]
    assert {v: e["settings"] for v, e in after["vehicles"].items()} == {v: e["settings"] for v, e in before["vehicles"].items()}


def test_same_seed_gives_identical_deliveries(table6_runs) -> None:
    (result, out), (again, again_out) = table6_runs["table6"], table6_runs["again"]
    assert result.returncode == 0, result.stderr[-3000:]
    assert again.returncode == 0, again.stderr[-3000:]
    first, second = read_metrics(out / "paper-delay-drop"), read_metrics(again_out)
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


def test_attacks_on_a_live_run_are_rejected_counted_and_harmless(attacked_realtime_run: AttackedRun) -> None:
    """An intruder on the run's router sends garbage, a forged copy and a replay of a genuine
    packet and an unknown sender's packet; every agent keeps running and counts each by reason."""
    run = attacked_realtime_run
    assert run.result.returncode == 0, run.result.stderr[-3000:]
    out, sender, attacks = run.out, run.sender, run.attacks
    metrics = read_metrics(out)
    vehicles, wall_s = metrics["vehicles"], metrics["timing"]["wall_s"]
    print(f"\nflood of {run.flood} packets in {run.flood_seconds:.1f} s ({run.flood / run.flood_seconds:.0f}/s)")
    for name, vehicle in vehicles.items():
        rejected = vehicle["packets"]["rejected"]
        # Every one of the flood's packets on the sender's key reached every other agent and was
        # counted under a reason; none of the rogue key's reached any (no agent subscribes to a
        # key outside the run: the router drops them). Genuine packets can be refused only as
        # rate_limited (forgeries under a peer's name take its tokens), stale or future (the
        # flood slows the machine): at most those of the peers' packets it did not take. A
        # vehicle's own key is not its input: the sender's agent got none of it.
        expected = len(attacks) + run.flood if name != sender else 0
        genuine_not_taken = sum(v["packets"]["sent"] for n, v in vehicles.items() if n != name) - vehicle["packets"]["received"]
        assert 0 <= sum(rejected.values()) - expected <= genuine_not_taken, (name, rejected)
        assert rejected["rate_limited"] < run.rogue, (name, rejected)
        if name != sender:
            assert rejected["undecodable"] >= 2 and rejected["replayed"] >= 1, (name, rejected)
            # copies of other peers' packets on the sender's key are refused on their key before any token
            assert rejected["wrong_key"] > 0, (name, rejected)
            # valid-looking packets under an unknown certificate and under the revoked one (those
            # not refused by the rate limit first); the random digests cost few fetches
            assert rejected["unknown_certificate"] >= 1 and rejected["revoked_certificate"] >= 1, (name, rejected)
        certificates = vehicle["packets"]["certificates"]
        budget = len(vehicles) - 1  # peers, each with a burst of 2 fetches and 0.5 more per second
        assert certificates["fetches"] <= budget * (2 + 0.5 * wall_s), (name, certificates)
        assert vehicle["callback_errors"] == 0, name
        deadlines = vehicle["deadlines"]
        counted = {reason: n for reason, n in rejected.items() if n}
        print(f"{name}: CPU {vehicle['cpu_s']:.1f} s, missed {deadlines['missed']}/{deadlines['frames']} frames, rejected {counted}")
        # the legitimate traffic still gets through: each vehicle fused its peers' shares
        settings = vehicle["settings"]
        assert vehicle["packets"]["received"] > 0 and settings["fusion"]["mr"] < settings["individual"]["mr"], name
