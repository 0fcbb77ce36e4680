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

Every message is a frozen dataclass with a KIND tag, encoded as one record
(vehicle_agent/transport/records.py): the tag and JSON fields in the header, byte fields as one
uint8 array each. `decode_host_message` names what is wrong with a payload that is not one.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, ClassVar

import numpy as np

from vehicle_agent.transport.records import RecordError, decode_record, encode_record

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
_BY_KIND = {cls.KIND: cls for cls in _TYPES}
_JSON_KINDS: dict[Any, type | tuple[type, ...]] = {str: str, int: int, list[str]: list, dict[str, Any]: dict}


class HostMessageError(ValueError):
    """A payload that is not a host message, or not one the receiver takes."""


def encode_host_message(message: HostMessage) -> bytes:
    header: dict[str, Any] = {"kind": message.KIND}
    arrays: dict[str, np.ndarray] = {}
    for field in dataclasses.fields(message):
        value = getattr(message, field.name)
        if isinstance(value, bytes):
            arrays[field.name] = np.frombuffer(value, dtype=np.uint8)
        else:
            header[field.name] = value
    return encode_record(header, arrays)


M = typing.TypeVar("M")


def decode_host_message(payload: bytes, expected: tuple[type[M], ...]) -> M:
    """The message in `payload`, one of the `expected` types (HostMessageError otherwise)."""
    try:
        header, arrays = decode_record(payload)
    except RecordError as error:
        raise HostMessageError(f"not a host message: {error}") from error
    kind = header.pop("kind", None)
    cls = _BY_KIND.get(kind) if isinstance(kind, str) else None
    if cls is None or not issubclass(cls, expected):
        raise HostMessageError(f"message kind {kind!r} where {' or '.join(t.KIND for t in expected)} was expected")  # type: ignore[attr-defined]
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    for field in dataclasses.fields(typing.cast(Any, cls)):
        hint = hints[field.name]
        if hint is bytes:
            if field.name not in arrays:
                raise HostMessageError(f"{kind} message lacks field {field.name!r}")
            values[field.name] = arrays.pop(field.name).tobytes()
            continue
        if field.name not in header:
            raise HostMessageError(f"{kind} message lacks field {field.name!r}")
        value = header.pop(field.name)
        if isinstance(value, bool) or not isinstance(value, _JSON_KINDS[hint]):
            raise HostMessageError(f"{kind} field {field.name!r} is {value!r}, not of its type")
        values[field.name] = value
    if header or arrays:
        raise HostMessageError(f"{kind} message has unknown field(s) {sorted({*header, *arrays})}")
    return typing.cast(M, cls(**values))


COMMANDS: tuple[type[Any], ...] = (Assign, Spawn, Signal, ExitSeen, Release)
REPORT_TYPES: tuple[type[Any], ...] = (Assigned, Spawned, Exited, HostError, Released)
