"""The messages between a run's coordinator (`launch-scenario run --hosts`) and its host daemons
(`launch-scenario host`), and their keys. The protocol, in order:

    host         liveliness token  v2v/hosts/<host>              the daemon is up, its subscriber declared
    coordinator  liveliness token  v2v/hosts/<host>/coordinator  while a run uses the host
    coordinator  -> host  Assign   on v2v/hosts/<host>/command   run id, the vehicles, the scenario's bytes
    host -> coordinator   Assigned on v2v/hosts/<host>/report    (or HostError: busy, bad scenario)
    coordinator  -> host  Spawn    vehicle, its n-th start, its full agent config (JSON)
    host -> coordinator   Spawned  its pid (a Spawn seen twice is answered again, never started twice)
    coordinator  -> host  Signal   terminate or kill one vehicle's process
    host -> coordinator   Exited   exit code and the process's whole log, resent each
                                   EXIT_RESEND_S until an ExitSeen confirms it (a partition loses none)
    coordinator  -> host  Release  the run is over: the host kills what is left and answers Released

Every message is a frozen dataclass with a KIND tag, encoded like the run's other messages
(vehicle_agent/transport/messages.py `MessageCodec`): the tag and JSON fields in one record's
header, byte fields as one uint8 array each. `decode_host_message` names what is wrong with a
payload that is not one.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, ClassVar

from vehicle_agent.transport.messages import MessageCodec

HOSTS_ROOT = "v2v/hosts"
EXIT_RESEND_S = 1.0  # a host repeats an unconfirmed exit report this often


def host_token(host: str) -> str:
    return f"{HOSTS_ROOT}/{host}"


HOST_TOKENS = f"{HOSTS_ROOT}/*"


def command_key(host: str) -> str:
    return f"{HOSTS_ROOT}/{host}/command"


def report_key(host: str) -> str:
    return f"{HOSTS_ROOT}/{host}/report"


REPORTS = f"{HOSTS_ROOT}/*/report"


def coordinator_token(host: str) -> str:
    return f"{HOSTS_ROOT}/{host}/coordinator"


def check_host_name(name: str) -> str:
    if not name or any(ch in name for ch in "/*$?# "):
        raise ValueError(f"host name must be a non-empty name without '/', '*', '$', '?', '#' or spaces, got {name!r}")
    return name


# --- coordinator -> host -------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Assign:
    KIND: ClassVar[str] = "assign"
    run_id: str
    vehicles: list[str]
    scenario_npz: bytes  # the run's scenario file, as the coordinator wrote it


@dataclasses.dataclass(frozen=True)
class Spawn:
    KIND: ClassVar[str] = "spawn"
    run_id: str
    vehicle: str
    start: int  # 1: its first process, n: its (n-1)-th restart
    config: dict[str, Any]  # AgentConfig.to_json(); the host points scenario_path and router_endpoint at its own


@dataclasses.dataclass(frozen=True)
class Signal:
    KIND: ClassVar[str] = "signal"
    run_id: str
    vehicle: str
    signal: str  # "terminate" (SIGTERM) or "kill" (SIGKILL)


@dataclasses.dataclass(frozen=True)
class ExitSeen:
    KIND: ClassVar[str] = "exit_seen"
    run_id: str
    vehicle: str
    start: int


@dataclasses.dataclass(frozen=True)
class Release:
    KIND: ClassVar[str] = "release"
    run_id: str


# --- host -> coordinator -------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Assigned:
    KIND: ClassVar[str] = "assigned"
    run_id: str
    host: str
    work_dir: str  # where the host keeps the run's configs and logs


@dataclasses.dataclass(frozen=True)
class Spawned:
    KIND: ClassVar[str] = "spawned"
    run_id: str
    vehicle: str
    start: int
    pid: int


@dataclasses.dataclass(frozen=True)
class Exited:
    KIND: ClassVar[str] = "exited"
    run_id: str
    vehicle: str
    start: int
    pid: int
    exit_code: int
    log: bytes  # the process's log (stdout and stderr) on the host


@dataclasses.dataclass(frozen=True)
class HostError:
    KIND: ClassVar[str] = "host_error"
    run_id: str
    host: str
    message: str


@dataclasses.dataclass(frozen=True)
class Released:
    KIND: ClassVar[str] = "released"
    run_id: str
    host: str


Command = Assign | Spawn | Signal | ExitSeen | Release
Report = Assigned | Spawned | Exited | HostError | Released
HostMessage = Command | Report
_TYPES: tuple[type[Any], ...] = (Assign, Spawn, Signal, ExitSeen, Release, Assigned, Spawned, Exited, HostError, Released)


class HostMessageError(ValueError):
    """A payload that is not a host message, or not one the receiver takes."""


# the run's own message encoding (vehicle_agent/transport/messages.py), over these types
_CODEC = MessageCodec(_TYPES, HostMessageError, "host message", name_of=lambda cls: cls.KIND)
M = typing.TypeVar("M")


def encode_host_message(message: HostMessage) -> bytes:
    return _CODEC.encode(message)


def decode_host_message(payload: bytes, expected: tuple[type[M], ...]) -> M:
    """The message in `payload`, one of the `expected` types (HostMessageError otherwise)."""
    return _CODEC.decode(payload, expected)


COMMANDS: tuple[type[Any], ...] = (Assign, Spawn, Signal, ExitSeen, Release)
REPORT_TYPES: tuple[type[Any], ...] = (Assigned, Spawned, Exited, HostError, Released)
