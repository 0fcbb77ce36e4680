"""LocalClock offset/drift arithmetic and RateGate scheduling on a fixed grid."""

from __future__ import annotations

import pytest

from vehicle_agent.clock import LocalClock, RateGate
from vehicle_agent.config import ClockConfig

EPOCH_NS = 1_600_000_000_000_000_000
TICK_NS = 100_000_000  # 10 Hz


@pytest.mark.parametrize(
    ("offset_s", "drift_ppm", "elapsed_ns", "expected_error_ns"),
    [
        (0.0, 0.0, 5_000_000_000, 0),
        (0.25, 0.0, 5_000_000_000, 250_000_000),
        (-0.1, 0.0, 0, -100_000_000),
        # 100 ppm over 10 s = 1 ms, on top of the 250 ms offset.
        (0.25, 100.0, 10_000_000_000, 251_000_000),
        # -20 ppm over 60 s = -1.2 ms.
        (0.0, -20.0, 60_000_000_000, -1_200_000),
        # Before the epoch the drift term changes sign: 50 ppm over -2 s = -100 us.
        (0.0, 50.0, -2_000_000_000, -100_000),
        # Sub-nanosecond errors round: 1 ppm over 1.4 us = 1.4 ps -> 0.
        (0.0, 1.0, 1_400, 0),
    ],
    ids=["ideal", "offset", "negative-offset", "offset-and-drift", "negative-drift", "before-epoch", "rounds"],
)
def test_local_clock_offset_and_drift(offset_s: float, drift_ppm: float, elapsed_ns: int, expected_error_ns: int) -> None:
    clock = LocalClock(ClockConfig(offset_s=offset_s, drift_ppm=drift_ppm), epoch_gps_ns=EPOCH_NS)
    gps_ns = EPOCH_NS + elapsed_ns
    assert clock.local_ns(gps_ns) == gps_ns + expected_error_ns


def test_local_clock_returns_int() -> None:
    clock = LocalClock(ClockConfig(offset_s=0.0123, drift_ppm=3.3), epoch_gps_ns=0)
    assert isinstance(clock.local_ns(123_456_789), int)


def _due_ticks(rate_hz: float, n_ticks: int, start_ns: int = 0, tick_ns: int = TICK_NS) -> list[int]:
    gate = RateGate(rate_hz)
    return [i for i in range(n_ticks) if gate.due(start_ns + i * tick_ns)]


@pytest.mark.parametrize(("rate_hz", "every"), [(10.0, 1), (5.0, 2), (2.5, 4), (1.0, 10)], ids=["10Hz", "5Hz", "2.5Hz", "1Hz"])
def test_rate_gate_on_10hz_ticks(rate_hz: float, every: int) -> None:
    assert _due_ticks(rate_hz, 40) == list(range(0, 40, every))


@pytest.mark.parametrize("start_ns", [0, 1_234_567_891, EPOCH_NS], ids=["zero", "unaligned", "gps-epoch"])
def test_first_reading_is_due_and_anchors_the_grid(start_ns: int) -> None:
    assert _due_ticks(5.0, 10, start_ns=start_ns) == [0, 2, 4, 6, 8]


@pytest.mark.parametrize(("rate_hz", "every"), [(10.0, 1), (5.0, 2), (2.5, 4)], ids=["10Hz", "5Hz", "2.5Hz"])
def test_rate_gate_does_not_drift_over_1000_ticks(rate_hz: float, every: int) -> None:
    assert _due_ticks(rate_hz, 1000, start_ns=EPOCH_NS) == list(range(0, 1000, every))


def test_non_divisor_rate_stays_on_its_grid() -> None:
    # 3 Hz slots at 0, 333.3, 666.7 ms, ... are first reached by the 10 Hz ticks 0, 4, 7 of every
    # second. Scheduling "one period after the last due tick" would drift to every 4th tick (250).
    due = _due_ticks(3.0, 1000)
    assert len(due) == 300
    assert due == [10 * second + r for second in range(100) for r in (0, 4, 7)]


def test_reading_within_the_slack_early_counts_as_due() -> None:
    gate = RateGate(10.0)  # slack 5% of 100 ms = 5 ms
    assert gate.due(0)
    assert gate.due(TICK_NS - 4_900_000)  # 4.9 ms early: within the slack
    assert not gate.due(2 * TICK_NS - 5_100_000)  # 5.1 ms early: not yet
    assert gate.due(2 * TICK_NS)
    assert RateGate(1000.0).slack_ns == 500_000  # fast rates keep the 0.5 ms rounding slack


def test_gap_in_ticks_fires_once_and_resumes_on_grid() -> None:
    gate = RateGate(5.0)
    assert gate.due(0)
    assert gate.due(1_000_000_000)  # a 1 s stall: due once, no burst of missed slots
    assert not gate.due(1_100_000_000)
    assert gate.due(1_200_000_000)


def test_same_reading_twice_is_due_once() -> None:
    gate = RateGate(10.0)
    assert gate.due(5 * TICK_NS)
    assert not gate.due(5 * TICK_NS)


@pytest.mark.parametrize(
    ("rate_hz", "period_ns"), [(10.0, 100_000_000), (3.0, 333_333_333), (30.0, 33_333_333)], ids=["10Hz", "3Hz", "30Hz"]
)
def test_period_ns(rate_hz: float, period_ns: int) -> None:
    assert RateGate(rate_hz).period_ns == period_ns


def test_rate_gate_takes_frames_stamped_up_to_the_slack_before_their_slot() -> None:
    # Real 10 Hz logs stamp sweeps about +-1 ms off the grid: none of them may be skipped.
    gate = RateGate(10.0)
    jitter_ns = [0, -1_050_000, 300_000, -900_000, 600_000, -4_000_000]
    stamps = [k * 100_000_000 + j for k, j in enumerate(jitter_ns)]
    assert [gate.due(t) for t in stamps] == [True] * len(stamps)
    assert not gate.due(stamps[-1] + 50_000_000)  # half a period later: not due
    assert not RateGate(10.0, next_due_ns=100_000_000).due(100_000_000 - 5_100_000)  # beyond the 5 ms slack
