"""LocalClock offset/drift arithmetic, its inverse, the synchronisation error model, and RateGate
scheduling on a fixed grid."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from vehicle_agent.clock import SYNC_DRAW_BLOCK, SYNC_STREAM_KEY, LocalClock, RateGate, SendSpacing
from vehicle_agent.config import SYNC_MODEL_DEFAULTS, AgentConfig, ClockConfig, ClockSyncConfig, SyncModel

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


@pytest.mark.parametrize(
    ("offset_s", "drift_ppm"),
    [(0.0, 0.0), (0.25, 0.0), (-0.1, 37.0), (0.0123, -250.0), (3.0, 1000.0), (-0.5, -0.3)],
)
def test_gps_ns_at_local_inverts_local_ns(offset_s: float, drift_ppm: float) -> None:
    clock = LocalClock(ClockConfig(offset_s=offset_s, drift_ppm=drift_ppm), epoch_gps_ns=EPOCH_NS)
    rng = np.random.default_rng(1)
    for elapsed_ns in [0, 1, -1, 999_999_999, -3_000_000_000, *rng.integers(-(10**13), 10**13, 200).tolist()]:
        gps_ns = EPOCH_NS + int(elapsed_ns)
        local_ns = clock.local_ns(gps_ns)
        assert abs(clock.gps_ns_at_local(local_ns) - gps_ns) <= 1
        # ... and from the local side: the GPS time found reads within 1 ns of the local reading.
        other_local_ns = local_ns + int(rng.integers(-500, 500))
        assert abs(clock.local_ns(clock.gps_ns_at_local(other_local_ns)) - other_local_ns) <= 1
        assert isinstance(clock.gps_ns_at_local(local_ns), int)


def _clock(seed: int = 0, vehicle_id: str = "iv_0", epoch_ns: int = EPOCH_NS, **clock: Any) -> LocalClock:
    sync = clock.pop("sync", {})
    return LocalClock(ClockConfig(**clock, sync=ClockSyncConfig(**sync)), epoch_gps_ns=epoch_ns, seed=seed, vehicle_id=vehicle_id)


def _update_errors_ns(clock: LocalClock, n_updates: int) -> np.ndarray:
    """sync_error_ns at every update instant (the estimate is refreshed there, so no drift term)."""
    interval_ns = int(round(clock.config.sync.effective_update_interval_s * 1e9))
    first_local_ns = clock.local_ns(clock.epoch_gps_ns)
    return np.array([clock.sync_error_ns(clock.gps_ns_at_local(first_local_ns + n * interval_ns)) for n in range(n_updates)], dtype=float)


@pytest.mark.parametrize(("offset_s", "drift_ppm"), [(0.0, 0.0), (0.25, 0.0), (-0.1, 40.0)])
def test_estimate_is_exact_at_the_updates_for_zero_std(offset_s: float, drift_ppm: float) -> None:
    clock = _clock(offset_s=offset_s, drift_ppm=drift_ppm, sync={"model": "custom", "error_std_ms": 0.0, "update_interval_s": 0.5})
    assert np.all(np.abs(_update_errors_ns(clock, 50)) <= 1)  # the 1 ns of the inverse's rounding
    local_ns = clock.local_ns(EPOCH_NS) + 3_000_000_000  # update 6 of the local grid
    assert abs(clock.gps_estimate_ns(local_ns) - clock.gps_ns_at_local(local_ns)) <= 1


def test_a_bias_is_stated_on_top_of_the_true_offset() -> None:
    clock = _clock(offset_s=0.2, sync={"model": "custom", "error_std_ms": 0.0, "bias_ms": 3.5})
    assert np.array_equal(_update_errors_ns(clock, 5), np.full(5, 3_500_000.0))
    assert clock.stated_offset_ns(clock.local_ns(EPOCH_NS + 10**9)) == 200_000_000 + 3_500_000


def test_drift_accrues_between_updates() -> None:
    # 100 ppm, exact estimate at the updates every 10 s: 5 s after an update the estimate is
    # 5 s * 100 ppm = 0.5 ms behind the true offset, and at the next update exact again.
    clock = _clock(drift_ppm=100.0, sync={"model": "custom", "error_std_ms": 0.0, "update_interval_s": 10.0})
    update_gps_ns = clock.gps_ns_at_local(clock.local_ns(EPOCH_NS) + 20_000_000_000)  # update 2
    assert abs(clock.sync_error_ns(update_gps_ns)) <= 1
    assert clock.sync_error_ns(update_gps_ns + 5_000_000_000) == pytest.approx(-500_000, abs=2)
    assert clock.sync_error_ns(update_gps_ns + 9_999_000_000) == pytest.approx(-999_900, abs=2)
    next_update_gps_ns = clock.gps_ns_at_local(clock.local_ns(EPOCH_NS) + 30_000_000_000)
    assert abs(clock.sync_error_ns(next_update_gps_ns)) <= 1
    # The estimate is held: the same stated offset at every reading between two updates.
    readings = [clock.local_ns(update_gps_ns + k * 1_000_000_000) for k in range(10)]
    assert len({clock.stated_offset_ns(r) for r in readings}) == 1


def test_error_statistics_match_the_configured_std() -> None:
    std_ms = 2.0
    clock = _clock(offset_s=0.05, drift_ppm=-3.0, sync={"model": "custom", "error_std_ms": std_ms, "correlation_s": 0.0})
    errors_ms = _update_errors_ns(clock, 4000) / 1e6
    assert errors_ms.std() == pytest.approx(std_ms, rel=0.1)
    assert abs(errors_ms.mean()) < 4 * std_ms / math.sqrt(errors_ms.size)
    lag1 = np.corrcoef(errors_ms[:-1], errors_ms[1:])[0, 1]
    assert abs(lag1) < 0.1  # correlation 0: independent updates


def test_ar1_correlation_and_stationary_std() -> None:
    # rho = exp(-1 s / 5 s) = 0.819 between updates 1 s apart, exp(-3/5) = 0.549 at lag 3.
    clock = _clock(vehicle_id="iv_7", sync={"model": "custom", "error_std_ms": 1.0, "correlation_s": 5.0, "update_interval_s": 1.0})
    errors = _update_errors_ns(clock, 20_000)
    for lag in (1, 3):
        assert np.corrcoef(errors[:-lag], errors[lag:])[0, 1] == pytest.approx(math.exp(-lag / 5.0), abs=0.03)
    assert errors.std() / 1e6 == pytest.approx(1.0, rel=0.1)


def test_infinite_correlation_is_one_error_for_the_run() -> None:
    clock = _clock(sync={"model": "custom", "error_std_ms": 1.0, "correlation_s": math.inf})
    errors = _update_errors_ns(clock, 300)
    assert errors[0] != 0 and np.all(np.abs(errors - errors[0]) <= 1)


def test_draws_are_the_documented_generator_in_update_order() -> None:
    clock = _clock(seed=11, vehicle_id="iv_3", sync={"model": "custom", "error_std_ms": 1.0, "correlation_s": 0.0})
    from netem.hashing import stable_hash

    normals = np.random.Generator(np.random.PCG64(np.random.SeedSequence([11, stable_hash("iv_3"), SYNC_STREAM_KEY]))).standard_normal(10)
    assert np.allclose(_update_errors_ns(clock, 10), normals * 1e6, atol=1.0)


def test_query_order_does_not_change_the_errors() -> None:
    sync = {"model": "ntp"}
    forward = _clock(seed=5, offset_s=0.1, drift_ppm=20.0, sync=sync)
    backward = _clock(seed=5, offset_s=0.1, drift_ppm=20.0, sync=sync)
    gps_times = [EPOCH_NS + k * 7_300_000_000 for k in range(3 * SYNC_DRAW_BLOCK)]  # 3 blocks of 64 s updates
    expected = [forward.sync_error_ns(g) for g in gps_times]
    assert [backward.sync_error_ns(g) for g in reversed(gps_times)] == expected[::-1]
    shuffled = _clock(seed=5, offset_s=0.1, drift_ppm=20.0, sync=sync)
    order = np.random.default_rng(3).permutation(len(gps_times))
    assert {int(i): shuffled.sync_error_ns(gps_times[int(i)]) for i in order} == dict(enumerate(expected))


def test_same_seed_and_vehicle_same_errors_else_different() -> None:
    sync = {"model": "custom", "error_std_ms": 1.0}
    base = _update_errors_ns(_clock(seed=1, vehicle_id="iv_0", sync=sync), 20)
    assert np.array_equal(base, _update_errors_ns(_clock(seed=1, vehicle_id="iv_0", sync=sync), 20))
    for other in (_clock(seed=2, vehicle_id="iv_0", sync=sync), _clock(seed=1, vehicle_id="iv_1", sync=sync)):
        assert not np.array_equal(base, _update_errors_ns(other, 20))


@pytest.mark.parametrize("kind", ["model-none", "offset-unknown"])
def test_no_synchronisation_states_zero(kind: str) -> None:
    sync = {"model": "none" if kind == "model-none" else "ptp"}
    clock = _clock(offset_s=0.3, drift_ppm=10.0, offset_known=kind != "offset-unknown", sync=sync)
    for gps_ns in (EPOCH_NS, EPOCH_NS + 12_345_678_901):
        local_ns = clock.local_ns(gps_ns)
        assert clock.stated_offset_ns(local_ns) == 0
        assert clock.gps_estimate_ns(local_ns) == local_ns
        assert clock.sync_error_ns(gps_ns) == -(local_ns - gps_ns)  # the whole clock error


def test_readings_before_the_first_update_use_it() -> None:
    clock = _clock(offset_s=0.01, sync={"model": "custom", "error_std_ms": 1.0})
    first = clock.stated_offset_ns(clock.local_ns(EPOCH_NS))
    assert clock.stated_offset_ns(clock.local_ns(EPOCH_NS - 5_000_000_000)) == first


@pytest.mark.parametrize(
    ("model", "std_ms", "interval_s"), [("gnss", 0.001, 1.0), ("ptp", 0.001, 0.125), ("ntp", 10.0, 64.0), ("none", 0.0, 1.0)]
)
def test_model_defaults(model: str, std_ms: float, interval_s: float) -> None:
    sync = ClockSyncConfig(model=model)
    assert (sync.effective_error_std_ms, sync.effective_update_interval_s) == (std_ms, interval_s)
    assert sync.effective_correlation_s == SYNC_MODEL_DEFAULTS[SyncModel(model)][1] >= 0
    assert ClockSyncConfig(model=model, error_std_ms=5.0, update_interval_s=2.0).effective_error_std_ms == 5.0
    assert ClockConfig().sync.model is SyncModel.GNSS


def test_default_gnss_error_is_about_a_microsecond() -> None:
    errors = _update_errors_ns(_clock(offset_s=0.02, drift_ppm=5.0), 2000)
    assert 700 < errors.std() < 1300


@pytest.mark.parametrize(
    ("sync", "match"),
    [
        ({"model": "gps"}, "clock.sync.model must be one of"),
        ({"model": "custom"}, "clock.sync.error_std_ms is required"),
        ({"error_std_ms": -1.0}, "clock.sync.error_std_ms must be a non-negative number"),
        ({"error_std_ms": math.nan}, "clock.sync.error_std_ms"),
        ({"error_std_ms": "1"}, "clock.sync.error_std_ms"),
        ({"bias_ms": math.inf}, "clock.sync.bias_ms must be a finite number"),
        ({"bias_ms": True}, "clock.sync.bias_ms"),
        ({"correlation_s": -1.0}, "clock.sync.correlation_s must be"),
        ({"update_interval_s": 0.0}, "clock.sync.update_interval_s must be a positive number"),
        ({"update_interval_s": math.inf}, "clock.sync.update_interval_s"),
    ],
)
def test_sync_validation_names_the_field(sync: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ClockSyncConfig(**sync)


@pytest.mark.parametrize(
    ("clock", "match"),
    [
        ({"offset_s": math.nan}, "clock.offset_s"),
        ({"drift_ppm": -1e6}, "clock.drift_ppm"),
        ({"drift_ppm": "5"}, "clock.drift_ppm"),
        ({"offset_known": 1}, "clock.offset_known"),
    ],
)
def test_clock_validation_names_the_field(clock: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ClockConfig(**clock)


def test_agent_config_reads_the_sync_table_and_names_its_place() -> None:
    base = {
        "run_id": "r",
        "vehicle_id": "iv_0",
        "object_id": 1,
        "scenario_path": "s.npz",
        "router_endpoint": "tcp/1.2.3.4:7447",
        "peers": [],
    }
    config = AgentConfig.from_json({**base, "clock": {"offset_s": 0.1, "sync": {"model": "ntp", "error_std_ms": 50}}})
    assert config.clock.sync == ClockSyncConfig(model=SyncModel.NTP, error_std_ms=50)
    assert AgentConfig.from_json(config.to_json()) == config
    with pytest.raises(ValueError, match=r"agent config.clock.sync: clock.sync.update_interval_s must be a positive"):
        AgentConfig.from_json({**base, "clock": {"sync": {"update_interval_s": -1}}})
    with pytest.raises(ValueError, match=r"agent config.clock.sync.model: 'sundial' is not one of"):
        AgentConfig.from_json({**base, "clock": {"sync": {"model": "sundial"}}})
    with pytest.raises(ValueError, match=r"agent config.clock.sync: unknown keys \['std_ms'\]"):
        AgentConfig.from_json({**base, "clock": {"sync": {"std_ms": 1}}})


def test_clock_seed_must_be_a_non_negative_integer() -> None:
    with pytest.raises(ValueError, match="seed"):
        LocalClock(ClockConfig(), 0, seed=-1)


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


def test_send_spacing_holds_a_send_until_the_spacing_since_the_last_passed() -> None:
    spacing = SendSpacing(25_000_000)
    assert spacing.wait_ns(10**12) == 0  # the first send never waits
    spacing.sent(10**12)
    assert spacing.wait_ns(10**12 + 5_000_000) == 20_000_000  # a catch-up send 5 ms later waits 20 ms
    assert spacing.wait_ns(10**12 + 25_000_000) == 0
    assert spacing.wait_ns(10**12 + 100_000_000) == 0  # the usual 10 Hz send
    spacing.sent(10**12 + 100_000_000)
    assert spacing.wait_ns(10**12 + 110_000_000) == 15_000_000
    with pytest.raises(ValueError, match="spacing"):
        SendSpacing(-1)
