"""The event-time lockstep protocol (launcher/emulation.py) against simulated agents.

The agents here are plain Python: each answers the steps it is sent, in an order a seeded random
generator picks among everything in flight (the OS scheduling of real processes). Each packet
reaches each receiver at send time + a delay, and a receiver uses the packets that arrived by
its cycle's start (sent before it). The tests check that every Collaborate is sent only once all the packets it may
use exist, that what every vehicle uses does not depend on the completion order, and that the
emulation never stalls.
"""

from __future__ import annotations

import numpy as np
import pytest

from launcher.emulation import EmulationError, LockstepEmulation
from vehicle_agent.schedule import CycleSchedule
from vehicle_agent.transport.messages import STAGE_COLLABORATE, STAGE_TICK, Ack, Collaborate, Tick

MS = 1_000_000
PERIOD_NS = 100 * MS


def _schedules(rng: np.random.Generator, n_vehicles: int, n_cycles: int, aligned: bool = False) -> dict[str, CycleSchedule]:
    schedules = {}
    for v in range(n_vehicles):
        phase = 0 if aligned else int(rng.uniform(0, PERIOD_NS))
        captures = phase + PERIOD_NS * np.arange(n_cycles)
        latency = np.zeros(n_cycles, dtype=np.int64) if aligned else (rng.lognormal(np.log(10.0), 0.6, n_cycles) * MS).astype(np.int64)
        schedules[f"iv_{v}"] = CycleSchedule.from_captures(captures, latency)
    return schedules


def _delay_ns(sender: str, receiver: str, cycle: int, scale: float) -> int:
    # a deterministic delay per (sender, receiver, packet): the channel model's role
    rng = np.random.default_rng([hash((sender, receiver)) % 2**32, cycle])
    return int(scale * rng.lognormal(np.log(30.0), 0.5) * MS)


def _simulate(
    schedules: dict[str, CycleSchedule],
    order_seed: int,
    delay_scale: float = 1.0,
    death: tuple[str, int] | None = None,
    joining: tuple[str, ...] = (),
    leaving: tuple[str, ...] = (),
) -> dict[str, list[list[tuple[str, int]]]]:
    """Run the emulation with agents finishing in a random order; per vehicle and cycle, the packets it used.

    death: (vehicle, n) -- that vehicle's process dies after its n-th acknowledgement, having
    broadcast its next packet or not (as the order generator picks), and is removed. joining: late
    joiners (their timelines start late); leaving: vehicles that leave once their timeline is done."""
    order = np.random.default_rng(order_seed)
    emulation = LockstepEmulation(schedules, joining)
    started: set[str] = set()  # vehicles that got a message
    queues: dict[str, list[Tick | Collaborate]] = {v: [] for v in schedules}
    sent: dict[str, list[int]] = {v: [] for v in schedules}  # per sender: the cycles whose broadcast is out
    used: dict[str, list[list[tuple[str, int]]]] = {v: [] for v in schedules}
    acks = dict.fromkeys(schedules, 0)
    dead: set[str] = set()
    for vehicle, step in emulation.first_steps():
        queues[vehicle].append(step)
    while not emulation.done:
        busy = sorted(v for v, q in queues.items() if q)
        assert busy, "the emulation stalled with nothing in flight"
        vehicle = busy[int(order.integers(len(busy)))]
        step = queues[vehicle].pop(0)
        if vehicle not in started:
            started.add(vehicle)
            if vehicle in joining:  # held until the emulated time reached its first cycle
                first_start_ns = int(schedules[vehicle].start_gps_ns[0])
                for other, cycles in used.items():
                    if other != vehicle and other not in dead and len(cycles) < schedules[other].n_cycles and other not in joining:
                        assert int(schedules[other].start_gps_ns[len(cycles)]) >= first_start_ns
        if death is not None and vehicle == death[0] and acks[vehicle] == death[1]:
            if isinstance(step, Tick) and order.integers(2):
                sent[vehicle].append(step.cycle)  # its packet left, its acknowledgement never did
            dead.add(vehicle)
            queues[vehicle].clear()
            for target, next_step in emulation.remove(vehicle):
                assert target not in dead
                queues[target].append(next_step)
            continue
        if isinstance(step, Collaborate) or step.collaborate >= 0:  # a Tick first collaborates on an earlier cycle
            cycle = step.cycle if isinstance(step, Collaborate) else step.collaborate
            start_ns = int(schedules[vehicle].start_gps_ns[cycle])
            usable = []
            for sender, cycles in sorted(sent.items()):
                if sender == vehicle:
                    continue
                if sender not in step.expected:  # a joiner not yet added: it has sent nothing
                    assert sender in joining and sender not in started and not cycles
                    continue
                # the receiver waits for what was announced: every acknowledged broadcast
                assert len(cycles) - 1 >= step.expected[sender] >= -1
                for j in cycles[: step.expected[sender] + 1]:
                    arrival_ns = int(schedules[sender].end_gps_ns[j]) + _delay_ns(sender, vehicle, j, delay_scale)
                    if arrival_ns <= start_ns and int(schedules[sender].end_gps_ns[j]) < start_ns:
                        usable.append((sender, j))
                # nothing still unannounced may be usable: it must leave at or after the start (a dead
                # sender's unannounced packet is held back by the receiver: Inbox.drain's max_sequence)
                for j in range(step.expected[sender] + 1, schedules[sender].n_cycles if sender not in dead else 0):
                    assert schedules[sender].end_gps_ns[j] >= start_ns
            assert len(used[vehicle]) == cycle
            used[vehicle].append(usable)
        if isinstance(step, Tick):
            sent[vehicle].append(step.cycle)  # every cycle broadcasts here
            ack = Ack(vehicle, step.cycle, STAGE_TICK, len(sent[vehicle]) - 1)
        else:
            ack = Ack(vehicle, step.cycle, STAGE_COLLABORATE, len(sent[vehicle]) - 1)
        acks[vehicle] += 1
        for target, next_step in emulation.acknowledge(ack):
            queues[target].append(next_step)
        if vehicle in leaving and emulation.is_complete(vehicle):
            emulation.leave(vehicle)
    assert emulation.left == sorted(leaving)
    return used


@pytest.mark.parametrize("seed", range(6))
def test_what_every_vehicle_uses_does_not_depend_on_the_completion_order(seed: int) -> None:
    schedules = _schedules(np.random.default_rng(seed), n_vehicles=5, n_cycles=30)
    reference = _simulate(schedules, order_seed=0)
    for order_seed in (1, 2, 3):
        assert _simulate(schedules, order_seed) == reference


def test_a_packet_is_used_by_the_first_cycle_that_starts_after_it_arrived() -> None:
    schedules = _schedules(np.random.default_rng(7), n_vehicles=3, n_cycles=20)
    used = _simulate(schedules, order_seed=5)
    for receiver, cycles in used.items():
        seen: set[tuple[str, int]] = set()
        for k, packets in enumerate(cycles):
            start_ns = int(schedules[receiver].start_gps_ns[k])
            for sender, j in packets:
                arrival_ns = int(schedules[sender].end_gps_ns[j]) + _delay_ns(sender, receiver, j, 1.0)
                assert arrival_ns <= start_ns
                # not usable one cycle earlier, unless it already was (then it is counted again here: the
                # simulated agent does not remove used packets; the real inbox does)
                if k > 0 and (sender, j) not in seen:
                    assert arrival_ns > int(schedules[receiver].start_gps_ns[k - 1])
            seen |= set(packets)


def test_a_longer_delay_moves_packets_to_later_cycles() -> None:
    schedules = _schedules(np.random.default_rng(3), n_vehicles=4, n_cycles=25)

    def first_use(used: dict[str, list[list[tuple[str, int]]]]) -> dict[tuple[str, str, int], int]:
        first: dict[tuple[str, str, int], int] = {}
        for receiver, cycles in used.items():
            for k, packets in enumerate(cycles):
                for sender, j in packets:
                    first.setdefault((receiver, sender, j), k)
        return first

    short, long = first_use(_simulate(schedules, 0, delay_scale=0.2)), first_use(_simulate(schedules, 0, delay_scale=5.0))
    common = short.keys() & long.keys()
    assert common and all(long[key] >= short[key] for key in common)
    assert any(long[key] > short[key] for key in common)


def test_aligned_cycles_use_the_previous_cycles_packets_as_before() -> None:
    schedules = _schedules(np.random.default_rng(0), n_vehicles=3, n_cycles=10, aligned=True)
    used = _simulate(schedules, order_seed=4, delay_scale=0.0)
    for receiver, cycles in used.items():
        for k, packets in enumerate(cycles):
            assert sorted(packets) == sorted((s, j) for s in schedules if s != receiver for j in range(k))


def test_vehicles_with_overlapping_windows_run_in_parallel() -> None:
    schedules = _schedules(np.random.default_rng(1), n_vehicles=4, n_cycles=5, aligned=True)
    emulation = LockstepEmulation(schedules)
    first = emulation.first_steps()
    assert [v for v, _ in first] == sorted(schedules)  # every vehicle's first tick at once
    steps = []
    for vehicle, step in first:
        steps += emulation.acknowledge(Ack(vehicle, step.cycle, STAGE_TICK, 0))
    # every vehicle's local half of cycle 1 at once (its collaboration of cycle 0 rides on Tick(2))
    assert sorted(v for v, s in steps if isinstance(s, Tick) and s.cycle == 1 and s.collaborate == -1) == sorted(schedules)
    steps = []
    for vehicle in sorted(schedules):
        steps += emulation.acknowledge(Ack(vehicle, 1, STAGE_TICK, 1))
    # with aligned cycles nobody's packet is usable in the same cycle: all collaborate on cycle 0
    assert sorted(v for v, s in steps if isinstance(s, Tick) and s.collaborate == 0 and s.cycle == 2) == sorted(schedules)


def test_one_message_and_one_acknowledgement_per_cycle() -> None:
    schedules = _schedules(np.random.default_rng(2), n_vehicles=3, n_cycles=8)
    emulation = LockstepEmulation(schedules)
    messages = list(emulation.first_steps())
    sent = list(messages)
    ticks = dict.fromkeys(schedules, 0)
    while messages:
        vehicle, step = messages.pop(0)
        stage = STAGE_TICK if isinstance(step, Tick) else STAGE_COLLABORATE
        ticks[vehicle] += isinstance(step, Tick)
        new = emulation.acknowledge(Ack(vehicle, step.cycle, stage, ticks[vehicle] - 1))
        messages += new
        sent += new
    assert emulation.done
    for vehicle in schedules:
        mine = [step for v, step in sent if v == vehicle]
        assert [type(step).__name__ for step in mine] == ["Tick"] * 8 + ["Collaborate"] * 2
        # the collaboration of cycle k rides on the local half of cycle k + 2
        assert [step.collaborate for step in mine if isinstance(step, Tick)] == [-1, -1, 0, 1, 2, 3, 4, 5]
        assert [step.cycle for step in mine if isinstance(step, Collaborate)] == [6, 7]


def test_an_acknowledgement_out_of_turn_is_an_error() -> None:
    schedules = _schedules(np.random.default_rng(1), n_vehicles=2, n_cycles=3)
    emulation = LockstepEmulation(schedules)
    emulation.first_steps()
    with pytest.raises(EmulationError, match="acknowledged collaborate 0, but tick 0 was asked for"):
        emulation.acknowledge(Ack("iv_0", 0, STAGE_COLLABORATE, 0))
    with pytest.raises(EmulationError, match="acknowledged tick 1, but tick 0 was asked for"):
        emulation.acknowledge(Ack("iv_0", 1, STAGE_TICK, 0))
    with pytest.raises(EmulationError, match="not a vehicle of this run"):
        emulation.acknowledge(Ack("iv_9", 0, STAGE_TICK, 0))
    with pytest.raises(EmulationError, match="unknown stage"):
        emulation.acknowledge(Ack("iv_0", 0, "fuse", 0))


@pytest.mark.parametrize("seed", range(4))
def test_a_vehicle_that_dies_is_left_behind_and_the_rest_is_deterministic(seed: int) -> None:
    """The survivors run to the end whatever the order; what they use of the dead vehicle is what it
    announced, so it depends on where it died, not on the scheduling."""
    rng = np.random.default_rng(seed)
    schedules = _schedules(rng, n_vehicles=4, n_cycles=20)
    victim = f"iv_{int(rng.integers(4))}"
    death = (victim, int(rng.integers(1, 20)))  # of its 22 acknowledgements
    reference = _simulate(schedules, order_seed=0, death=death)
    for order_seed in (1, 2, 3):
        assert _simulate(schedules, order_seed, death=death) == reference
    for receiver, cycles in reference.items():
        if receiver != victim:
            assert len(cycles) == schedules[receiver].n_cycles  # every survivor collaborated on every cycle
    assert len(reference[victim]) < schedules[victim].n_cycles


def test_removing_vehicles_ends_their_part_and_late_acknowledgements_change_nothing() -> None:
    schedules = _schedules(np.random.default_rng(4), n_vehicles=3, n_cycles=4)
    emulation = LockstepEmulation(schedules)
    first = dict(emulation.first_steps())
    assert emulation.remove("iv_1") == [] and emulation.departed == ["iv_1"]
    assert emulation.acknowledge(Ack("iv_1", first["iv_1"].cycle, STAGE_TICK, 0)) == []  # it died after sending this
    assert emulation.remove("iv_1") == []  # twice is once
    assert emulation.in_flight == 2
    for vehicle in ("iv_0", "iv_2"):
        emulation.remove(vehicle)
    assert emulation.done and emulation.emulated_time_ns() is None
    with pytest.raises(EmulationError, match="not a vehicle of this run"):
        emulation.remove("iv_9")


def _lifetimes(rng: np.random.Generator, n_cycles: int) -> tuple[dict[str, CycleSchedule], tuple[str, ...], tuple[str, ...]]:
    """Four vehicles over n_cycles: iv_1 joins a third of the way in, iv_2 leaves at two thirds."""
    schedules = _schedules(rng, n_vehicles=4, n_cycles=n_cycles)
    join, leave = n_cycles // 3, 2 * n_cycles // 3
    joiner, leaver = schedules["iv_1"], schedules["iv_2"]
    schedules["iv_1"] = CycleSchedule(joiner.capture_gps_ns[join:], joiner.start_gps_ns[join:], joiner.end_gps_ns[join:])
    schedules["iv_2"] = CycleSchedule(leaver.capture_gps_ns[:leave], leaver.start_gps_ns[:leave], leaver.end_gps_ns[:leave])
    return schedules, ("iv_1",), ("iv_2",)


@pytest.mark.parametrize("seed", range(4))
def test_joins_and_leaves_keep_what_every_vehicle_uses_independent_of_the_order(seed: int) -> None:
    schedules, joining, leaving = _lifetimes(np.random.default_rng(seed), n_cycles=30)
    reference = _simulate(schedules, 0, joining=joining, leaving=leaving)
    for order_seed in (1, 2, 3):
        assert _simulate(schedules, order_seed, joining=joining, leaving=leaving) == reference
    for vehicle, cycles in reference.items():
        assert len(cycles) == schedules[vehicle].n_cycles  # every vehicle collaborated on every cycle of its lifetime
    joined_ns = int(schedules["iv_1"].end_gps_ns[0])  # its first broadcast
    left_ns = int(schedules["iv_2"].end_gps_ns[-1])  # its last broadcast
    for receiver in ("iv_0", "iv_3"):
        starts = schedules[receiver].start_gps_ns
        uses = [(int(starts[k]), sender) for k, packets in enumerate(reference[receiver]) for sender, _ in packets]
        assert all(start_ns > joined_ns for start_ns, sender in uses if sender == "iv_1")
        assert any(sender == "iv_1" for _, sender in uses) and any(sender == "iv_2" for _, sender in uses)
        # after it left, the leaver sent nothing new: the receivers only count up to its last broadcast
        assert max(start for start, sender in uses if sender == "iv_2") > left_ns


def test_a_joiner_is_held_out_of_every_expected_until_its_first_cycle() -> None:
    schedules, joining, _ = _lifetimes(np.random.default_rng(5), n_cycles=12)
    emulation = LockstepEmulation(schedules, joining)
    first = emulation.first_steps()
    assert "iv_1" not in [vehicle for vehicle, _ in first] and emulation.held("iv_1") and emulation.pop_joined() == []
    # each message with whether the joiner was held when the emulation made it
    messages = [(vehicle, step, True) for vehicle, step in first]
    ticks = dict.fromkeys(schedules, 0)
    while messages:
        vehicle, step, held = messages.pop(0)
        assert vehicle != "iv_1" or not held
        if isinstance(step, Collaborate) or step.collaborate >= 0:
            assert ("iv_1" in step.expected) == (not held)
        stage = STAGE_TICK if isinstance(step, Tick) else STAGE_COLLABORATE
        ticks[vehicle] += isinstance(step, Tick)
        new = emulation.acknowledge(Ack(vehicle, step.cycle, stage, ticks[vehicle] - 1))
        messages += [(target, next_step, emulation.held("iv_1")) for target, next_step in new]
        if emulation.held("iv_1"):
            now_ns = emulation.emulated_time_ns()
            assert now_ns is not None and now_ns < int(schedules["iv_1"].start_gps_ns[0])
    assert emulation.done and ticks["iv_1"] == schedules["iv_1"].n_cycles
    assert emulation.pop_joined() == ["iv_1"] and emulation.pop_joined() == []  # named once


def test_a_vehicle_leaves_only_once_its_timeline_is_done() -> None:
    schedules, _, _ = _lifetimes(np.random.default_rng(6), n_cycles=9)
    emulation = LockstepEmulation(schedules)
    emulation.first_steps()
    with pytest.raises(EmulationError, match="iv_2 cannot leave before its last cycle is acknowledged"):
        emulation.leave("iv_2")
    with pytest.raises(EmulationError, match="joining vehicles \\['iv_9'\\] have no timeline"):
        LockstepEmulation(schedules, ["iv_9"])
