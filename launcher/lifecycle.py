"""How a run's vehicles lived: the failure policy, the departures of vehicles that died, and a
run's own account of itself read back from its launcher log (for `launch-scenario score`).

A vehicle whose process exits before the run's stop has departed. Under `continue` (the default)
the launcher logs it (`vehicle_died`), takes it out of the lockstep emulation and runs on; the run
ends with metrics for every vehicle, the departed one's scored on the records it sent up to its
death and marked `died`. Under `abort` the launcher stops the fleet at the first departure, scores
what was collected, and exits non-zero. A vehicle stopped at the end of its lifetime
(launcher/lifetimes.py) has not departed: the launcher logs `vehicle_joined` and `vehicle_left`, and
marks it `left`.
"""

from __future__ import annotations

import dataclasses
import enum
import json
from pathlib import Path
from typing import Any


class FailurePolicy(str, enum.Enum):
    """What the launcher does when a vehicle's process dies during the run."""

    CONTINUE = "continue"
    ABORT = "abort"


class RunStatus(str, enum.Enum):
    """How a run ended (metrics.json `status`)."""

    COMPLETE = "complete"  # the scenario ran to its end (departed vehicles are listed, not a failure)
    INTERRUPTED = "interrupted"  # Ctrl-C: the fleet was stopped and what was collected scored
    ABORTED = "aborted"  # --on-failure abort: stopped at the first departure
    UNKNOWN = "unknown"  # rescored from a run whose launcher left no end record (killed itself)


# metrics.json per-vehicle `status`
VEHICLE_FINISHED = "finished"  # its final record arrived: every figure of it is there
VEHICLE_DIED = "died"  # its process died during the run: scored on the records it sent until then
VEHICLE_LEFT = "left"  # its lifetime ended before the run's (launcher/lifetimes.py): stopped, its final record sent
VEHICLE_NO_FINAL_RECORD = "no_final_record"  # rescored run without a final record and no recorded death


@dataclasses.dataclass(frozen=True)
class Departure:
    """A vehicle whose process exited before the run's stop."""

    vehicle: str
    exit_code: int
    after_s: float  # wall seconds after the run started when the launcher saw it
    emulated_gps_ns: int | None  # lockstep: the emulated time then (the earliest cycle start not yet fused); realtime: GPS time
    reason: str  # the agent's own failure message, or its exit code

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class LoggedRun:
    """What a run's launcher log says of it (`logs/launcher.log`, one JSON event per line)."""

    run_id: str
    started_t_wall: float  # when the launcher started it (Unix seconds)
    seed: int
    mode: str
    vehicles: list[str]
    pids: dict[str, int]  # of each process the launcher started (empty from a version that did not log them)
    departures: dict[str, Departure]
    restarts: dict[str, int]  # vehicle -> how often it was started again (--restart)
    status: RunStatus
    timing: dict[str, float]
    evaluation: dict[str, Any]  # the EvaluationConfig fields the run was scored with ({} from an older run)
    lifetimes: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)  # vehicle -> {join_s, leave_s} ({} from an older run)
    left: list[str] = dataclasses.field(default_factory=list)  # vehicles stopped at their leave (vehicle_left events)


def read_launcher_log(run_dir: Path) -> LoggedRun:
    """The run's account of itself; ValueError naming the file when it is missing or has no start."""
    path = Path(run_dir) / "logs" / "launcher.log"
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a run directory: {path} does not exist")
    events: dict[str, dict[str, Any]] = {}
    departures: dict[str, Departure] = {}
    restarts: dict[str, int] = {}
    left: list[str] = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        try:
            event = json.loads(line)
        except ValueError:
            continue  # a line cut short by a crash
        if not isinstance(event, dict) or "event" not in event:
            raise ValueError(f"{path}:{number}: not a launcher event")
        name = event["event"]
        if name == "vehicle_died":
            fields = {field.name: event[field.name] for field in dataclasses.fields(Departure)}
            departures[event["vehicle"]] = Departure(**fields)
        elif name == "vehicle_left":
            left.append(str(event["vehicle"]))
        elif name == "vehicle_restarted":
            restarts[event["vehicle"]] = max(restarts.get(event["vehicle"], 0), int(event["incarnation"]))
        events.setdefault(name, event)
    start = events.get("run_start")
    if start is None:
        raise ValueError(f"{path} has no run_start event: the run never started")
    if "run_end" in events:
        status = RunStatus(events["run_end"].get("status", RunStatus.COMPLETE.value))
    elif "interrupted" in events:
        status = RunStatus.INTERRUPTED
    else:
        status = RunStatus.UNKNOWN
    end = events.get("run_end") or {}
    ready = events.get("all_ready") or {}
    last_t_wall = max(float(e["t_wall"]) for e in events.values())
    timing = {
        "wall_s": float(end.get("wall_s", last_t_wall - float(start["t_wall"]))),
        "sim_s": float(end.get("sim_s", start.get("sim_s", 0.0))),
        "startup_s": float(end.get("startup_s", ready.get("startup_s", 0.0))),
    }
    spawned = events.get("processes_spawned") or {}
    return LoggedRun(
        run_id=str(start["run_id"]),
        started_t_wall=float(start["t_wall"]),
        seed=int(start["seed"]),
        mode=str(start["mode"]),
        vehicles=list(start["vehicles"]),
        pids={name: int(pid) for name, pid in spawned.get("pids", {}).items()},
        departures=departures,
        restarts=restarts,
        status=status,
        timing=timing,
        evaluation=dict(start.get("evaluation", {})),
        lifetimes={name: dict(span) for name, span in start.get("lifetimes", {}).items()},
        left=left,
    )
