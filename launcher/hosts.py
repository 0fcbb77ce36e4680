"""A run over several hosts, the coordinator's side: the hosts file, and a supervisor whose
vehicles may run on other machines (the host daemon's side: launcher/host.py; the protocol:
launcher/host_messages.py).

A hosts file is TOML; each table names one host daemon (`launch-scenario host --name NAME`) and
the vehicles it runs; vehicles no host names run on the coordinator:

    [hosts.h1]
    vehicles = ["iv_1", "iv_2"]

    [hosts.h2]
    vehicles = ["iv_3"]

The Zenoh routers form a star: each host's router connects to the coordinator's
(`launch-scenario run --listen`), every process connects to its own host's router.

`HostedSupervisor` is the launcher's Supervisor for such a run. A vehicle on another host is a
`RemoteProcess`: the subset of subprocess.Popen the supervisor uses (pid, poll, wait, terminate,
kill, returncode), answered from the host's reports. So the launcher's failure policy and
restarts work the same for a vehicle wherever it runs; its log comes back with its exit report.
"""

from __future__ import annotations

import dataclasses
import queue
import subprocess
import threading
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from launcher.host_messages import (
    HOST_TOKENS,
    REPORT_TYPES,
    REPORTS,
    Assign,
    Assigned,
    Command,
    Exited,
    ExitSeen,
    HostError,
    Release,
    Released,
    Report,
    Signal,
    Spawn,
    Spawned,
    check_host_name,
    command_key,
    coordinator_token,
    decode_host_message,
    encode_host_message,
)
from launcher.supervisor import ManagedProcess, Supervisor
from vehicle_agent.config import AgentConfig

REQUEST_RESEND_S = 1.0  # an unanswered Assign or Spawn is sent again this often (a lost put, a host still joining)
SPAWN_TIMEOUT_S = 20.0
RELEASE_TIMEOUT_S = 10.0
UNREPORTED_EXIT_CODE = -9  # a remote process whose host never reported its exit (host gone): booked as killed


@dataclasses.dataclass(frozen=True)
class HostsSpec:
    """Which host runs which vehicles (host name -> vehicle ids), from a hosts file."""

    hosts: dict[str, tuple[str, ...]]
    source: str = "hosts"

    def __post_init__(self) -> None:
        seen: dict[str, str] = {}
        for host, vehicles in self.hosts.items():
            check_host_name(host)
            for vehicle in vehicles:
                if vehicle in seen:
                    raise ValueError(f"{self.source}: vehicle {vehicle!r} is assigned to both {seen[vehicle]!r} and {host!r}")
                seen[vehicle] = host

    @classmethod
    def load(cls, path: Path) -> HostsSpec:
        source = str(path)
        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as error:
            raise ValueError(f"hosts file {source}: {error}") from error
        if set(data) != {"hosts"} or not isinstance(data["hosts"], dict) or not data["hosts"]:
            raise ValueError(f"hosts file {source}: expected only [hosts.<name>] tables, got keys {sorted(data)}")
        hosts: dict[str, tuple[str, ...]] = {}
        for host, table in data["hosts"].items():
            where = f"{source} [hosts.{host}]"
            if not isinstance(table, dict) or set(table) != {"vehicles"}:
                raise ValueError(
                    f"{where}: expected exactly one key, vehicles = [...], got {sorted(table) if isinstance(table, dict) else table!r}"
                )
            vehicles = table["vehicles"]
            if not isinstance(vehicles, list) or not all(isinstance(v, str) and v for v in vehicles):
                raise ValueError(f"{where}: vehicles must be a list of vehicle ids, got {vehicles!r}")
            if len(set(vehicles)) != len(vehicles):
                raise ValueError(f"{where}: vehicles lists a vehicle twice: {vehicles}")
            try:
                check_host_name(host)
            except ValueError as error:
                raise ValueError(f"{where}: {error}") from error
            hosts[host] = tuple(vehicles)
        return cls(hosts, source)

    def host_of(self, vehicle: str) -> str | None:
        return next((host for host, vehicles in self.hosts.items() if vehicle in vehicles), None)

    def check(self, vehicle_ids: list[str]) -> None:
        """ValueError naming any vehicle the file assigns that the run does not have."""
        unknown = sorted({v for vehicles in self.hosts.values() for v in vehicles} - set(vehicle_ids))
        if unknown:
            raise ValueError(f"{self.source} assigns vehicles {unknown} that the run does not have; its vehicles: {vehicle_ids}")


def check_listen_endpoint(endpoint: str, option: str = "--listen") -> str:
    """`tcp/<address>:<port>` with a port (others connect to it: no 0, no wildcard address)."""
    protocol, _, locator = endpoint.partition("/")
    address, _, port = locator.rpartition(":")
    if protocol not in ("tcp", "udp", "quic", "tls") or not address or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{option} {endpoint!r}: expected an endpoint such as tcp/10.0.0.1:7447 (protocol/address:port)")
    if address in ("0.0.0.0", "[::]"):
        raise ValueError(f"{option} {endpoint!r}: name the address the hosts and the local processes connect to, not a wildcard")
    return endpoint


class RemoteProcess:
    """A vehicle's process on another host, as much of subprocess.Popen as the Supervisor uses."""

    def __init__(self, link: HostLink, host: str, vehicle: str, start: int, pid: int, log_path: Path) -> None:
        self.link, self.host, self.vehicle, self.start, self.pid = link, host, vehicle, start, pid
        self.log_path = log_path
        self.returncode: int | None = None
        self._exited = threading.Event()

    def exited(self, report: Exited) -> None:
        """The host's exit report: its log is appended to the local log file, then the exit is booked."""
        if self._exited.is_set():
            return
        with open(self.log_path, "ab") as log_file:
            log_file.write(report.log)
        self.returncode = report.exit_code
        self._exited.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        # never forever: a host that is gone reports nothing
        if not self._exited.wait(SPAWN_TIMEOUT_S if timeout is None else timeout):
            if timeout is not None:
                raise subprocess.TimeoutExpired(f"{self.vehicle} on {self.host}", timeout)
            self.link.note("remote_exit_unreported", vehicle=self.vehicle, host=self.host, pid=self.pid)
            self.returncode = UNREPORTED_EXIT_CODE
            self._exited.set()
        return int(self.returncode) if self.returncode is not None else UNREPORTED_EXIT_CODE

    def terminate(self) -> None:
        self.link.send(self.host, Signal(self.link.run_id, self.vehicle, "terminate"))

    def kill(self) -> None:
        self.link.send(self.host, Signal(self.link.run_id, self.vehicle, "kill"))


class HostLink:
    """The coordinator's side of the protocol with every host of a run, on its router session."""

    def __init__(self, session: zenoh.Session, spec: HostsSpec, run_id: str, note: Callable[..., None]) -> None:
        self.session, self.spec, self.run_id = session, spec, run_id
        self.note = note  # the launcher log
        self.processes: dict[tuple[str, int], RemoteProcess] = {}  # (vehicle, start) -> its process
        self.exits: dict[tuple[str, int], Exited] = {}  # exit reports that came before their Spawned
        self.up: set[str] = set()
        self.assigned: set[str] = set()  # the hosts that took their part of the run (released at its end)
        self._replies: queue.SimpleQueue[Report] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._tokens = [session.liveliness().declare_token(coordinator_token(host)) for host in spec.hosts]
        self._subscribers = [
            session.declare_subscriber(REPORTS, self._on_report),
            session.liveliness().declare_subscriber(HOST_TOKENS, self._on_host, history=True),
        ]
        self.report_errors = 0

    # Zenoh callbacks: never raise
    def _on_host(self, sample: zenoh.Sample) -> None:
        host = str(sample.key_expr).rsplit("/", 1)[-1]
        if host not in self.spec.hosts:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.up.add(host)
            else:
                self.up.discard(host)
        self.note("host_up" if sample.kind == zenoh.SampleKind.PUT else "host_lost", host=host)

    def _on_report(self, sample: zenoh.Sample) -> None:
        try:
            report: Report = decode_host_message(sample.payload.to_bytes(), REPORT_TYPES)
            if report.run_id != self.run_id:
                return  # a host's report of another run (one this coordinator left behind)
            if isinstance(report, Exited):
                host = str(sample.key_expr).split("/")[-2]
                key = (report.vehicle, report.start)
                with self._lock:
                    process = self.processes.get(key)
                    if process is None:
                        self.exits[key] = report
                if process is not None:
                    process.exited(report)
                self.send(host, ExitSeen(self.run_id, report.vehicle, report.start))
                return
            self._replies.put(report)
        except Exception as error:  # noqa: BLE001 -- a Zenoh callback must not raise (Zenoh swallows it): counted and logged
            self.report_errors += 1
            self.note("bad_host_report", error=repr(error))

    def send(self, host: str, message: Command) -> None:
        self.session.put(command_key(host), encode_host_message(message))

    def _request(self, requests: dict[str, Command], answered: Callable[[Report], str | None], timeout_s: float, what: str) -> None:
        """Send each host its request (again every REQUEST_RESEND_S) until `answered` names that host for a reply."""
        pending = dict(requests)
        deadline = time.monotonic() + timeout_s
        next_send = 0.0
        while pending:
            now = time.monotonic()
            if now > deadline:
                raise HostFailure(f"{what}: no answer from host(s) {sorted(pending)} within {timeout_s:.0f} s")
            if now >= next_send:
                for host, message in pending.items():
                    self.send(host, message)
                next_send = now + REQUEST_RESEND_S
            try:
                reply = self._replies.get(timeout=0.05)
            except queue.Empty:
                continue
            if isinstance(reply, HostError) and reply.host in pending:
                raise HostFailure(f"{what}: host {reply.host!r} refused: {reply.message}")
            answering = answered(reply)
            if answering is not None:
                pending.pop(answering, None)

    def join(self, scenario_npz: bytes, timeout_s: float) -> None:
        """Wait (up to `timeout_s`) until every host of the file is up, then give each its part of the run."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                missing = sorted(set(self.spec.hosts) - self.up)
            if not missing:
                break
            if time.monotonic() > deadline:
                raise HostFailure(
                    f"host(s) {missing} did not join within {timeout_s:.0f} s: start `launch-scenario host --name NAME "
                    "--connect <this run's --listen endpoint>` on each, and check that it can reach this machine"
                )
            time.sleep(0.05)
        requests: dict[str, Command] = {
            host: Assign(self.run_id, list(vehicles), scenario_npz) for host, vehicles in self.spec.hosts.items()
        }

        def answered(reply: Report) -> str | None:
            if isinstance(reply, Assigned):
                self.assigned.add(reply.host)
                return reply.host
            return None

        self._request(requests, answered, timeout_s, "assigning the vehicles")
        self.note("hosts_joined", hosts={host: list(vehicles) for host, vehicles in self.spec.hosts.items()})

    def spawn(self, host: str, vehicle: str, start: int, config: AgentConfig, log_path: Path) -> RemoteProcess:
        replies: list[Spawned] = []

        def answered(reply: Report) -> str | None:
            if isinstance(reply, Spawned) and reply.vehicle == vehicle and reply.start == start:
                replies.append(reply)
                return host
            return None

        self._request({host: Spawn(self.run_id, vehicle, start, config.to_json())}, answered, SPAWN_TIMEOUT_S, f"starting {vehicle}")
        process = RemoteProcess(self, host, vehicle, start, replies[0].pid, log_path)
        with self._lock:
            self.processes[(vehicle, start)] = process
            early = self.exits.pop((vehicle, start), None)
        if early is not None:
            process.exited(early)
        return process

    def release(self) -> None:
        """Every host stops what is left of the run and forgets it; a host that does not answer is logged."""
        requests: dict[str, Command] = {host: Release(self.run_id) for host in sorted(self.assigned)}
        try:
            self._request(requests, lambda r: r.host if isinstance(r, Released) else None, RELEASE_TIMEOUT_S, "releasing the hosts")
        except HostFailure as error:
            self.note("hosts_not_released", error=str(error))

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        for token in self._tokens:
            token.undeclare()


class HostFailure(RuntimeError):
    """A host did not join or answer; the message names it."""


class HostedSupervisor(Supervisor):
    """The launcher's Supervisor when some vehicles run on other hosts (`connect` before any spawn)."""

    def __init__(self, log_dir: Path, spec: HostsSpec) -> None:
        super().__init__(log_dir)
        self.spec = spec
        self.link: HostLink | None = None

    def connect(self, session: zenoh.Session, run_id: str, scenario_npz: bytes, timeout_s: float, note: Callable[..., Any]) -> None:
        self.link = HostLink(session, self.spec, run_id, note)
        self.link.join(scenario_npz, timeout_s)

    def _activate_standby(self, name: str, module: str, config_path: Path) -> ManagedProcess | None:
        # the standby waits on this machine: a vehicle of another host is started there
        return None if self.spec.host_of(name) is not None else super()._activate_standby(name, module, config_path)

    def _start(self, name: str, module: str, config_path: Path) -> ManagedProcess:
        host = self.spec.host_of(name)
        if host is None:
            return super()._start(name, module, config_path)
        if self.link is None:
            raise RuntimeError("HostedSupervisor.connect must come before the first spawn")
        start = self.processes[name].starts + 1 if name in self.processes else 1
        log_path = self.log_dir / f"{name}.log"
        process = self.link.spawn(host, name, start, AgentConfig.load(config_path), log_path)
        log_file = open(log_path, "ab")  # noqa: SIM115 -- the supervisor closes it; the host's log is appended at the exit
        return ManagedProcess(name, process, log_path, log_file, module, Path(config_path))  # type: ignore[arg-type]

    def close(self, grace_s: float = 5.0) -> dict[str, int]:
        codes = super().close(grace_s)
        if self.link is not None:
            self.link.release()
            self.link.close()
        return codes
