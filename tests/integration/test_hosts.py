"""A fleet over several hosts: `launch-scenario run --hosts` as the coordinator, `launch-scenario
host` daemons that run the vehicles assigned to them, each host with its own Zenoh router.

The three-host tests put each host in its own Linux network namespace (tests/integration/netns.py:
three namespaces on a bridge, 10.213.0.1-3, nothing but their own addresses and loopback); they
skip, saying why, where `ip netns` cannot be used (no iproute2, not root).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest

from tests.integration.netns import NetnsHosts, netns_unavailable
from tests.integration.support import builtin_excerpt, launch, read_metrics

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
