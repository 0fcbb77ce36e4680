"""A fleet over several hosts: `launch-scenario run --hosts` as the coordinator, `launch-scenario
host` daemons that run the vehicles assigned to them, each host with its own Zenoh router.

The three-host tests put each host in its own Linux network namespace (tests/integration/netns.py:
three namespaces on a bridge, 10.213.0.1-3, nothing but their own addresses and loopback); they
skip, saying why, where `ip netns` cannot be used (no iproute2, not root). A lockstep run there
must give the same-seed one-host metrics; in a realtime run one host's link goes down for 5 s: its
vehicles run on alone, their peers' S nodes of them expire, no stale share is fused, and all
reconnects (the timeline goes to the run's partition_timeline.json and the test's output).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.integration.netns import NetnsHosts, netns_unavailable
from tests.integration.support import builtin_excerpt, launch, launcher_event, read_metrics, wait_for
from vehicle_agent.transport.messages import DoneRecord, ForecastRecord, decode_record_message
from vehicle_agent.transport.records import read_records
from vehicle_agent.transport.session import free_tcp_port

pytestmark = pytest.mark.integration

COORDINATOR_PORT = 7447  # each namespace has its own ports: nothing else binds them
HOST_PORT = 7448
ASSIGNMENT = {"h1": ["iv_1", "iv_2"], "h2": ["iv_3"]}  # iv_0 runs on the coordinator's host
RUN_TIMEOUT_S = 400.0


@pytest.fixture(scope="module")
def netns_hosts() -> Iterator[NetnsHosts]:
    reason = netns_unavailable()
    if reason is not None:
        pytest.skip(f"the three-host tests run in network namespaces: {reason}")
    hosts = NetnsHosts(3)
    try:
        yield hosts
    finally:
        hosts.close()


@pytest.fixture(scope="module")
def excerpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return builtin_excerpt(tmp_path_factory.mktemp("scenario") / "urban12.npz", 12.0)


def write_hosts_file(path: Path, assignment: dict[str, list[str]]) -> Path:
    path.write_text("".join(f"[hosts.{host}]\nvehicles = {json.dumps(vehicles)}\n\n" for host, vehicles in assignment.items()))
    return path


def log_events(path: Path) -> list[dict[str, Any]]:
    events = []
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            event = json.loads(line)
        except ValueError:
            continue
        if isinstance(event, dict):
            events.append(event)
    return events


@dataclasses.dataclass(frozen=True)
class HostsRun:
    coordinator: subprocess.CompletedProcess[str]
    out: Path
    host_codes: dict[str, int]
    host_logs: dict[str, Path]
    host_dirs: dict[str, Path]


def run_on_three_hosts(netns: NetnsHosts, base: Path, args: list[str], during: Callable[[Path], None] | None = None) -> HostsRun:
    """The coordinator in namespace 0 (`run --hosts ... --listen 10.213.0.1`), a host daemon in
    namespaces 1 and 2 (`host --connect 10.213.0.1 --listen 10.213.0.k --once`); `during(out)`
    runs while they do. Returns once all three have exited."""
    out = base / "run"
    hosts_file = write_hosts_file(base / "hosts.toml", ASSIGNMENT)
    coordinator_endpoint = f"tcp/{netns.addresses[0]}:{COORDINATOR_PORT}"
    daemons = {}
    logs, dirs = {}, {}
    for k, host in enumerate(ASSIGNMENT, start=1):
        logs[host], dirs[host] = base / f"{host}.log", base / host
        daemon_args = ["-m", "launcher", "host", "--connect", coordinator_endpoint, "--listen", f"tcp/{netns.addresses[k]}:{HOST_PORT}"]
        daemons[host] = netns.popen(k, [*daemon_args, "--name", host, "--work-dir", str(dirs[host]), "--once"], logs[host])
    stdout, stderr = base / "coordinator.out", base / "coordinator.err"
    command = ["-m", "launcher", "run", *args, "--hosts", str(hosts_file), "--listen", coordinator_endpoint, "--out", str(out)]
    with open(stdout, "wb") as out_file, open(stderr, "wb") as err_file:
        coordinator = subprocess.Popen(
            ["ip", "netns", "exec", netns.namespaces[0], sys.executable, *command],
            stdout=out_file,
            stderr=err_file,
            stdin=subprocess.DEVNULL,
        )
        try:
            if during is not None:
                during(out)
            coordinator.wait(timeout=RUN_TIMEOUT_S)
        finally:
            if coordinator.poll() is None:
                coordinator.kill()
                coordinator.wait()
    codes = {}
    for host, daemon in daemons.items():
        try:
            codes[host] = daemon.wait(timeout=30.0)  # --once: it exits when the coordinator released it
        except subprocess.TimeoutExpired:
            codes[host] = -1
    result = subprocess.CompletedProcess(command, coordinator.returncode, stdout.read_text(), stderr.read_text())
    return HostsRun(result, out, codes, logs, dirs)


@pytest.fixture(scope="module")
def lockstep_on_hosts(
    netns_hosts: NetnsHosts, excerpt: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[HostsRun, subprocess.CompletedProcess[str], Path]:
    """The excerpt in lockstep on three hosts, and the same seed on one host (side by side)."""
    args = ["--scenario", f"file:{excerpt}", "--mode", "lockstep", "--seed", "0", "--no-progress"]
    base, single = tmp_path_factory.mktemp("hosts"), tmp_path_factory.mktemp("single") / "run"
    # lockstep metrics do not depend on the OS scheduling: the two runs may share the machine
    with ThreadPoolExecutor(max_workers=2) as pool:
        hosted = pool.submit(run_on_three_hosts, netns_hosts, base, args)
        one_host = pool.submit(launch, ["run", *args, "--out", str(single)], RUN_TIMEOUT_S)
        return hosted.result(), one_host.result(), single


def test_three_hosts_in_lockstep_give_the_one_host_metrics(lockstep_on_hosts) -> None:
    hosted, one_host, single = lockstep_on_hosts
    assert hosted.coordinator.returncode == 0, hosted.coordinator.stderr[-3000:]
    assert one_host.returncode == 0, one_host.stderr[-3000:]
    assert hosted.host_codes == {"h1": 0, "h2": 0}, {host: path.read_text()[-2000:] for host, path in hosted.host_logs.items()}
    three, one = read_metrics(hosted.out)["vehicles"], read_metrics(single)["vehicles"]
    assert set(three) == set(one) == {"iv_0", "iv_1", "iv_2", "iv_3"}
    for vehicle in one:
        assert three[vehicle]["settings"] == one[vehicle]["settings"], vehicle  # fusion included: bit for bit
        assert three[vehicle]["packets"]["received_by_sender"] == one[vehicle]["packets"]["received_by_sender"], vehicle
        assert three[vehicle]["packets"]["sent"] == one[vehicle]["packets"]["sent"] > 0, vehicle


def test_each_host_ran_its_vehicles_on_its_own_router(lockstep_on_hosts) -> None:
    hosted, _, _ = lockstep_on_hosts
    assert hosted.coordinator.returncode == 0, hosted.coordinator.stderr[-3000:]
    metrics = read_metrics(hosted.out)["vehicles"]
    for k, (host, vehicles) in enumerate(ASSIGNMENT.items(), start=1):
        events = log_events(hosted.host_logs[host])
        spawned = {e["vehicle"]: e["pid"] for e in events if e["event"] == "vehicle_spawned"}
        assert spawned == {vehicle: metrics[vehicle]["pid"] for vehicle in vehicles}, host
        [run_dir] = [d for d in hosted.host_dirs[host].iterdir() if d.is_dir()]
        for vehicle in vehicles:
            config = json.loads((run_dir / "configs" / f"{vehicle}.json").read_text())
            assert config["router_endpoint"] == f"tcp/10.213.0.{k + 1}:{HOST_PORT}"  # its own host's router
            assert Path(config["scenario_path"]).parent == run_dir.resolve()  # the host's copy of the scenario
            # the agent's log came back to the coordinator's run directory with its exit report
            assert any(e["event"] == "done" for e in log_events(hosted.out / "logs" / f"{vehicle}.log")), vehicle
        assert [e["why"] for e in events if e["event"] == "run_released"] == ["released"]
    coordinator_config = json.loads((hosted.out / "configs" / "iv_0.json").read_text())
    assert coordinator_config["router_endpoint"] == f"tcp/10.213.0.1:{COORDINATOR_PORT}"


def test_a_host_that_never_joins_fails_the_run_naming_it(excerpt: Path, tmp_path: Path) -> None:
    hosts_file = write_hosts_file(tmp_path / "hosts.toml", {"far_away": ["iv_2"]})
    started = time.monotonic()
    result = launch(
        [
            "run",
            "--scenario",
            f"file:{excerpt}",
            "--hosts",
            str(hosts_file),
            "--startup-timeout",
            "3",
            "--out",
            str(tmp_path / "run"),
            "--no-progress",
        ]
    )
    assert result.returncode == 1, result.stderr[-3000:]
    assert "['far_away'] did not join within 3 s" in result.stderr
    assert time.monotonic() - started < 200.0


def test_a_hosts_file_naming_an_unknown_vehicle_is_refused(excerpt: Path, tmp_path: Path) -> None:
    hosts_file = write_hosts_file(tmp_path / "hosts.toml", {"h1": ["iv_1", "iv_7"]})
    result = launch(["run", "--scenario", f"file:{excerpt}", "--hosts", str(hosts_file), "--out", str(tmp_path / "run"), "--no-progress"])
    assert result.returncode == 2, result.stderr[-3000:]
    assert "iv_7" in result.stderr and not (tmp_path / "run").exists()


PARTITION_START_S = 5.0  # into the realtime run
PARTITION_S = 5.0
PARTITIONED_HOST = 1  # h1: iv_1 and iv_2
PARTITIONED = ASSIGNMENT["h1"]
PEERS = ["iv_0", "iv_3"]  # on the coordinator's host and on h2


def final_records(out: Path) -> dict[str, DoneRecord]:
    """Each vehicle's final record as the collector stored it."""
    finals = {}
    for path in sorted((out / "collected").glob("*.rec")):
        for payload in read_records(path):
            record = decode_record_message(payload)
            if isinstance(record, DoneRecord):
                finals[record.vehicle] = record
    return finals


def forecast_times_ns(out: Path, vehicle: str) -> np.ndarray:
    """GPS times of the vehicle's individual forecast records (one per prediction cycle)."""
    times = [
        record.gps_ns
        for payload in read_records(out / "collected" / f"{vehicle}.rec")
        if isinstance(record := decode_record_message(payload), ForecastRecord) and record.setting == "individual"
    ]
    return np.sort(np.asarray(times, dtype=np.int64))


@pytest.fixture(scope="module")
def partitioned_run(netns_hosts: NetnsHosts, tmp_path_factory: pytest.TempPathFactory) -> tuple[HostsRun, dict[str, float]]:
    """A realtime run of the first 20 s on three hosts; h1's link goes down PARTITION_START_S into
    the run (read from the launcher's realtime_start) and up again PARTITION_S later. Returns the
    run and the partition's GPS times (down_gps_s, up_gps_s, relative to the run's start)."""
    base = tmp_path_factory.mktemp("partition")
    scenario = builtin_excerpt(base / "urban20.npz", 20.0)
    times: dict[str, float] = {}

    def partition(out: Path) -> None:
        assert wait_for(lambda: launcher_event(out, "realtime_start") is not None, timeout_s=RUN_TIMEOUT_S), "the run never started"
        start = launcher_event(out, "realtime_start")
        assert start is not None
        wall_start_s = start["wall_start_ns"] / 1e9
        time.sleep(max(wall_start_s + PARTITION_START_S - time.time(), 0.0))
        times["down_gps_s"] = netns_hosts.set_link(PARTITIONED_HOST, up=False) - wall_start_s
        time.sleep(PARTITION_S)
        times["up_gps_s"] = netns_hosts.set_link(PARTITIONED_HOST, up=True) - wall_start_s

    try:
        hosted = run_on_three_hosts(netns_hosts, base, ["--scenario", f"file:{scenario}", "--mode", "realtime", "--no-progress"], partition)
    finally:
        netns_hosts.set_link(PARTITIONED_HOST, up=True)  # the module's other tests get a whole network
    return hosted, times


def test_a_partitioned_host_runs_alone_and_reconnects(partitioned_run: tuple[HostsRun, dict[str, float]]) -> None:
    hosted, times = partitioned_run
    assert hosted.coordinator.returncode == 0, hosted.coordinator.stderr[-3000:]
    assert hosted.host_codes == {"h1": 0, "h2": 0}
    assert times["up_gps_s"] - times["down_gps_s"] == pytest.approx(PARTITION_S, abs=0.5)
    metrics = read_metrics(hosted.out)["vehicles"]
    assert set(metrics) == {*PEERS, *PARTITIONED}
    start_ns = launcher_event(hosted.out, "realtime_start")["gps_start_ns"]  # type: ignore[index]
    down_ns, up_ns = start_ns + int(times["down_gps_s"] * 1e9), start_ns + int(times["up_gps_s"] * 1e9)
    finals = final_records(hosted.out)
    timeline: dict[str, Any] = {"down_s": times["down_gps_s"], "up_s": times["up_gps_s"]}
    for vehicle, entry in metrics.items():
        assert entry["status"] == "finished", vehicle  # every final record reached the collector
        assert entry["packets"]["stale_fused"] == 0, vehicle  # no share older than the freshness limit was ever fused
        assert entry["settings"]["individual"]["n_matched"] > 0, vehicle
    for vehicle in PARTITIONED:
        # it kept running alone: a prediction at every cycle through the partition ...
        cycles = forecast_times_ns(hosted.out, vehicle)
        inside = cycles[(cycles >= down_ns) & (cycles < up_ns)]
        assert inside.size >= 0.8 * PARTITION_S * 10, (vehicle, inside.size)
        # ... fusing what its neighbour on the same host shared, and nothing of the cut-off hosts
        channel = finals[vehicle]
        sender, arrival, used = channel.channel_sender, channel.channel_arrival_gps_ns, channel.channel_used_cycle
        during = (arrival >= down_ns + 1_200_000_000) & (arrival < up_ns) & (used >= 0)  # the first second: already on the way
        neighbour = next(v for v in PARTITIONED if v != vehicle)
        # (most of its 10 Hz packets: a loaded 2-core machine delays some cycles past the window)
        assert np.count_nonzero(during & (sender == neighbour)) >= 0.6 * (PARTITION_S - 1.2) * 10, vehicle
        assert not np.any(during & np.isin(sender, PEERS)), vehicle
        # its records of the partition reached the collector afterwards: resent from its outbox
        assert metrics[vehicle]["records_resent"] > 0, vehicle
    for peer in PEERS:
        events = log_events(hosted.out / "logs" / f"{peer}.log")
        channel = finals[peer]
        for vehicle in PARTITIONED:
            silent = [e for e in events if e["event"] == "peer_silent" and e["peer"] == vehicle]
            back = [e for e in events if e["event"] == "peer_back" and e["peer"] == vehicle]
            assert len(silent) == 1 and len(back) == 1, (peer, vehicle, silent, back)
            assert down_ns - 1_000_000_000 <= silent[0]["last_sent_gps_ns"] <= down_ns + 500_000_000
            # its S nodes of the cut-off vehicle expired while the link was down
            expired = [e for e in events if e["event"] == "peer_s_nodes_expired" and e["peer"] == vehicle]
            gone_s = (
                silent[0]["s_nodes_gone_after_s"] if silent[0]["s_nodes_gone_after_s"] is not None else expired[0]["after_last_share_s"]
            )
            assert silent[0]["last_sent_gps_ns"] + gone_s * 1e9 < up_ns, (peer, vehicle)
            # and its packets are fused again after the link came back
            from_vehicle = (channel.channel_sender == vehicle) & (channel.channel_used_cycle >= 0)
            before = channel.channel_arrival_gps_ns[from_vehicle & (channel.channel_arrival_gps_ns < down_ns)]
            after = channel.channel_arrival_gps_ns[from_vehicle & (channel.channel_arrival_gps_ns >= up_ns)]
            assert before.size and after.size > 0.8 * 10 * ((finals[peer].channel_arrival_gps_ns.max() - up_ns) / 1e9 - 3.0)
            timeline[f"{vehicle}->{peer}"] = {
                "last_fresh_arrival_before_down_s": (before.max() - start_ns) / 1e9,
                "first_fresh_arrival_after_up_s": (after.min() - start_ns) / 1e9,
                "reconnection_delay_s": (after.min() - up_ns) / 1e9,
                "s_nodes_gone_after_last_share_s": gone_s,
                "fused_again_after_gap_s": back[0]["gap_s"],
                "stale_rejected": int(metrics[peer]["packets"]["rejected"]["stale"]),
            }
            assert (after.min() - up_ns) / 1e9 < 10.0
    (hosted.out / "partition_timeline.json").write_text(json.dumps(timeline, indent=2))
    print(json.dumps(timeline, indent=2))


def test_a_vehicle_on_another_host_that_dies_is_restarted_there(excerpt: Path, tmp_path: Path) -> None:
    """One host daemon beside the coordinator on loopback (no namespaces needed): its vehicle is
    SIGKILLed during a realtime run with --restart 1; the coordinator learns of the death from the
    host's report and has the host start it again."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    hosts_file = write_hosts_file(tmp_path / "hosts.toml", {"h1": ["iv_3"]})
    out, host_log = tmp_path / "run", tmp_path / "h1.log"
    daemon_command = [
        sys.executable,
        "-m",
        "launcher",
        "host",
        "--connect",
        endpoint,
        "--name",
        "h1",
        "--work-dir",
        str(tmp_path / "h1"),
        "--once",
    ]
    run_command = [sys.executable, "-m", "launcher", "run", "--scenario", f"file:{excerpt}", "--mode", "realtime", "--restart", "1"]
    with open(host_log, "wb") as log_file:
        daemon = subprocess.Popen(daemon_command, stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        run = subprocess.Popen(
            [*run_command, "--hosts", str(hosts_file), "--listen", endpoint, "--out", str(out), "--no-progress"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            stdin=subprocess.DEVNULL,
        )
        try:
            assert wait_for(lambda: launcher_event(out, "realtime_start") is not None, timeout_s=RUN_TIMEOUT_S), "the run never started"
            time.sleep(3.0)
            [spawned] = [e for e in log_events(host_log) if e["event"] == "vehicle_spawned"]
            os.kill(spawned["pid"], signal.SIGKILL)
            _, stderr = run.communicate(timeout=RUN_TIMEOUT_S)
            daemon_code = daemon.wait(timeout=30.0)
        finally:
            for process in (run, daemon):
                if process.poll() is None:
                    process.kill()
                    process.wait()
    assert run.returncode == 0, stderr[-3000:]
    assert daemon_code == 0
    restarted = launcher_event(out, "vehicle_restarted")
    assert restarted is not None and restarted["vehicle"] == "iv_3" and restarted["exit_code"] == -signal.SIGKILL
    starts = [(e["start"], e["pid"]) for e in log_events(host_log) if e["event"] == "vehicle_spawned"]
    assert [start for start, _ in starts] == [1, 2] and restarted["pid"] == starts[1][1]
    metrics = read_metrics(out)["vehicles"]
    assert metrics["iv_3"]["restarts"] == 1 and metrics["iv_3"]["status"] == "finished"
    assert "restarted it" in stderr
