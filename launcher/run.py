"""One run of a scenario: router, collector and one process per vehicle, clock, shutdown (scoring: launcher/scoring.py).
With a hosts file some vehicles run on host daemons of other machines (launcher/hosts.py).

Run directory layout:
    scenario.npz            the unified scenario every process replays
    configs/<name>.json     one config per process
    logs/<name>.log         one structured log per process (and launcher.log)
    collected/<v>.rec       the collector's append-only record files
    metrics.json, metrics.md
"""

from __future__ import annotations

import dataclasses
import os
import queue
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from launcher.certificates import FleetCertificates, Revocation, reissued_for_incarnation
from launcher.collector import CollectorConfig
from launcher.emulation import EmulationError, LockstepEmulation
from launcher.evaluation.evaluate import EvaluationConfig
from launcher.fleet import (
    FUSION_OFF,
    FleetSpec,
    check_detectors,
    fleet_vehicles,
    resolve_agent_configs,
    with_channel,
    with_detector,
    with_fusion,
    with_phases,
    with_resolved_phases,
)
from launcher.hosts import HostedSupervisor, HostFailure, HostsSpec, check_listen_endpoint
from launcher.lifecycle import Departure, FailurePolicy, RunStatus
from launcher.lifetimes import Lifetime, lifetime_schedule
from launcher.protocols import protocol_named, with_protocol
from launcher.scenarios import DEFAULT_SCENARIO, resolve_scenario
from launcher.scoring import FinishedRun, IncompleteRun, merge_profile_runs, score_run
from launcher.supervisor import Supervisor
from netem.channel import make_channel
from vehicle_agent import compiled
from vehicle_agent.clock import LocalClock
from vehicle_agent.codec.certificates import Authority
from vehicle_agent.collaboration.layer import warm_up_steps
from vehicle_agent.config import MAX_INCARNATIONS, AgentConfig, RunMode
from vehicle_agent.prediction.kalman_calibration import load_calibration
from vehicle_agent.process import event_line
from vehicle_agent.scenario.model import NS_PER_S, Scenario
from vehicle_agent.schedule import CycleSchedule
from vehicle_agent.transport.keys import COLLECTOR_NAME, RunKeys
from vehicle_agent.transport.messages import (
    Ack,
    AgentEvent,
    Collaborate,
    Failed,
    Finished,
    Start,
    Stop,
    Tick,
    decode_event,
    encode_message,
)
from vehicle_agent.transport.session import SENDER_RATE_CAP_FACTOR, SenderRateCap, free_tcp_port, router_config

SHUTDOWN_GRACE_S = 20.0
SHUTDOWN_PROGRESS_S = 5.0  # past the grace: how long the collector may go without storing a byte
PROCESS_CHECK_S = 0.2  # how often a running loop looks for processes that died
COLLECTOR_RESTARTS = 3  # a collector that dies during the run is started again this many times
REALTIME_START_DELAY_S = 0.5
VEHICLE_LEFT_REASON = "left"  # the Stop a vehicle gets at the end of its lifetime


@dataclasses.dataclass(frozen=True)
class _Liveliness:
    """A process's ready token appeared (ready=True) or went away, as the router saw it."""

    name: str
    ready: bool


@dataclasses.dataclass(frozen=True)
class _BadEvent:
    """A payload on an ack key that is not an agent event."""

    error: str


_LauncherEvent = AgentEvent | _Liveliness | _BadEvent


class RunFailure(RuntimeError):
    """The run could not complete; the message names the process and its log. `metrics`: what
    was scored of the records collected before it failed (None when nothing could be)."""

    def __init__(self, message: str, metrics: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.metrics = metrics


class RunInterrupted(RuntimeError):
    """Ctrl-C stopped the run; `metrics`: what was collected until then, scored (None if the fleet never got going)."""

    def __init__(self, metrics: dict[str, Any] | None) -> None:
        super().__init__("interrupted")
        self.metrics = metrics


@dataclasses.dataclass(frozen=True)
class RunOptions:
    scenario: str = DEFAULT_SCENARIO
    seed: int = 0
    mode: RunMode = RunMode.LOCKSTEP
    out_dir: Path | None = None
    fleet_path: Path | None = None
    fusion_method: str | None = None  # every vehicle's fuser (gp, gp-exact, ivw, none) or "off"; None: the fleet's
    netem_profile: str | None = None  # channel profile for every vehicle (none, paper-delay, paper-delay-drop or a file)
    phases: str | None = None  # every vehicle's cycle phase: "random" (drawn from the seed) or "aligned"; None: the fleet's
    startup_timeout_s: float = 30.0
    tick_timeout_s: float = 30.0
    evaluation: EvaluationConfig = dataclasses.field(default_factory=EvaluationConfig)
    show_progress: bool = True
    on_failure: FailurePolicy = FailurePolicy.CONTINUE  # a vehicle that dies: run on without it, or stop the run
    restarts: int = 0  # realtime: start a vehicle that died again, up to this many times
    hosts_path: Path | None = None  # hosts file (launcher/hosts.py): which vehicles run on which host daemon
    listen: str | None = None  # the run's router endpoint (hosts connect to it); None: a free loopback port
    authority_key_path: Path | None = None  # the run authority's key file (None: derived from the seed)
    revoked_vehicles: tuple[str, ...] = ()  # --revoke: every certificate of these vehicles is refused
    detector: str | None = None  # every vehicle's detector (config.DetectorKind); None: the fleet's
    protocol: str | None = None  # the paper's evaluation protocol "12" or "23" (launcher/protocols.py); None: the fleet's horizons
    # realtime, one host: the router caps what each session puts on the forecast keys (transport/session.py)
    sender_rate_cap: bool = False

    def __post_init__(self) -> None:
        if self.startup_timeout_s <= 0 or self.tick_timeout_s <= 0:
            raise ValueError("startup_timeout_s and tick_timeout_s must be positive")
        if not 0 <= self.restarts < MAX_INCARNATIONS:
            raise ValueError(f"--restart must be in [0, {MAX_INCARNATIONS - 1}], got {self.restarts}")
        if self.protocol is not None:  # the protocol's history is the evaluation's (its horizon, the vehicles')
            protocol = protocol_named(self.protocol)
            evaluation = dataclasses.replace(self.evaluation, min_history_s=protocol.history_s, protocol=protocol.name)
            object.__setattr__(self, "protocol", protocol.name)
            object.__setattr__(self, "evaluation", evaluation)
        if self.restarts and self.mode is not RunMode.REALTIME:
            raise ValueError(
                "--restart needs --mode realtime: in lockstep a vehicle that dies leaves the emulation, "
                "and a new process cannot rejoin it yet"
            )


def sender_rate_cap(options: RunOptions, configs: Sequence[AgentConfig], keys: RunKeys, with_hosts: bool) -> SenderRateCap | None:
    """The router's per-session cap on the forecast keys (SENDER_RATE_CAP_FACTOR x the fleet's
    highest broadcast rate): realtime on one host only. In lockstep the wall-clock rate of a
    vehicle's packets is the machine's speed, not its broadcast rate; with hosts, a host's router
    is one session carrying all its vehicles' packets."""
    if not options.sender_rate_cap or options.mode is not RunMode.REALTIME or with_hosts or not configs:
        return None
    highest_hz = max(config.link.broadcast_rate_hz for config in configs)
    return SenderRateCap(f"{keys.root}/pred/**", SENDER_RATE_CAP_FACTOR * highest_hz)


def default_run_dir(options: RunOptions) -> Path:
    slug = options.scenario.replace(":", "_").replace("/", "_").strip("_")[-40:]
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{stamp}_{slug}_seed{options.seed}_{options.mode.value}"
    candidate, n = base, 1
    while candidate.exists():  # two runs started within the same second
        candidate, n = base.with_name(f"{base.name}-{n}"), n + 1
    return candidate


class _Launcher:
    def __init__(self, options: RunOptions, console: Console) -> None:
        self.options = options
        self.console = console
        self.run_dir = Path(options.out_dir) if options.out_dir else default_run_dir(options)
        if self.run_dir.exists() and any(self.run_dir.iterdir()):
            # Appending to another run's records would mix two runs in one evaluation.
            raise ValueError(f"run directory {self.run_dir} is not empty; choose another --out or remove it")
        self.run_id = f"r{os.getpid()}x{time.time_ns() % 10**12}"
        self.keys = RunKeys(self.run_id)
        self.messages: queue.SimpleQueue[_LauncherEvent] = queue.SimpleQueue()
        self.ready: set[str] = set()
        self.last_sequences: dict[str, int] = {}  # latest acknowledged broadcast sequence per vehicle
        self.departures: dict[str, Departure] = {}  # vehicles whose process died during the run
        self.failure_messages: dict[str, str] = {}  # what an agent said when it failed (its Failed event)
        self.abort: str | None = None  # --on-failure abort: why the run stops early
        self.fleet_ready = False  # every process came up: from then on a vehicle's death is a departure
        self.rejoining: dict[str, float] = {}  # restarted vehicles not yet up (perf_counter of the restart)
        self.start_message: Start | None = None  # realtime: what a restarted vehicle is told when it is up
        self.configs: dict[str, AgentConfig] = {}
        self.lifetimes: dict[str, Lifetime] = {}  # when each vehicle joins and leaves (launcher/lifetimes.py)
        self.left: dict[str, dict[str, Any]] = {}  # vehicles whose lifetime ended: their vehicle_left event
        self._scenario: Scenario | None = None  # realtime: the scenario being run (a restarted vehicle's lifetime)
        self.certificates: FleetCertificates | None = None  # the run's authority, once the inputs are read
        self._router: zenoh.Session | None = None
        self.emulated_ns: int | None = None  # how far the run got in GPS time (the emulation's, or realtime's clock)
        self._started = time.perf_counter()
        self._log_file: Any = None  # opened once the inputs are valid, so bad input leaves no run dir

    def _open_run_dir(self) -> None:
        for sub in ("configs", "logs"):
            (self.run_dir / sub).mkdir(parents=True, exist_ok=True)
        self._log_file = open(self.run_dir / "logs" / "launcher.log", "a")  # noqa: SIM115 -- open for the whole run, closed in run()

    def log(self, event: str, **fields: Any) -> None:
        if self._log_file is None:
            return
        self._log_file.write(event_line(event, **fields) + "\n")
        self._log_file.flush()

    # Zenoh callbacks: enqueue only.
    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            self.messages.put(decode_event(sample.payload.to_bytes()))
        except Exception as error:  # noqa: BLE001 -- a Zenoh callback must not raise (Zenoh swallows it)
            self.messages.put(_BadEvent(repr(error)))

    def _on_ready(self, sample: zenoh.Sample) -> None:
        self.messages.put(_Liveliness(RunKeys.last_segment(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def run(self) -> dict[str, Any]:
        try:
            try:
                return self._run()
            except HostFailure as error:  # a host did not join, or did not answer a start
                raise RunFailure(str(error)) from error
        except RunFailure as error:
            self.log("run_failed", error=str(error))
            raise
        finally:
            if self._log_file is not None:
                self._log_file.close()

    def _sender_cap(self, configs: Sequence[AgentConfig], hosts: HostsSpec | None) -> SenderRateCap | None:
        cap = sender_rate_cap(self.options, configs, self.keys, with_hosts=hosts is not None)
        if cap is not None:
            self.log("sender_rate_cap", key_expr=cap.key_expr, rate_hz=cap.rate_hz)
        return cap

    def _run(self) -> dict[str, Any]:
        started = time.perf_counter()
        options = self.options
        fleet = FleetSpec.load(options.fleet_path) if options.fleet_path else None  # a bad fleet file fails before the data loads
        hosts = HostsSpec.load(options.hosts_path) if options.hosts_path else None
        scenario = resolve_scenario(options.scenario, options.seed)
        scenario_path = self.run_dir / "scenario.npz"
        vehicles = fleet_vehicles(fleet, scenario)
        self.certificates = self._fleet_certificates(fleet, scenario)
        endpoint = check_listen_endpoint(options.listen) if options.listen else f"tcp/127.0.0.1:{free_tcp_port()}"
        configs = resolve_agent_configs(
            vehicles,
            run_id=self.run_id,
            scenario_path=scenario_path.resolve(),
            router_endpoint=endpoint,
            mode=options.mode.value,
            seed=options.seed,
            certificates=self.certificates,
        )
        if options.fusion_method is not None:
            configs = with_fusion(configs, options.fusion_method)
        if options.netem_profile is not None:
            configs = with_channel(configs, options.netem_profile)
        if options.phases is not None:
            configs = with_phases(configs, options.phases)
        if options.detector is not None:
            configs = with_detector(configs, options.detector)
        if options.protocol is not None:
            configs = with_protocol(configs, protocol_named(options.protocol))
        check_detectors(configs, scenario)  # a detector the scenario cannot serve fails before any process starts
        configs = with_resolved_phases(configs)  # each config file then states the phase its vehicle runs at
        # Every channel model of the run (--netem or the fleet file's), built once: a bad profile
        # fails here, before any process starts.
        channels = {profile: make_channel(profile, options.seed) for profile in sorted({c.link.channel_profile for c in configs})}
        for setting in sorted({c.prediction.kalman_calibration for c in configs}):  # a bad calibration file fails here too
            load_calibration(setting)
        if hosts is not None:
            hosts.check([c.vehicle_id for c in configs])
        self._open_run_dir()
        scenario.save(scenario_path)
        vehicle_ids = [c.vehicle_id for c in configs]
        self.lifetimes = {vehicle.vehicle_id: vehicle.lifetime for vehicle in vehicles}
        # realtime: a late joiner's process starts at its join (lockstep: at launch, held by the emulation)
        late = {name for name, lifetime in self.lifetimes.items() if lifetime.joins_late} if options.mode is RunMode.REALTIME else set()
        self.log(
            "run_start",
            pid=os.getpid(),
            run_id=self.run_id,
            scenario=scenario.name,
            seed=options.seed,
            mode=options.mode.value,
            router=endpoint,
            vehicles=vehicle_ids,
            sim_s=scenario.n_frames * scenario.dt_s,
            evaluation=dataclasses.asdict(options.evaluation),
            on_failure=options.on_failure.value,
            lifetimes={name: lifetime.to_json(scenario) for name, lifetime in self.lifetimes.items()},
        )

        # every kernel the fleet will run, loaded here (or compiled, once per installation) before
        # any agent starts: agents then load them from the on-disk cache instead of compiling in
        # parallel on the same cores inside their first ticks
        steps = {"codec"} | {step for c in configs if c.fusion.enabled and c.peers for step in warm_up_steps(c.fusion.method)}
        warm_up_started = time.perf_counter()
        with self.console.status("loading the compiled kernels (the first run after an installation compiles them: about a minute)"):
            compiled.warm_up(sorted(steps))
        compiled.mark_loaded_for_children()  # the agents load them side by side (a shared lock)
        self.log(
            "kernels_ready",
            steps=sorted(steps),
            seconds=round(time.perf_counter() - warm_up_started, 3),
            cache=os.environ.get("NUMBA_CACHE_DIR"),
        )
        supervisor = Supervisor(self.run_dir / "logs") if hosts is None else HostedSupervisor(self.run_dir / "logs", hosts)
        router = self._router = zenoh.open(router_config(endpoint, sender_cap=self._sender_cap(configs, hosts)))
        self.configs = {config.vehicle_id: config for config in configs}
        status = RunStatus.COMPLETE
        startup_s = float("nan")
        try:
            if isinstance(supervisor, HostedSupervisor):  # every host up and given its part before any process starts
                supervisor.connect(router, self.run_id, scenario_path.read_bytes(), options.startup_timeout_s, self.log)
            subscribers = [
                router.declare_subscriber(self.keys.ack_all, self._on_ack),
                router.liveliness().declare_subscriber(self.keys.ready_all, self._on_ready, history=True),
            ]
            clock = router.declare_publisher(self.keys.clock, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
            collector_config = CollectorConfig(self.run_id, endpoint, tuple(vehicle_ids), str((self.run_dir / "collected").resolve()))
            collector_path = self.run_dir / "configs" / f"{COLLECTOR_NAME}.json"
            collector_config.save(collector_path)
            supervisor.spawn(COLLECTOR_NAME, "launcher.collector", collector_path)
            for config in configs:
                path = self.run_dir / "configs" / f"{config.vehicle_id}.json"
                config.save(path)
                if config.vehicle_id not in late:
                    supervisor.spawn(config.vehicle_id, "vehicle_agent", path)
            self.log("processes_spawned", pids={name: process.pid for name, process in supervisor.processes.items()})
            reason = "end_of_run"
            try:
                try:
                    self._wait_ready({*(set(vehicle_ids) - late), COLLECTOR_NAME}, supervisor)
                except KeyboardInterrupt:
                    self.log("interrupted", during="start-up")
                    raise RunInterrupted(None) from None
                startup_s = time.perf_counter() - started
                self.fleet_ready = True
                self.log("all_ready", startup_s=startup_s)
                if options.restarts or late:
                    supervisor.start_standby("vehicle_agent")  # imported ahead of need: a restart or a join is up sooner
                try:
                    if options.mode is RunMode.LOCKSTEP:
                        self._drive_lockstep(router, scenario, configs, supervisor)
                    else:
                        self._drive_realtime(clock, scenario, vehicle_ids, supervisor)
                except KeyboardInterrupt:
                    status, reason = RunStatus.INTERRUPTED, "interrupted"
                    self.log("interrupted", during="run", emulated_gps_ns=self.emulated_ns)
                    self.console.print("interrupted: stopping the fleet and scoring what was collected", markup=False, highlight=False)
                if self.abort is not None:
                    status, reason = RunStatus.ABORTED, "vehicle_failed"
            finally:
                # Stop is idempotent and reaches every process still listening. Announcing the last
                # sequences lets receivers count every packet before they report; the departed
                # vehicles are named so that the collector waits for no final record of theirs.
                clock.put(encode_message(Stop(reason, self.last_sequences, sorted(self.departures))))
            codes = self._wait_exits(supervisor)
            failed = {name: code for name, code in codes.items() if code != 0 and name not in self.departures}
            if failed:
                raise RunFailure(self._describe_exits(failed, supervisor, "did not exit cleanly"))
            for subscriber in subscribers:
                subscriber.undeclare()
        finally:
            final_codes = supervisor.close()
            router.close()
            self.log("processes_reaped", exit_codes=final_codes)
        wall_s = time.perf_counter() - started
        first_ns, last_ns = int(scenario.timestamps_ns[0]), int(scenario.timestamps_ns[-1])
        reached_ns = last_ns if status is RunStatus.COMPLETE or self.emulated_ns is None else min(self.emulated_ns, last_ns)
        sim_s = scenario.n_frames * scenario.dt_s if status is RunStatus.COMPLETE else max(reached_ns - first_ns, 0) / NS_PER_S
        timing = {"wall_s": wall_s, "sim_s": sim_s, "startup_s": startup_s}
        params = next(iter(channels.values())).params if len(channels) == 1 and "none" not in channels else None  # one model: check it
        run = FinishedRun(
            self.run_dir,
            scenario,
            configs,
            {name: process.pid for name, process in supervisor.processes.items()},
            options.seed,
            options.mode,
            timing,
            status=status,
            departures=dict(self.departures),
            # a vehicle's restarts: its processes after the first (the supervisor counts the starts)
            restarts={name: p.starts - 1 for name, p in supervisor.processes.items() if name != COLLECTOR_NAME and p.starts > 1},
            lifetimes={name: lifetime.to_json(scenario) for name, lifetime in self.lifetimes.items()},
            left=frozenset(self.left),
        )
        try:
            metrics = score_run(run, options.evaluation, params)
        except IncompleteRun as error:
            raise RunFailure(str(error)) from error
        self.log("run_end", status=status.value, **timing)
        if status is RunStatus.INTERRUPTED:
            raise RunInterrupted(metrics)
        if self.abort is not None:
            raise RunFailure(self.abort, metrics)
        return metrics

    def _wait_exits(self, supervisor: Supervisor) -> dict[str, int | None]:
        """After the stop: until every process exits by itself, SHUTDOWN_GRACE_S, and longer while
        the collector is still storing records (its files grow): a collector working through the
        backlog of a saturated realtime fleet is not killed with part of it unstored. The exit
        codes (None: still running)."""
        deadline = time.monotonic() + SHUTDOWN_GRACE_S
        stored = _stored_bytes(self.run_dir / "collected")
        while True:
            codes = supervisor.wait_all(min(1.0, max(deadline - time.monotonic(), 0.0)))
            if (now_stored := _stored_bytes(self.run_dir / "collected")) > stored:
                stored = now_stored
                deadline = max(deadline, time.monotonic() + SHUTDOWN_PROGRESS_S)
            if all(code is not None for code in codes.values()) or time.monotonic() >= deadline:
                return codes

    def _wait_ready(self, names: set[str], supervisor: Supervisor) -> None:
        """Until every process of `names` is ready. A large fleet on few cores comes up one process
        after another for longer than startup_timeout_s: the timeout counts from the last process
        that came up, so only a fleet in which none has come up for that long fails."""
        timeout_s = self.options.startup_timeout_s
        deadline = time.monotonic() + timeout_s
        up = 0
        while not names <= self.ready:
            self._check_processes(supervisor)
            if (now_up := len(names & self.ready)) > up:
                up, deadline = now_up, time.monotonic() + timeout_s
            if time.monotonic() > deadline:
                missing = sorted(names - self.ready)
                raise RunFailure(
                    f"{missing} did not come up within {timeout_s:g} s (of the last process that did); see {self.run_dir / 'logs'}"
                )
            self._handle(self._next_message(0.1))

    def _next_message(self, timeout_s: float) -> _LauncherEvent | None:
        try:
            return self.messages.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def _handle(self, message: _LauncherEvent | None) -> Ack | Finished | None:
        """Book-keep lifecycle messages; return tick-level ones to the caller."""
        if isinstance(message, _Liveliness):
            if message.ready:
                self.ready.add(message.name)
            else:
                self.ready.discard(message.name)
            return None
        if isinstance(message, Failed):
            # its process exits next; _check_processes books the departure with this message
            self.failure_messages[message.vehicle] = message.message
            self.log("vehicle_failed", vehicle=message.vehicle, message=message.message)
            return None
        if isinstance(message, _BadEvent):
            self.log("bad_ack", error=message.error)
            return None
        return message

    def _check_processes(self, supervisor: Supervisor) -> list[str]:
        """The vehicles whose process exited since the last check (booked as departures); an exit of
        the collector, or any exit before the fleet was ready, fails the run."""
        exited = {name: code for name, code in supervisor.failures().items() if name not in self.departures}
        exited = {name: code for name, code in exited.items() if not (name in self.left and code == 0)}  # stopped at its leave
        if not exited:
            return []
        if COLLECTOR_NAME in exited and self.fleet_ready and supervisor.processes[COLLECTOR_NAME].starts <= COLLECTOR_RESTARTS:
            # the agents keep their records until the collector confirms them: a new one loses nothing
            tail = supervisor.log_tail(COLLECTOR_NAME)
            restarted = supervisor.restart(COLLECTOR_NAME)
            self.log("collector_restarted", exit_code=exited.pop(COLLECTOR_NAME), pid=restarted.pid, start=restarted.starts)
            self.console.print(f"the collector died ({tail.splitlines()[-1] if tail else 'no log'}); restarted it", markup=False)
            if not exited:
                return []
        if COLLECTOR_NAME in exited or self.abort is not None or not self.fleet_ready:
            raise RunFailure(self._describe_exits(exited, supervisor, "exited during the run"))
        for name, code in sorted(exited.items()):
            if supervisor.processes[name].starts <= self.options.restarts and self.options.on_failure is FailurePolicy.CONTINUE:
                self._restart_vehicle(name, int(code), supervisor)
                continue
            message = self.failure_messages.get(name, f"exit code {code}")
            departure = Departure(name, int(code), round(time.perf_counter() - self._started, 3), self.emulated_ns, message)
            self.departures[name] = departure
            self.log("vehicle_died", **departure.to_json())
            tail = supervisor.log_tail(name).replace("\n", " | ")
            self.console.print(f"{name} died ({message}); log {supervisor.processes[name].log_path}: {tail}", markup=False, highlight=False)
        departed = sorted(name for name in exited if name in self.departures)
        if departed and self.options.on_failure is FailurePolicy.ABORT:
            self.abort = f"{', '.join(departed)} died during the run (--on-failure abort): " + "; ".join(
                f"{name}: {self.departures[name].reason}" for name in departed
            )
        return departed

    def _restart_vehicle(self, name: str, code: int, supervisor: Supervisor) -> None:
        """Start a dead vehicle again (realtime): a new process of the next incarnation, told the
        run's Start once it is up (_rejoin_ready); its peers take its fresh sequence space."""
        incarnation = supervisor.processes[name].starts  # the n-th start is incarnation n - 1
        config = dataclasses.replace(self.configs[name], incarnation=incarnation)
        if self.certificates is not None:  # a new life: a new key, certified for its incarnation
            config = reissued_for_incarnation(config, self.certificates.authority)
        self.configs[name] = config
        config.save(self.run_dir / "configs" / f"{name}.json")
        self.ready.discard(name)
        standbys_used = supervisor.standbys_used
        process = supervisor.restart(name)
        self.rejoining[name] = time.perf_counter()
        from_standby = supervisor.standbys_used > standbys_used
        supervisor.start_standby("vehicle_agent")  # for the next restart
        message = self.failure_messages.pop(name, f"exit code {code}")
        fields = {"exit_code": code, "reason": message, "incarnation": incarnation, "pid": process.pid, "standby": from_standby}
        self.log("vehicle_restarted", vehicle=name, **fields)
        self.console.print(f"{name} died ({message}); restarted it (restart {incarnation} of {self.options.restarts})", markup=False)

    def _lifetime(self, name: str) -> Lifetime:
        return self.lifetimes.get(name, Lifetime())

    def _lifetime_start(self, name: str, scenario: Scenario) -> Start:
        """Realtime: the run's Start as one vehicle is told it, over its lifetime only (the same
        wall-to-GPS mapping; a late joiner begins at its first slot still ahead)."""
        start = self.start_message
        if start is None:
            raise RunFailure("a vehicle's start was asked for before the run started")
        lifetime = self._lifetime(name)
        gps_start_ns = lifetime.join_gps_ns(scenario)
        leave_ns = lifetime.leave_gps_ns(scenario)
        gps_end_ns = start.gps_end_ns if leave_ns is None else leave_ns - 1  # cycles captured before the leave
        return Start(start.wall_start_ns + gps_start_ns - start.gps_start_ns, gps_start_ns, gps_end_ns)

    def _book_joined(self, name: str, scenario: Scenario, **fields: Any) -> None:
        lifetime = self._lifetime(name)
        self.log(
            "vehicle_joined",
            vehicle=name,
            join_s=lifetime.join_s,
            emulated_gps_ns=self.emulated_ns,
            after_s=round(time.perf_counter() - self._started, 3),
            **fields,
        )

    def _book_left(self, name: str, scenario: Scenario) -> None:
        lifetime = self._lifetime(name)
        event = {
            "vehicle": name,
            "leave_s": lifetime.leave_s,
            "emulated_gps_ns": self.emulated_ns,
            "after_s": round(time.perf_counter() - self._started, 3),
        }
        self.left[name] = event
        self.log("vehicle_left", **event)

    def _fleet_certificates(self, fleet: FleetSpec | None, scenario: Scenario) -> FleetCertificates:
        """The run's authority (the user's key file, or the seed's), valid over the scenario, and
        the revocation list (the fleet file's and --revoke)."""
        options = self.options
        path = options.authority_key_path
        authority = Authority.from_key_file(path) if path is not None else Authority.from_seed(options.seed)
        revocation = (fleet.revocation if fleet is not None else Revocation()).with_vehicles(options.revoked_vehicles)
        return FleetCertificates.for_scenario(scenario, authority, revocation)

    def _rejoin_ready(self) -> None:
        """Tell each restarted vehicle that is up again the run's Start, on its own tick key."""
        for name in [n for n in self.rejoining if n in self.ready]:
            restarted_at = self.rejoining.pop(name)
            if self.start_message is not None and self._router is not None:
                start = self.start_message if self._scenario is None else self._lifetime_start(name, self._scenario)  # its own lifetime
                self._router.put(self.keys.tick(name), encode_message(start))
            self.log("vehicle_rejoined", vehicle=name, seconds=round(time.perf_counter() - restarted_at, 3))

    def _describe_exits(self, exits: Mapping[str, int | None], supervisor: Supervisor, what: str) -> str:
        parts = [
            f"{name} (exit {code}, log {supervisor.processes[name].log_path}):\n{supervisor.log_tail(name)}" for name, code in exits.items()
        ]
        return f"{', '.join(exits)} {what}:\n" + "\n".join(parts)

    def _progress(self, label: str, count_format: str) -> Progress:
        return progress_bar(label, count_format, self.console, self.options.show_progress)

    def _drive_lockstep(
        self, router: zenoh.Session, scenario: Scenario, configs: list[AgentConfig], supervisor: Supervisor
    ) -> dict[str, CycleSchedule]:
        """Run the event-time emulation (launcher/emulation.py) to its end; returns the timelines."""
        schedules = {
            c.vehicle_id: lifetime_schedule(vehicle_schedule(c, scenario), self._lifetime(c.vehicle_id), scenario, c.vehicle_id)
            for c in configs
        }
        joining = sorted(name for name in schedules if self._lifetime(name).joins_late)
        leaving = {name for name in schedules if self._lifetime(name).leaves_early}
        emulation = LockstepEmulation(schedules, joining)
        publishers = {
            vehicle: router.declare_publisher(self.keys.tick(vehicle), congestion_control=zenoh.CongestionControl.BLOCK, express=True)
            for vehicle in schedules
        }
        loop_started = time.perf_counter()
        first_ns, last_ns = int(scenario.timestamps_ns[0]), int(scenario.timestamps_ns[-1])
        try:
            with self._progress("lockstep", "{task.completed:.1f}/{task.total:.1f} s") as progress:
                task = progress.add_task("time", total=(last_ns - first_ns) / NS_PER_S)
                steps: list[tuple[str, Tick | Collaborate]] = list(emulation.first_steps())
                deadline = time.monotonic() + self.options.tick_timeout_s
                next_check = time.monotonic() + PROCESS_CHECK_S
                self.emulated_ns = first_ns
                while True:
                    for vehicle in emulation.pop_joined():
                        self._book_joined(vehicle, scenario)
                    for vehicle, step in steps:
                        publishers[vehicle].put(encode_message(step))
                    steps = []
                    if emulation.done or self.abort is not None:
                        break
                    message = self._handle(self._next_message(0.2))
                    try:
                        if isinstance(message, Ack):
                            steps = emulation.acknowledge(message)
                            self.last_sequences = emulation.last_sequences
                            deadline = time.monotonic() + self.options.tick_timeout_s
                            if message.vehicle in leaving and emulation.is_complete(message.vehicle):
                                emulation.leave(message.vehicle)  # its lifetime is over: stop its process
                                stop = Stop(VEHICLE_LEFT_REASON, emulation.last_sequences, sorted(self.departures))
                                publishers[message.vehicle].put(encode_message(stop))
                                self._book_left(message.vehicle, scenario)
                        if message is None or time.monotonic() > next_check:
                            # a dead vehicle acknowledges nothing more: the emulation runs on without it
                            for vehicle in self._check_processes(supervisor):
                                steps += emulation.remove(vehicle)
                            next_check = time.monotonic() + PROCESS_CHECK_S
                    except EmulationError as error:
                        raise RunFailure(f"lockstep: {error}") from error
                    now_ns = emulation.emulated_time_ns()
                    self.emulated_ns = now_ns if now_ns is not None else last_ns
                    progress.update(task, completed=(self.emulated_ns - first_ns) / NS_PER_S)
                    if message is None and not steps and time.monotonic() > deadline:
                        waited_s = self.options.tick_timeout_s
                        raise RunFailure(f"lockstep: no acknowledgement within {waited_s:.0f} s ({emulation.in_flight} steps outstanding)")
        finally:
            for publisher in publishers.values():
                publisher.undeclare()
        elapsed_s = time.perf_counter() - loop_started
        self.log("lockstep_done", steps=emulation.steps_done, step_ms_mean=elapsed_s / max(emulation.steps_done, 1) * 1e3)
        return schedules

    def _drive_realtime(self, clock: zenoh.Publisher, scenario: Scenario, vehicle_ids: list[str], supervisor: Supervisor) -> None:
        wall_start_ns = time.time_ns() + int(REALTIME_START_DELAY_S * NS_PER_S)
        gps_start_ns = int(scenario.timestamps_ns[0])
        gps_end_ns = int(scenario.timestamps_ns[-1])
        self.start_message = Start(wall_start_ns, gps_start_ns, gps_end_ns)
        self._scenario = scenario
        lifetimes = {name: self._lifetime(name) for name in vehicle_ids}
        if all(lifetime.whole_run for lifetime in lifetimes.values()):
            clock.put(encode_message(self.start_message))
        else:  # each vehicle told its own lifetime, on its own tick key
            for name in vehicle_ids:
                if name in supervisor.processes and self._router is not None:
                    self._router.put(self.keys.tick(name), encode_message(self._lifetime_start(name, scenario)))
        self.log("realtime_start", wall_start_ns=wall_start_ns, gps_start_ns=gps_start_ns, gps_end_ns=gps_end_ns)
        # late joiners: their process starts at their join, on the wall clock
        joins_wall_ns = {name: wall_start_ns + lt.join_gps_ns(scenario) - gps_start_ns for name, lt in lifetimes.items() if lt.joins_late}
        joining: dict[str, int] = {}  # started, not yet ready: their join's wall time
        duration_s = (gps_end_ns - gps_start_ns) / NS_PER_S
        deadline = time.monotonic() + REALTIME_START_DELAY_S + duration_s + self.options.tick_timeout_s
        pending = set(vehicle_ids)
        with self._progress("realtime", "{task.completed:.1f}/{task.total:.1f} s") as progress:
            task = progress.add_task("time", total=duration_s)
            while pending and self.abort is None:
                message = self._handle(self._next_message(0.1))
                self.emulated_ns = gps_start_ns + max(time.time_ns() - wall_start_ns, 0)
                for name in [n for n, join_wall_ns in sorted(joins_wall_ns.items()) if time.time_ns() >= join_wall_ns]:
                    standbys_used = supervisor.standbys_used
                    process = supervisor.spawn(name, "vehicle_agent", self.run_dir / "configs" / f"{name}.json", use_standby=True)
                    joining[name] = joins_wall_ns.pop(name)
                    self.log("vehicle_starting", vehicle=name, pid=process.pid, standby=supervisor.standbys_used > standbys_used)
                    if joins_wall_ns or self.options.restarts:
                        supervisor.start_standby("vehicle_agent")  # for the next joiner
                for name in [n for n in sorted(joining) if n in self.ready]:
                    if self._router is not None:
                        self._router.put(self.keys.tick(name), encode_message(self._lifetime_start(name, scenario)))
                    ready_after_join_s = round((time.time_ns() - joining.pop(name)) / NS_PER_S, 3)  # its start-up, in the run
                    self._book_joined(name, scenario, pid=supervisor.processes[name].pid, ready_after_join_s=ready_after_join_s)
                if isinstance(message, Finished):
                    pending.discard(message.vehicle)
                    self.last_sequences[message.vehicle] = message.last_seq
                    self.log("vehicle_finished", vehicle=message.vehicle, missed_frames=message.missed_frames)
                    if self._lifetime(message.vehicle).leaves_early and self._router is not None:
                        stop = Stop(VEHICLE_LEFT_REASON, dict(self.last_sequences), sorted(self.departures))
                        self._router.put(self.keys.tick(message.vehicle), encode_message(stop))
                        self._book_left(message.vehicle, scenario)
                pending -= set(self._check_processes(supervisor))
                self._rejoin_ready()
                if time.monotonic() > deadline:
                    raise RunFailure(
                        f"realtime run: {sorted(pending)} did not finish within {duration_s + self.options.tick_timeout_s:.0f} s"
                    )
                progress.update(task, completed=min(max((time.time_ns() - wall_start_ns) / NS_PER_S, 0.0), duration_s))


def _stored_bytes(directory: Path) -> int:
    """The bytes of the files in `directory` (0 where it is not there): the collector's progress."""
    try:
        return sum(entry.stat().st_size for entry in directory.iterdir() if entry.is_file())
    except OSError:
        return 0


def vehicle_schedule(config: AgentConfig, scenario: Scenario) -> CycleSchedule:
    """The vehicle's emulated timeline over the scenario, from its clock, phase and latency model."""
    clock = LocalClock(config.clock, int(scenario.timestamps_ns[0]), config.seed, config.vehicle_id)
    return CycleSchedule.build(config, clock, scenario.timestamps_ns)


def run_scenario(options: RunOptions, console: Console | None = None) -> dict[str, Any]:
    """Run one scenario end to end and return its metrics (also written to the run directory)."""
    return _Launcher(options, console or Console(stderr=True)).run()


def progress_bar(label: str, count_format: str, console: Console, show: bool) -> Progress:
    """The project's one progress bar: label, bar, `count_format` (rich task fields), elapsed time;
    it vanishes when done and draws nothing unless `show`."""
    columns = (TextColumn(label), BarColumn(), TextColumn(count_format), TimeElapsedColumn())
    return Progress(*columns, console=console, transient=True, disable=not show)


def run_netem_comparison(options: RunOptions, profiles: list[str], console: Console | None = None) -> dict[str, Any]:
    """Run the same scenario and seed once per channel profile and merge the fused settings (paper Table 6).

    Each run goes to `<run dir>/<profile>/`; the merged metrics.json in `<run dir>` has, per
    vehicle, the first run's entry (its packets and runtimes) with every other run's fused setting
    added under its Table 6 name (`fusion_delay`, `fusion_delay_drop`, or `fusion@<profile>`), and
    `runs` naming each run's directory. Fusion must be on: the comparison is about fused forecasts.
    """
    if len(set(profiles)) != len(profiles):
        raise ValueError(f"--netem lists a profile twice: {profiles}")
    if options.fusion_method == FUSION_OFF:
        raise ValueError("comparing channel profiles needs fusion: drop --fusion off")
    names = {profile: make_channel(profile, options.seed).name for profile in profiles}  # a bad profile fails before any run
    base = Path(options.out_dir) if options.out_dir else default_run_dir(options)
    if base.exists() and any(base.iterdir()):
        raise ValueError(f"run directory {base} is not empty; choose another --out or remove it")
    console = console or Console(stderr=True)
    runs: dict[str, dict[str, Any]] = {}
    for profile in profiles:
        sub = base / _profile_slug(profile)
        console.print(f"channel profile {profile}: {sub}", markup=False, highlight=False)
        runs[profile] = run_scenario(dataclasses.replace(options, netem_profile=profile, out_dir=sub), console)
    return merge_profile_runs(runs, profiles, base, names)


def _profile_slug(profile: str) -> str:
    name = Path(profile).stem  # a profile file's name; the builtin names are their own stems
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name) or "profile"
