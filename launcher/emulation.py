"""Event-time lockstep: the launcher's deterministic discrete-event emulation in GPS time.

Every vehicle has its own timeline (vehicle_agent/schedule.py): cycle k is captured at c_k, starts
at s_k and ends at e_k, when its broadcast leaves. A packet sent at e by a sender reaches a
receiver at e + d (d: the channel model's delay of that packet on that link) and is usable by the
receiver's first cycle that starts at or after its arrival (a cycle never uses what was sent at its
own start: e < s). Nothing else reads true time.

A cycle is two halves, so that vehicles run in parallel:

* local half of cycle k: perceive the frame captured at c_k, track, predict, publish the
  individual forecasts and broadcast them as sent at e_k. It reads nothing from peers but the
  poses the packet budget's priority uses, those of the packets its collaborations up to cycle
  k - 2 used; so it never waits for a peer.
* collaboration of cycle k: read the inbox at s_k, fuse the cycle's local forecasts (kept with
  its tracks as they were then), publish. It may run once every packet that can be usable at s_k
  exists: every sender w must have acknowledged each local half whose broadcast leaves before
  s_k. A sender's next unacknowledged local half j with e_w(j) >= s_k is enough, since its
  broadcasts leave in increasing time and arrive no earlier than they leave.

A vehicle gets one message at a time and acknowledges each. `Tick(k)` is the collaboration of
cycle k - 2 (field `collaborate`; none for cycles 0 and 1) followed by the local half of cycle k;
`Collaborate(k)` is the collaboration of one of the last two cycles. Running each vehicle's local
halves two cycles ahead of its collaborations means a collaboration mostly needs local halves
that are done already, so the vehicles do not wait on each other in a chain through one period.
After every acknowledgement the launcher sends each vehicle's next message whose condition holds.
The receiver first waits until the packets of every acknowledged Tick (the `expected` sequences)
are in its inbox, then takes those that arrived by s_k. What a vehicle fuses is therefore a
function of the timelines and the channel model alone, whatever the OS scheduling. No cycle waits
for itself: the collaboration of (v, k) waits only for local halves that leave before s_v(k), and
those wait only for collaborations of cycles that start earlier still.

A vehicle whose process dies is removed (`remove`): it gets no more messages and gates no one's
collaboration; the last sequence it acknowledged stays in every `expected`, and receivers take
of its packets only those (Inbox.drain's max_sequence), so what the survivors fuse depends on
where it died, never on whether its last, unannounced broadcast happened to get out.

Vehicles join and leave (launcher/lifetimes.py): a vehicle's timeline holds only the cycles of its
lifetime. One that joins late (`joining`) is held: it gets no message, and no receiver's
`expected` names it, until the emulated time (the earliest cycle start not yet collaborated among
the vehicles in the run) reaches the start of its first cycle; then it is added (`pop_joined`
names it once). Held, it gates only the collaborations that start after its first broadcast
leaves, as any sender does, so no one waits for it before it joins. One that leaves early has no
cycle after its leave: once its last collaboration is acknowledged it gates no one, and `leave`
books the expected departure (the launcher stops its process; status `left`, not `died`).

```
launcher                          iv_0                          iv_1
   |-- Tick(0) -------------------->|                              |
   |-- Tick(0) ----------------------------------------------------->|
   |<-- Ack(tick 0, seq 0) ---------|== packet seq 0 (sent e_0) ===>|
   |-- Tick(1) -------------------->|                              |
   |<-- Ack(tick 1, seq 1) ---------|                              |
   |   (every broadcast leaving before iv_0's s_0 is acknowledged)  |
   |-- Tick(2, collaborate 0, expected) -->|                        |
   |                                |-- waits for expected, takes arrivals by s_0, fuses cycle 0,
   |                                |   then the local half of cycle 2, broadcast seq 2
   |<-- Ack(tick 2, seq 2) ---------|                              |
   |   ...                                                          |
   |-- Collaborate(K-2), then Collaborate(K-1) -->|   (the last two cycles)
   |-- Stop(expected) ------------------------------------------------> (every process)
```
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection, Mapping

from vehicle_agent.schedule import CycleSchedule
from vehicle_agent.transport.messages import STAGE_COLLABORATE, STAGE_TICK, Ack, Collaborate, Tick


class EmulationError(RuntimeError):
    """An acknowledgement the emulation did not ask for, or a timeline that cannot advance."""


@dataclasses.dataclass
class _Cursor:
    schedule: CycleSchedule
    locals_sent: int = 0
    locals_acked: int = 0
    collaborations_sent: int = 0
    collaborations_acked: int = 0
    in_flight: Tick | Collaborate | None = None  # one message at a time per vehicle
    last_seq: int = -1
    departed: bool = False  # removed (its process died): gets nothing, gates nobody
    joined: bool = True  # False until the emulated time reaches its first cycle (a late joiner)
    left: bool = False  # its lifetime ended: every cycle acknowledged, its process stopped

    @property
    def complete(self) -> bool:
        return self.collaborations_acked == self.n_cycles

    @property
    def n_cycles(self) -> int:
        return self.schedule.n_cycles

    def next_send_ns(self) -> int | None:
        """When the broadcast of the next unacknowledged local half leaves (None: all acknowledged)."""
        if self.locals_acked >= self.n_cycles:
            return None
        return int(self.schedule.end_gps_ns[self.locals_acked])


class LockstepEmulation:
    """Which messages to send next, given the acknowledgements so far (no I/O: launcher/run.py sends)."""

    def __init__(self, schedules: Mapping[str, CycleSchedule], joining: Collection[str] = ()) -> None:
        """joining: the vehicles that join late, held until the emulation reaches their first cycle."""
        unknown = sorted(set(joining) - set(schedules))
        if unknown:
            raise EmulationError(f"joining vehicles {unknown} have no timeline")
        self._cursors = {vehicle: _Cursor(schedule, joined=vehicle not in joining) for vehicle, schedule in sorted(schedules.items())}
        self._joined: list[str] = []  # added since the last pop_joined

    def pop_joined(self) -> list[str]:
        """The late joiners added to the run since the last call, in the order they were added."""
        joined, self._joined = self._joined, []
        return joined

    def is_complete(self, vehicle: str) -> bool:
        """Whether every cycle of the vehicle's timeline was collaborated and acknowledged."""
        return self._cursor(vehicle).complete

    def held(self, vehicle: str) -> bool:
        """Whether the vehicle is a late joiner not yet added."""
        return not self._cursor(vehicle).joined

    @property
    def left(self) -> list[str]:
        """The vehicles whose lifetime ended (`leave`), in name order."""
        return [vehicle for vehicle, cursor in self._cursors.items() if cursor.left]

    def leave(self, vehicle: str) -> None:
        """Book the expected end of a vehicle's lifetime, once all its cycles are acknowledged: it
        gets nothing more (it had nothing left) and its announced sequences stay in `expected`."""
        cursor = self._cursor(vehicle)
        if not cursor.complete or cursor.departed:
            raise EmulationError(f"{vehicle} cannot leave before its last cycle is acknowledged: {self._describe()}")
        cursor.left = True

    def _cursor(self, vehicle: str) -> _Cursor:
        cursor = self._cursors.get(vehicle)
        if cursor is None:
            raise EmulationError(f"{vehicle!r} is not a vehicle of this run")
        return cursor

    @property
    def last_sequences(self) -> dict[str, int]:
        """Per vehicle, the last broadcast sequence it acknowledged (-1: none)."""
        return {vehicle: cursor.last_seq for vehicle, cursor in self._cursors.items()}

    @property
    def done(self) -> bool:
        return all(c.collaborations_acked == c.n_cycles for c in self._cursors.values() if not c.departed)

    @property
    def in_flight(self) -> int:
        """Messages sent and not yet acknowledged (by vehicles still in the run)."""
        return sum(c.in_flight is not None for c in self._cursors.values() if not c.departed)

    @property
    def departed(self) -> list[str]:
        """The vehicles removed from the run, in name order."""
        return [vehicle for vehicle, cursor in self._cursors.items() if cursor.departed]

    @property
    def steps_done(self) -> int:
        """Halves of cycles acknowledged (local and collaboration)."""
        return sum(c.locals_acked + c.collaborations_acked for c in self._cursors.values())

    def first_steps(self) -> list[tuple[str, Tick | Collaborate]]:
        """Every vehicle's first message (the local half of its cycle 0)."""
        return self._ready_steps()

    def remove(self, vehicle: str) -> list[tuple[str, Tick | Collaborate]]:
        """Take a vehicle out of the run (its process died): it gets no more messages and no one
        waits for its broadcasts; the last sequence it acknowledged stays announced, so its peers
        use exactly the packets it announced. Returns the messages that may be sent now."""
        cursor = self._cursors.get(vehicle)
        if cursor is None:
            raise EmulationError(f"cannot remove {vehicle!r}: not a vehicle of this run")
        if cursor.departed:
            return []
        cursor.departed = True
        cursor.in_flight = None
        steps = self._ready_steps()
        if not steps and not self.in_flight and not self.done:
            raise EmulationError(f"the emulation cannot advance without {vehicle}: {self._describe()}")
        return steps

    def acknowledge(self, ack: Ack) -> list[tuple[str, Tick | Collaborate]]:
        """Book an acknowledgement; return the messages that may be sent now, in a stable order.
        A late acknowledgement of a removed vehicle changes nothing."""
        cursor = self._cursors.get(ack.vehicle)
        if cursor is None:
            raise EmulationError(f"acknowledgement from {ack.vehicle!r}, which is not a vehicle of this run")
        if cursor.departed:
            return []
        if ack.stage not in (STAGE_TICK, STAGE_COLLABORATE):
            raise EmulationError(f"{ack.vehicle}: acknowledgement of unknown stage {ack.stage!r}")
        message = cursor.in_flight
        if message is None or ack.stage != message.KIND or ack.cycle != message.cycle:
            asked = f"{message.KIND} {message.cycle}" if message is not None else "nothing"
            raise EmulationError(f"{ack.vehicle}: acknowledged {ack.stage} {ack.cycle}, but {asked} was asked for")
        if isinstance(message, Tick):
            cursor.locals_acked += 1
        if isinstance(message, Collaborate) or message.collaborate >= 0:
            cursor.collaborations_acked += 1
        cursor.in_flight = None
        if ack.last_seq < cursor.last_seq:
            raise EmulationError(f"{ack.vehicle}: last broadcast sequence went back from {cursor.last_seq} to {ack.last_seq}")
        cursor.last_seq = ack.last_seq
        steps = self._ready_steps()
        if not steps and not self.in_flight and not self.done:
            raise EmulationError(f"the emulation cannot advance: {self._describe()}")
        return steps

    def _ready_steps(self) -> list[tuple[str, Tick | Collaborate]]:
        self._add_joiners()
        steps: list[tuple[str, Tick | Collaborate]] = []
        for vehicle, cursor in self._cursors.items():
            if cursor.in_flight is not None or cursor.departed or not cursor.joined:
                continue
            message = self._next_message(vehicle, cursor)
            if message is not None:
                cursor.in_flight = message
                steps.append((vehicle, message))
        return steps

    def _add_joiners(self) -> None:
        """Add the held joiners whose first cycle the emulated time reached (all, once nothing else runs)."""
        now_ns = self.emulated_time_ns()
        for vehicle, cursor in self._cursors.items():
            if not cursor.joined and not cursor.departed and (now_ns is None or now_ns >= int(cursor.schedule.start_gps_ns[0])):
                cursor.joined = True
                self._joined.append(vehicle)

    def expected_sequences(self) -> dict[str, int]:
        """What a receiver is told to wait for: the last acknowledged sequence of every vehicle in the run (never a held joiner)."""
        return {vehicle: cursor.last_seq for vehicle, cursor in self._cursors.items() if cursor.joined}

    def _next_message(self, vehicle: str, cursor: _Cursor) -> Tick | Collaborate | None:
        """The vehicle's next message if it may go now: the local halves of cycles 0 and 1 alone,
        then the collaboration of k with the local half of k + 2, and the last two alone."""
        n = cursor.n_cycles
        if cursor.collaborations_sent == 0 and cursor.locals_sent < min(2, n):
            return self._tick(cursor, -1, {})
        k = cursor.collaborations_sent
        if k >= n or not self._inputs_complete(vehicle, int(cursor.schedule.start_gps_ns[k])):
            return None
        cursor.collaborations_sent += 1
        if cursor.locals_sent < n:
            return self._tick(cursor, k, self.expected_sequences())
        return Collaborate(k, self.expected_sequences())

    def _inputs_complete(self, receiver: str, start_ns: int) -> bool:
        """Whether every broadcast leaving before `start_ns` was acknowledged by its sender."""
        for sender, cursor in self._cursors.items():
            if sender == receiver or cursor.departed:
                continue
            next_send_ns = cursor.next_send_ns()
            if next_send_ns is not None and next_send_ns < start_ns:
                return False
        return True

    def _tick(self, cursor: _Cursor, collaborate: int, expected: dict[str, int]) -> Tick:
        k = cursor.locals_sent
        schedule = cursor.schedule
        cursor.locals_sent += 1
        return Tick(k, int(schedule.capture_gps_ns[k]), int(schedule.start_gps_ns[k]), int(schedule.end_gps_ns[k]), collaborate, expected)

    def emulated_time_ns(self) -> int | None:
        """The earliest start among the cycles not yet collaborated of the vehicles in the run (None when done)."""
        cursors = [c for c in self._cursors.values() if c.collaborations_acked < c.n_cycles and not c.departed and c.joined]
        starts = [int(c.schedule.start_gps_ns[c.collaborations_acked]) for c in cursors]
        return min(starts) if starts else None

    def _describe(self) -> str:
        parts = [
            f"{vehicle}{' (departed)' if c.departed else ''}{'' if c.joined else ' (not joined yet)'}: "
            f"local halves {c.locals_acked}/{c.locals_sent} of {c.n_cycles}, "
            f"collaborations {c.collaborations_acked}/{c.collaborations_sent}"
            for vehicle, c in self._cursors.items()
        ]
        return "; ".join(parts)
