"""`launch-scenario host`: the daemon that runs a coordinator's vehicles on this machine.

It opens this host's Zenoh router (listening on `--listen`, connected to the coordinator's router
at `--connect`, retried until it answers and again after a lost link), announces itself with the
liveliness token v2v/hosts/<name> (once it has loaded the compiled kernels: the first time on
a machine, compiling them takes about a minute), and serves runs one after another until Ctrl-C (or, with
`--once`, one run). For each run the coordinator sends the scenario's bytes and, per vehicle, its
full agent config; the daemon writes them under `<work dir>/<run id>/`, points each config at the
local copy of the scenario and at this router, starts the agent as its own process, and reports
its pid and, when it exits, its exit code and log (protocol: launcher/host_messages.py). When the
coordinator releases the run, or its token has been gone for COORDINATOR_LOST_S, whatever is
left of the run is stopped.
"""

from __future__ import annotations

import dataclasses
import os
import queue
import shutil
import signal
import time
from pathlib import Path
from typing import Any

import zenoh

from launcher.host_messages import (
    COMMANDS,
    EXIT_RESEND_S,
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
    host_token,
    report_key,
)
from launcher.supervisor import Supervisor
from netem.channel import make_channel
from vehicle_agent import compiled
from vehicle_agent.config import AgentConfig
from vehicle_agent.prediction.kalman_calibration import load_calibration
from vehicle_agent.process import event_line
from vehicle_agent.transport.session import router_config

COORDINATOR_LOST_S = 30.0  # a run whose coordinator is gone this long is stopped (longer than any partition it should ride out)
LOG_LIMIT_BYTES = 16 * 2**20  # an exit report carries at most the last 16 MiB of the process's log
POLL_S = 0.1


@dataclasses.dataclass
class _HostRun:
    run_id: str
    vehicles: tuple[str, ...]
    work_dir: Path
    supervisor: Supervisor
    pids: dict[tuple[str, int], int] = dataclasses.field(default_factory=dict)  # (vehicle, start) -> pid
    unconfirmed: dict[tuple[str, int], tuple[float, Exited]] = dataclasses.field(default_factory=dict)  # exit reports not yet seen
    reported: set[tuple[str, int]] = dataclasses.field(default_factory=set)
    coordinator_lost_at: float | None = None


class HostDaemon:
    def __init__(self, name: str, connect: str, listen: str, work_dir: Path, once: bool = False) -> None:
        self.name = check_host_name(name)
        self.connect, self.listen, self.once = connect, listen, once
        self.work_dir = Path(work_dir)
        self.commands: queue.SimpleQueue[Command | str] = queue.SimpleQueue()  # a str: a bad command's error
        self.coordinator_up = False
        self.run: _HostRun | None = None
        self.session: zenoh.Session | None = None
        self.runs_served = 0

    def log(self, event: str, **fields: Any) -> None:
        print(event_line(event, host=self.name, **fields), flush=True)

    def _on_command(self, sample: zenoh.Sample) -> None:
        try:
            self.commands.put(decode_host_message(sample.payload.to_bytes(), COMMANDS))
        except Exception as error:  # noqa: BLE001 -- a Zenoh callback must not raise (Zenoh swallows it)
            self.commands.put(repr(error))

    def _on_coordinator(self, sample: zenoh.Sample) -> None:
        self.coordinator_up = sample.kind == zenoh.SampleKind.PUT

    def _report(self, message: Report) -> None:
        assert self.session is not None
        self.session.put(report_key(self.name), encode_host_message(message))

    def serve(self) -> int:
        """Serve runs until Ctrl-C or SIGTERM (or, with `once`, until one run is released); 0 when it stopped cleanly."""
        signal.signal(signal.SIGTERM, _interrupt)
        self.work_dir.mkdir(parents=True, exist_ok=True)
        # every kernel an agent may run, loaded (or compiled, once per installation) before the host
        # announces itself: its agents then load them from the cache instead of compiling in their first ticks
        warm_up_started = time.perf_counter()
        compiled.warm_up()
        compiled.mark_loaded_for_children()  # its agents load them side by side (a shared lock)
        self.log("kernels_ready", seconds=round(time.perf_counter() - warm_up_started, 3))
        session = self.session = zenoh.open(router_config(self.listen, [self.connect]))
        try:
            subscribers = [
                session.declare_subscriber(command_key(self.name), self._on_command),
                session.liveliness().declare_subscriber(coordinator_token(self.name), self._on_coordinator, history=True),
            ]
            token = session.liveliness().declare_token(host_token(self.name))
            self.log("host_up", pid=os.getpid(), listen=self.listen, connect=self.connect, work_dir=str(self.work_dir.resolve()))
            try:
                while not (self.once and self.runs_served and self.run is None):
                    try:
                        command = self.commands.get(timeout=POLL_S)
                    except queue.Empty:
                        command = None
                    if isinstance(command, str):
                        self.log("bad_command", error=command)
                    elif command is not None:
                        self._handle(command)
                    self._watch()
            except KeyboardInterrupt:
                self.log("host_interrupted", run_id=self.run.run_id if self.run else None)
            finally:
                if self.run is not None:
                    self._end_run("host stopped")
            token.undeclare()
            for subscriber in subscribers:
                subscriber.undeclare()
        finally:
            session.close()
        self.log("host_down", runs_served=self.runs_served)
        return 0

    def _handle(self, command: Command) -> None:
        run = self.run
        if isinstance(command, Assign):
            if run is not None and run.run_id != command.run_id:
                self._report(HostError(command.run_id, self.name, f"busy with run {run.run_id}"))
                return
            if run is None:
                run = self.run = self._open_run(command)
            self._report(Assigned(run.run_id, self.name, str(run.work_dir.resolve())))
            return
        if run is None or command.run_id != run.run_id:
            if isinstance(command, Release):  # released already (its Released was lost): say so again
                self._report(Released(command.run_id, self.name))
            return
        if isinstance(command, Spawn):
            self._spawn(run, command)
        elif isinstance(command, Signal):
            process = run.supervisor.processes.get(command.vehicle)
            if process is not None and process.popen.poll() is None:
                process.popen.terminate() if command.signal == "terminate" else process.popen.kill()
        elif isinstance(command, ExitSeen):
            run.unconfirmed.pop((command.vehicle, command.start), None)
        elif isinstance(command, Release):
            self._end_run("released")
            self._report(Released(command.run_id, self.name))

    def _open_run(self, command: Assign) -> _HostRun:
        work_dir = self.work_dir / command.run_id
        if work_dir.exists():
            shutil.rmtree(work_dir)  # a run id is used once: what is there is this run's, from an earlier Assign
        (work_dir / "configs").mkdir(parents=True)
        (work_dir / "scenario.npz").write_bytes(command.scenario_npz)
        self.log("run_assigned", run_id=command.run_id, vehicles=command.vehicles, scenario_bytes=len(command.scenario_npz))
        return _HostRun(command.run_id, tuple(command.vehicles), work_dir, Supervisor(work_dir / "logs"))

    def _spawn(self, run: _HostRun, command: Spawn) -> None:
        key = (command.vehicle, command.start)
        if key in run.pids:  # a resent Spawn: answer again, start nothing
            self._report(Spawned(run.run_id, command.vehicle, command.start, run.pids[key]))
            return
        try:
            if command.vehicle not in run.vehicles:
                raise ValueError(f"vehicle {command.vehicle!r} is not assigned to host {self.name!r} ({list(run.vehicles)})")
            config = AgentConfig.from_json(command.config)
            if config.vehicle_id != command.vehicle or config.run_id != run.run_id:
                raise ValueError(f"the config of {command.vehicle!r} is for vehicle {config.vehicle_id!r} of run {config.run_id!r}")
            check_local_files(config)
            local = dataclasses.replace(config, scenario_path=str((run.work_dir / "scenario.npz").resolve()), router_endpoint=self.listen)
            path = run.work_dir / "configs" / f"{command.vehicle}.json"
            local.save(path)
            existing = run.supervisor.processes.get(command.vehicle)
            if existing is None:
                process = run.supervisor.spawn(command.vehicle, "vehicle_agent", path)
            elif existing.starts + 1 == command.start:
                process = run.supervisor.restart(command.vehicle)
            else:
                raise ValueError(f"start {command.start} of {command.vehicle!r} where start {existing.starts + 1} was due")
        except (ValueError, OSError) as error:
            self._report(HostError(run.run_id, self.name, f"cannot start {command.vehicle} on host {self.name!r}: {error}"))
            return
        run.pids[key] = process.pid
        self.log("vehicle_spawned", run_id=run.run_id, vehicle=command.vehicle, start=command.start, pid=process.pid)
        self._report(Spawned(run.run_id, command.vehicle, command.start, process.pid))

    def _watch(self) -> None:
        """Report each exit (again every EXIT_RESEND_S until confirmed); stop a run whose coordinator is gone."""
        run = self.run
        if run is None:
            return
        now = time.monotonic()
        for name, code in run.supervisor.failures().items():
            process = run.supervisor.processes[name]
            key = (name, process.starts)
            if key not in run.reported:
                run.reported.add(key)
                log = _log_tail_bytes(process.log_path)
                run.unconfirmed[key] = (0.0, Exited(run.run_id, name, process.starts, process.pid, int(code), log))
                self.log("vehicle_exited", run_id=run.run_id, vehicle=name, start=process.starts, exit_code=code)
        for key, (sent_at, report) in list(run.unconfirmed.items()):
            if now - sent_at >= EXIT_RESEND_S:
                self._report(report)
                run.unconfirmed[key] = (now, report)
        if self.coordinator_up:
            run.coordinator_lost_at = None
        elif run.coordinator_lost_at is None:
            run.coordinator_lost_at = now
        elif now - run.coordinator_lost_at > COORDINATOR_LOST_S:
            self._end_run(f"coordinator gone for {COORDINATOR_LOST_S:.0f} s")

    def _end_run(self, why: str) -> None:
        run = self.run
        if run is None:
            return
        codes = run.supervisor.close()
        self.log("run_released", run_id=run.run_id, why=why, exit_codes=codes)
        self.run = None
        self.runs_served += 1


def check_local_files(config: AgentConfig) -> None:
    """The files an agent config names besides the scenario (the coordinator's paths, read on this
    host: the same path must hold the same file here); FileNotFoundError or ValueError naming one
    that does not."""
    make_channel(config.link.channel_profile, config.seed)
    load_calibration(config.prediction.kalman_calibration)
    for setting, path in (("perception.replay.path", config.replay_path), ("prediction.checkpoint", config.prediction.checkpoint)):
        if path is not None and not Path(path).is_file():
            raise FileNotFoundError(f"{setting} {path} does not exist here (working directory {Path.cwd()})")


def _log_tail_bytes(path: Path) -> bytes:
    try:
        with open(path, "rb") as log_file:
            log_file.seek(0, os.SEEK_END)
            log_file.seek(max(log_file.tell() - LOG_LIMIT_BYTES, 0))
            return log_file.read()
    except OSError as error:
        return f"(the host could not read the log {path}: {error})\n".encode()


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")
