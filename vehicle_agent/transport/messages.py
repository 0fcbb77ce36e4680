"""The typed messages between a run's processes, and their one encoding.

Control (launcher -> agents and collector): on a vehicle's tick key `Tick` and `Collaborate`
(lockstep, launcher/emulation.py), on the clock key `Start` (realtime) and `Stop`. Agent
events (agent -> launcher, on its ack key): `Ack`, `Finished`, `Failed`. Records (agent ->
collector, stored as they arrive and read back by the evaluation): `ForecastRecord`, `DoneRecord`;
the collector confirms what it stored with a `Receipt` (vehicle_agent/transport/outbox.py).

Every message is a frozen dataclass whose class attribute KIND is its type tag. `encode_message`
writes it as one self-describing record (`records.encode_record`): a JSON header of the tag and
the JSON fields, and the numpy fields as raw arrays; `decode_message` reads any of them back and
names what is wrong with a payload that is not one (unknown tag, missing or unknown field, a field
of the wrong kind). A field renamed on one side fails there, with its name, not later as a
missing dict key. The V2V forecast packets are not messages of this module (codec/packet.py).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any, ClassVar, TypeVar, Union

import numpy as np

from vehicle_agent.transport.records import RecordError, decode_record, encode_record

KIND_FIELD = "kind"  # the header entry that holds the tag


class MessageError(ValueError):
    """A payload that is not a valid message (or not the kind the receiver expects)."""


@dataclasses.dataclass(frozen=True)
class Tick:
    """Lockstep, on the vehicle's tick key: first the collaboration of cycle `collaborate` (-1:
    none; wait for `expected`, take the packets usable at that cycle's start, fuse, publish), then
    the local half of cycle `cycle`: perceive the frame captured at capture_gps_ns, predict, and
    broadcast as if the packet left at send_gps_ns (the cycle's end). start_gps_ns: when the cycle
    starts (its inbox is read then). Its Ack says both are done (launcher/emulation.py)."""

    KIND: ClassVar[str] = "tick"
    cycle: int
    capture_gps_ns: int
    start_gps_ns: int
    send_gps_ns: int
    collaborate: int  # the earlier cycle to collaborate on first (cycle - 2), or -1
    expected: dict[str, int]  # for that collaboration: per vehicle, the last broadcast sequence acknowledged


@dataclasses.dataclass(frozen=True)
class Collaborate:
    """Lockstep, the collaboration of one of the vehicle's last two cycles (every earlier one comes
    with a Tick): once the announced packets are in, take the ones usable at the cycle's start,
    fuse them with that cycle's local forecasts and publish."""

    KIND: ClassVar[str] = "collaborate"
    cycle: int
    expected: dict[str, int]  # per vehicle, the last broadcast sequence acknowledged so far (-1: none)


@dataclasses.dataclass(frozen=True)
class Start:
    """Realtime: tick on the wall clock from wall_start_ns, GPS time gps_start_ns .. gps_end_ns."""

    KIND: ClassVar[str] = "start"
    wall_start_ns: int
    gps_start_ns: int
    gps_end_ns: int


@dataclasses.dataclass(frozen=True)
class Stop:
    """End of the run: wait for the announced packets, then send the final record and exit.
    reason: "end_of_run", "interrupted" (Ctrl-C) or "vehicle_failed" (--on-failure abort)."""

    KIND: ClassVar[str] = "stop"
    reason: str
    expected: dict[str, int]  # per vehicle, the last broadcast sequence it acknowledged
    departed: list[str] = dataclasses.field(default_factory=list)  # vehicles that died during the run: no final record comes


STAGE_TICK = "tick"
STAGE_COLLABORATE = "collaborate"


@dataclasses.dataclass(frozen=True)
class Ack:
    """A lockstep step is done: `stage` is the message's KIND (a tick, with the collaboration
    before it, or the last cycle's collaborate); last_seq: the vehicle's last broadcast sequence
    (-1: none yet)."""

    KIND: ClassVar[str] = "ack"
    vehicle: str
    cycle: int
    stage: str
    last_seq: int


@dataclasses.dataclass(frozen=True)
class Finished:
    """A realtime run is over for this vehicle."""

    KIND: ClassVar[str] = "finished"
    vehicle: str
    last_seq: int
    missed_frames: int  # frames whose cycle overran the next frame, or that were dropped for it


@dataclasses.dataclass(frozen=True)
class Failed:
    """The agent failed; the run cannot go on."""

    KIND: ClassVar[str] = "failed"
    vehicle: str
    message: str


@dataclasses.dataclass(frozen=True, eq=False)
class ForecastRecord:
    """One setting's forecasts of one vehicle at one tick (K targets, H steps), as scored."""

    KIND: ClassVar[str] = "forecast"
    vehicle: str
    setting: str  # "individual" or "fusion"
    tick: int
    gps_ns: int
    frame_index: int  # the last scenario frame at or before the forecast's sensor frame (pictures)
    prediction_time_ns: int  # on the vehicle's own clock
    step_s: float
    target_id: np.ndarray  # (K,)
    target_class: np.ndarray  # (K,) int8
    size_m: np.ndarray  # (K, 3) float32
    state_xy_m: np.ndarray  # (K, 2)
    yaw_rad: np.ndarray  # (K,) float32
    mean_xy_m: np.ndarray  # (K, H, 2) float32
    var_xy_m2: np.ndarray | None = None  # (K, H, 2) float32 (None: a record of an older agent)
    # true GPS time of the sensor frame the forecast was made from (its physical anchor; the
    # emulation's fact, for scoring). None: a record of an older agent, anchored at frame_index.
    frame_gps_ns: int | None = None
    # the fused map's per-node flags (setting "fusion" only): collaboration.layer.CollaborativeOutput
    category: np.ndarray | None = None  # (K,) int8
    pooled: np.ndarray | None = None  # (K,) bool
    gate_open: np.ndarray | None = None  # (K,) bool
    local_mean_xy_m: np.ndarray | None = None  # (K, H, 2) float32
    local_var_xy_m2: np.ndarray | None = None  # (K, H, 2) float32
    # the vehicle's running number of its forecast records (0, 1, ...) in this process's life
    # (incarnation: 0, or the restart's number): the collector stores each once and in order, and
    # confirms them (Receipt); -1: an unnumbered record of an older agent
    index: int = -1
    incarnation: int = 0


@dataclasses.dataclass(frozen=True, eq=False)
class DoneRecord:
    """A vehicle's final statistics and per-event samples (the last record it sends). The
    fields after `vehicle` default to "not reported", so records of older agents still read."""

    KIND: ClassVar[str] = "done"
    vehicle: str
    pid: int = -1
    n_forecast_records: int = 0  # of this incarnation (the process's life)
    incarnation: int = 0
    detections_seen: int = 0
    ego_missing_frames: int = 0
    collaboration: dict[str, int] = dataclasses.field(default_factory=dict)  # the collaboration layer's counters
    tracking: dict[str, Any] | None = None  # CLEAR MOT of the tracks vs the ground truth in range
    rss_mb: float | None = None  # peak RSS
    cpu_s: float | None = None  # CPU time of the process (user + system, every thread) until its final record
    cpu_run_s: float | None = None  # of it: from the run clock's first message (tick or start) on, start-up left out
    packets: dict[str, Any] = dataclasses.field(default_factory=dict)  # runtime.AgentStats.to_json
    runtime_ms: dict[str, float] = dataclasses.field(default_factory=dict)
    callback_errors: int = 0  # exceptions caught in the agent's Zenoh callbacks
    records_resent: int = 0  # forecast records sent again because no receipt came (e.g. the collector restarted)
    deadlines: dict[str, Any] | None = None  # {frames, missed, lag_ms_p95} (vehicle_agent/schedule.py)
    clock: dict[str, Any] | None = None  # the sync error of the vehicle's offset estimate: {error_ms_mean, error_ms_abs_max}
    individual_runtime_ms: np.ndarray | None = None  # per local prediction
    collaborative_runtime_ms: np.ndarray | None = None  # per collaboration cycle (stack included)
    collaborative_kernel_wait_ms: np.ndarray | None = None  # of each: waiting for the compiled kernels to load (the first cycle's)
    sent_bytes: np.ndarray | None = None  # (int32) per broadcast
    # per received packet (inbox.ChannelLog)
    channel_size_bytes: np.ndarray | None = None  # int32
    channel_delay_ms: np.ndarray | None = None  # float64, negative where lost
    channel_dropped: np.ndarray | None = None  # bool
    channel_out_of_range: np.ndarray | None = None  # bool
    channel_sender: np.ndarray | None = None  # str
    channel_sequence: np.ndarray | None = None  # int64
    channel_send_gps_ns: np.ndarray | None = None  # int64, true send time
    channel_arrival_gps_ns: np.ndarray | None = None  # int64, -1 where lost
    channel_used_cycle: np.ndarray | None = None  # int32, the receiver's cycle that used it (-1: none)


@dataclasses.dataclass(frozen=True)
class Receipt:
    """Collector -> agent, on the vehicle's receipt key: its forecast records 0 .. stored - 1 are on
    disk (the agent may forget them), and `done`: so is its final record."""

    KIND: ClassVar[str] = "receipt"
    vehicle: str
    stored: int
    done: bool = False
    incarnation: int = 0  # whose records: a restarted vehicle numbers its records afresh


ControlMessage = Tick | Collaborate | Start | Stop
AgentEvent = Ack | Finished | Failed
Record = ForecastRecord | DoneRecord
Message = ControlMessage | AgentEvent | Record | Receipt
MESSAGE_TYPES: tuple[type[Any], ...] = (Tick, Collaborate, Start, Stop, Ack, Finished, Failed, ForecastRecord, DoneRecord, Receipt)


@dataclasses.dataclass(frozen=True)
class _FieldSpec:
    name: str
    is_array: bool  # carried as a raw array: a numpy field, or bytes (as uint8)
    is_bytes: bool
    required: bool
    json_kind: type | tuple[type, ...] | None  # the JSON value's Python type(s); None: not checked


def _json_kind(annotation: Any) -> type | tuple[type, ...] | None:
    """The Python types a decoded JSON value of `annotation` may have (int fields accept no float)."""
    origin = typing.get_origin(annotation)
    if origin in (Union, types.UnionType):
        kinds: list[type] = []
        for arg in typing.get_args(annotation):
            kind = _json_kind(arg)
            if kind is None:
                return None
            kinds.extend(kind if isinstance(kind, tuple) else (kind,))
        return tuple(kinds)
    base = origin or annotation
    if base is type(None):
        return type(None)
    if base is float:
        return (float, int)
    if base in (int, str, bool):
        return base
    if base in (dict, Mapping):
        return dict
    if base is list:
        return list
    return None


def _specs(cls: type) -> tuple[_FieldSpec, ...]:
    hints = typing.get_type_hints(cls)
    specs = []
    for field in dataclasses.fields(cls):
        annotation = hints[field.name]
        args = typing.get_args(annotation)
        is_bytes = annotation is bytes
        is_array = is_bytes or annotation is np.ndarray or np.ndarray in args
        required = field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING
        specs.append(_FieldSpec(field.name, is_array, is_bytes, required, None if is_array else _json_kind(annotation)))
    return tuple(specs)


def _is_kind(value: Any, kind: type | tuple[type, ...] | None) -> bool:
    if kind is None:
        return True
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool):  # JSON true is no number
        return bool in kinds
    return isinstance(value, kinds)


M = TypeVar("M")


class MessageCodec:
    """The one encoding of a family of messages (see the module docstring): `types`, frozen
    dataclasses with unique KIND tags; `error`, the exception a bad payload raises; `what`, how
    its messages name the family; `name_of`, how they name a type (its class name by default)."""

    def __init__(
        self,
        message_types: tuple[type[Any], ...],
        error: type[ValueError] = MessageError,
        what: str = "message",
        name_of: Callable[[type[Any]], str] = lambda cls: cls.__name__,
    ) -> None:
        self.types = message_types
        self.error, self.what, self.name_of = error, what, name_of
        self._by_kind: dict[str, type[Any]] = {cls.KIND: cls for cls in message_types}
        if len(self._by_kind) != len(message_types):
            raise TypeError("message tags (KIND) must be unique")
        self._specs: dict[type, tuple[_FieldSpec, ...]] = {cls: _specs(cls) for cls in message_types}

    def _specs_of(self, message: Any) -> tuple[_FieldSpec, ...]:
        specs = self._specs.get(type(message))
        if specs is None:
            raise TypeError(f"{type(message).__name__} is not a {self.what} type ({', '.join(cls.__name__ for cls in self.types)})")
        return specs

    def json_fields(self, message: Any) -> dict[str, Any]:
        """The message's JSON fields (every field but the arrays), as its record's header carries them."""
        return {spec.name: getattr(message, spec.name) for spec in self._specs_of(message) if not spec.is_array}

    def encode(self, message: Any) -> bytes:
        """One record: the tag and JSON fields in its header, the array fields as arrays (None: left out)."""
        arrays: dict[str, np.ndarray] = {}
        for spec in self._specs_of(message):
            value = getattr(message, spec.name)
            if spec.is_bytes:
                arrays[spec.name] = np.frombuffer(value, dtype=np.uint8)
            elif spec.is_array and value is not None:
                arrays[spec.name] = np.asarray(value)
        return encode_record({KIND_FIELD: message.KIND, **self.json_fields(message)}, arrays)

    def decode(self, payload: bytes, expected: type[M] | tuple[type[M], ...] | None = None) -> M:
        """The message in `payload`; `expected`: the type(s) the receiver accepts (self.error otherwise)."""
        try:
            header, arrays = decode_record(payload)
        except RecordError as error:
            raise self.error(f"not a {self.what}: {error}") from error
        kind = header.get(KIND_FIELD)
        cls = self._by_kind.get(kind) if isinstance(kind, str) else None
        if cls is None:
            raise self.error(f"unknown {self.what} kind {kind!r} (known: {', '.join(sorted(self._by_kind))})")
        name = self.name_of(cls)
        if expected is not None and not issubclass(cls, expected):
            accepted = expected if isinstance(expected, tuple) else (expected,)
            raise self.error(f"{name} {self.what} where {' or '.join(self.name_of(t) for t in accepted)} was expected")
        specs = self._specs[cls]
        names = {spec.name for spec in specs}
        unknown = sorted((set(header) - {KIND_FIELD} | set(arrays)) - names)
        if unknown:
            raise self.error(f"{name} {self.what} has unknown field(s) {unknown}")
        values: dict[str, Any] = {}
        for spec in specs:
            source = arrays if spec.is_array else header
            if spec.name not in source:
                if spec.required:
                    raise self.error(f"{name} {self.what} lacks field {spec.name!r}")
                continue
            value = source[spec.name]
            if not _is_kind(value, spec.json_kind):
                raise self.error(f"{name} field {spec.name!r} is {value!r}, not of its type")
            values[spec.name] = value.tobytes() if spec.is_bytes else value
        return typing.cast(M, cls(**values))


_CODEC = MessageCodec(MESSAGE_TYPES)


def json_fields(message: Message) -> dict[str, Any]:
    """The message's JSON fields (every field but the arrays), as its record's header carries them."""
    return _CODEC.json_fields(message)


def encode_message(message: Message) -> bytes:
    """One record: the tag and JSON fields in its header, the array fields as arrays (None: left out)."""
    return _CODEC.encode(message)


def decode_message(payload: bytes, expected: type[M] | tuple[type[M], ...] | None = None) -> M:
    """The message in `payload`; `expected`: the type(s) the receiver accepts (MessageError otherwise)."""
    return _CODEC.decode(payload, expected)


def decode_control(payload: bytes) -> ControlMessage:
    """A message on the clock or a tick key (MessageError for anything else)."""
    return typing.cast(ControlMessage, decode_message(payload, (Tick, Collaborate, Start, Stop)))


def decode_event(payload: bytes) -> AgentEvent:
    """A message on an agent's ack key (MessageError for anything else)."""
    return typing.cast(AgentEvent, decode_message(payload, (Ack, Finished, Failed)))


def decode_record_message(payload: bytes) -> Record:
    """A record for the collector (MessageError for anything else)."""
    return typing.cast(Record, decode_message(payload, (ForecastRecord, DoneRecord)))
