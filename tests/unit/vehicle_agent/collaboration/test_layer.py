"""One collaboration cycle end to end: S nodes from peers, the KF gate on L nodes, output flags.

Targets move at constant velocity; local forecasts, track banks and peer packets are built by
hand so that the expected fused outcome is known: a peer's S-node forecast is its own CV line,
a gated-open L node moves toward an offset share, a gated-closed one keeps its local forecast.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vehicle_agent.codec.packet import ForecastPacket
from vehicle_agent.collaboration.layer import CollaborationLayer, CollaborativeOutput
from vehicle_agent.collaboration.prediction_map import Category
from vehicle_agent.config import FusionConfig
from vehicle_agent.perception.tracker import HISTORY_FRAMES, TrackBank
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.scenario.model import ObjectClass

NS = 1_000_000_000
T_NS = 50 * NS  # the receiver's prediction time (GPS)
STEP_S = 0.1
N_STEPS = 20
QUERY_S = STEP_S * np.arange(1, N_STEPS + 1)
CAR = int(ObjectClass.CAR)
EGO = np.array([0.0, 0.0])
V = np.array([5.0, 0.0])
LOCAL_VAR_M2 = 0.5  # per step and axis: the local forecast is the less certain one
SHARE_VAR_M2 = 0.05
TRACE_HISTORY = 10

Target = tuple[int, tuple[float, float]]  # (track id, xy at T_NS)


def _cv(xy: tuple[float, float], times_s: np.ndarray, offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    return np.asarray(xy) + np.asarray(offset) + np.multiply.outer(times_s, V)


def _local(*targets: Target) -> ForecastSet:
    k = len(targets)
    if k == 0:
        return ForecastSet.empty(T_NS, STEP_S, N_STEPS)
    return ForecastSet(
        prediction_time_ns=T_NS,
        step_s=STEP_S,
        target_id=np.array([t[0] for t in targets], dtype=np.int64),
        target_class=np.full(k, CAR, dtype=np.int64),
        size_m=np.tile([4.5, 1.8, 1.5], (k, 1)),
        state_xy_m=np.array([t[1] for t in targets], dtype=np.float64),
        velocity_mps=np.tile(V, (k, 1)),
        yaw_rad=np.zeros(k),
        mean_xy_m=np.stack([_cv(t[1], QUERY_S) for t in targets]),
        var_xy_m2=np.full((k, N_STEPS, 2), LOCAL_VAR_M2),
    )


def _tracks(*rows: tuple[int, int, float]) -> TrackBank:
    """Track bank for (track id, streak, trace ratio) rows: ratio = trace(P) / running median."""
    k = len(rows)
    if k == 0:
        return TrackBank.empty(TRACE_HISTORY)
    p = np.tile(np.diag([0.01, 0.01, 0.1, 0.1, 0.5, 0.5]), (k, 1, 1))
    trace = float(np.trace(p[0]))
    return TrackBank(
        track_id=np.array([r[0] for r in rows], dtype=np.int64),
        object_class=np.full(k, CAR, dtype=np.int64),
        state=np.zeros((k, 6)),
        covariance=p,
        last_update_ns=np.full(k, T_NS, dtype=np.int64),
        size_m=np.tile([4.5, 1.8, 1.5], (k, 1)),
        yaw_rad=np.zeros(k),
        hits=np.full(k, 10, dtype=np.int64),
        age_frames=np.full(k, 12, dtype=np.int64),
        streak=np.array([r[1] for r in rows], dtype=np.int64),
        cov_trace_history=np.array([[trace / r[2]] * TRACE_HISTORY for r in rows]),
        history_xy_m=np.zeros((k, HISTORY_FRAMES, 2)),
        history_valid=np.zeros(k, dtype=np.int64),
    )


def _packet(sender: str, targets: list[tuple[int, tuple[float, float], tuple[float, float]]], age_s: float = 0.0) -> ForecastPacket:
    """Peer packet of CV targets (id, true xy at T_NS, constant offset) predicted age_s before T_NS."""
    k = len(targets)
    start_s = -age_s  # the peer's prediction time relative to T_NS
    sample_s = start_s + QUERY_S
    forecasts = ForecastSet(
        prediction_time_ns=T_NS - round(age_s * NS),
        step_s=STEP_S,
        target_id=np.array([t[0] for t in targets], dtype=np.int64),
        target_class=np.full(k, CAR, dtype=np.int64),
        size_m=np.tile([4.4, 1.8, 1.5], (k, 1)),
        state_xy_m=np.array([_cv(t[1], np.array([start_s]), t[2])[0] for t in targets]),
        velocity_mps=np.tile(V, (k, 1)),
        yaw_rad=np.zeros(k),
        mean_xy_m=np.stack([_cv(t[1], sample_s, t[2]) for t in targets]),
        var_xy_m2=np.full((k, N_STEPS, 2), SHARE_VAR_M2),
    )
    return ForecastPacket(
        sender_id=sender, sequence=1, gps_send_time_ns=forecasts.prediction_time_ns, sender_pose=(0.0, 0.0, 0.0), forecasts=forecasts
    )


def _row(output: CollaborativeOutput, target_id: int) -> int:
    rows = np.flatnonzero(output.forecasts.target_id == target_id)
    assert rows.size == 1, f"target {target_id} appears {rows.size} times in {output.forecasts.target_id}"
    return int(rows[0])


def _check_flags(output: CollaborativeOutput, local: ForecastSet) -> None:
    """Invariants of the per-node flags whatever the scenario."""
    is_l = output.category == int(Category.L)
    assert set(output.category.tolist()) <= {int(Category.L), int(Category.S)}
    assert not np.any(output.gate_open & ~is_l)  # only L nodes pass the KF gate
    assert not np.any(output.gate_open & ~output.pooled)  # nothing to fuse without shares
    assert np.all(output.pooled[~is_l])  # an S node in the output was created or fed this cycle here
    assert np.all(output.forecasts.target_id[~is_l] < 0) and np.all(output.forecasts.target_id[is_l] >= 0)
    np.testing.assert_array_equal(output.local_mean_xy_m[~is_l], 0.0)
    for row in np.flatnonzero(is_l):
        local_row = int(np.flatnonzero(local.target_id == output.forecasts.target_id[row])[0])
        np.testing.assert_array_equal(output.local_mean_xy_m[row], local.mean_xy_m[local_row])


@pytest.mark.parametrize("method", ["gp", "ivw", "none"])
@pytest.mark.parametrize("age_s", [0.0, 0.05], ids=["peer-same-time", "peer-0.05s-older"])
def test_occluded_target_seen_by_peer_becomes_s_node(method: str, age_s: float) -> None:
    layer = CollaborationLayer(FusionConfig(method=method))
    local = _local((1, (5.0, -3.0)))
    target_xy = (20.0, 6.0)  # occluded for the receiver; the peer sees it
    output = layer.cycle(local, _tracks((1, 0, 1.0)), [_packet("iv_1", [(77, target_xy, (0.0, 0.0))], age_s)], T_NS, EGO)

    _check_flags(output, local)
    assert output.forecasts.n_targets == 2
    s_row = int(np.flatnonzero(output.category == int(Category.S))[0])
    assert output.pooled[s_row] and not output.gate_open[s_row]
    assert output.forecasts.target_class[s_row] == CAR
    np.testing.assert_allclose(output.forecasts.state_xy_m[s_row], target_xy, atol=1e-6)
    # The S forecast follows the peer's CV line on the receiver's query times inside the share's
    # span (an older share ends 0.05 s before the receiver's horizon; the baselines clamp there).
    # IVW bins each sample to a query time within half a step, so it may be off by up to half a
    # step of motion when the share's samples fall between the receiver's query times.
    inside = QUERY_S <= N_STEPS * STEP_S - age_s + 1e-9
    atol = 0.5 * STEP_S * float(np.linalg.norm(V)) + 1e-6 if method == "ivw" and age_s > 0 else 0.05
    np.testing.assert_allclose(output.forecasts.mean_xy_m[s_row][inside], _cv(target_xy, QUERY_S[inside]), atol=atol)
    assert np.all(output.forecasts.var_xy_m2[s_row] > 0.0)
    assert output.counters["s_nodes_created"] == 1 and output.counters["fused_s"] == 1


def test_s_node_carried_to_next_cycle_without_shares() -> None:
    layer = CollaborationLayer(FusionConfig(method="none"))
    target_xy = (20.0, 6.0)
    layer.cycle(_local(), _tracks(), [_packet("iv_1", [(77, target_xy, (0.0, 0.0))])], T_NS, EGO)

    # Next prediction one step later, no packet: the S node's forecast is shifted onto the new t_i.
    later = ForecastSet.empty(T_NS + round(STEP_S * NS), STEP_S, N_STEPS)
    output = layer.cycle(later, _tracks(), [], T_NS + round(STEP_S * NS), EGO)

    assert output.forecasts.n_targets == 1 and output.category[0] == int(Category.S) and not output.pooled[0]
    np.testing.assert_allclose(output.forecasts.state_xy_m[0], _cv(target_xy, np.array([STEP_S]))[0], atol=1e-9)
    np.testing.assert_allclose(output.forecasts.mean_xy_m[0], _cv(target_xy, QUERY_S + STEP_S), atol=1e-9)


def _coasting_and_tracked(method: str, offset_y_m: float = 1.0) -> tuple[CollaborativeOutput, ForecastSet]:
    """Track 1 coasts (streak 2), track 2 is well tracked (streak 0, ratio 1); the peer's shares of
    both are offset by offset_y_m in y (1 m: inside the 3 m and Mahalanobis gates)."""
    layer = CollaborationLayer(FusionConfig(method=method, min_streak=1, cov_ratio=1.5))
    local = _local((1, (10.0, 0.0)), (2, (10.0, 10.0)))
    packet = _packet("iv_1", [(51, (10.0, 0.0), (0.0, offset_y_m)), (52, (10.0, 10.0), (0.0, offset_y_m))])
    output = layer.cycle(local, _tracks((1, 2, 1.0), (2, 0, 1.0)), [packet], T_NS, EGO)
    _check_flags(output, local)
    return output, local


def test_coasting_l_node_moves_toward_offset_share() -> None:
    output, local = _coasting_and_tracked("gp")
    row = _row(output, 1)
    assert output.category[row] == int(Category.L) and output.pooled[row] and output.gate_open[row]
    shift = output.forecasts.mean_xy_m[row] - local.mean_xy_m[0]
    # Toward the (10x more certain) share, never past it; along x nothing to correct.
    assert np.all(shift[:, 1] > 0.5) and np.all(shift[:, 1] <= 1.0 + 1e-6)
    np.testing.assert_allclose(shift[:, 0], 0.0, atol=0.05)
    assert np.all(output.forecasts.var_xy_m2[row] <= LOCAL_VAR_M2 + 1e-12)
    assert output.counters["fused_l"] == 1 and output.counters["shares_matched"] == 2


@pytest.mark.parametrize("method", ["gp", "ivw", "none"])
def test_well_tracked_l_node_keeps_local_forecast(method: str) -> None:
    output, local = _coasting_and_tracked(method)
    row = _row(output, 2)
    assert output.category[row] == int(Category.L) and output.pooled[row] and not output.gate_open[row]
    np.testing.assert_array_equal(output.forecasts.mean_xy_m[row], local.mean_xy_m[1])
    np.testing.assert_array_equal(output.forecasts.var_xy_m2[row], local.var_xy_m2[1])


def test_method_none_leaves_gated_open_l_forecast_unchanged() -> None:
    output, local = _coasting_and_tracked("none")
    row = _row(output, 1)
    assert output.gate_open[row]  # the gate is the layer's decision, whatever the fuser
    np.testing.assert_array_equal(output.forecasts.mean_xy_m[row], local.mean_xy_m[0])
    np.testing.assert_array_equal(output.forecasts.var_xy_m2[row], local.var_xy_m2[0])


@pytest.mark.parametrize(
    ("streak", "ratio", "gate_open"),
    [(0, 1.0, False), (1, 1.0, True), (0, 1.49, False), (0, 1.5, True), (0, 3.0, True)],
    ids=["tracked", "streak-at-min", "ratio-below", "ratio-at-threshold", "ratio-above"],
)
def test_kf_gate_by_streak_or_covariance_ratio(streak: int, ratio: float, gate_open: bool) -> None:
    layer = CollaborationLayer(FusionConfig(method="gp", min_streak=1, cov_ratio=1.5))
    local = _local((1, (10.0, 0.0)))
    output = layer.cycle(local, _tracks((1, streak, ratio)), [_packet("iv_1", [(51, (10.0, 0.0), (0.0, 1.0))])], T_NS, EGO)
    _check_flags(output, local)
    assert output.gate_open.tolist() == [gate_open]
    moved = not np.array_equal(output.forecasts.mean_xy_m[0], local.mean_xy_m[0])
    assert moved is gate_open


def test_unpooled_l_node_keeps_local_forecast_even_when_gate_open() -> None:
    layer = CollaborationLayer(FusionConfig(method="gp"))
    local = _local((1, (10.0, 0.0)))
    output = layer.cycle(local, _tracks((1, 5, 3.0)), [], T_NS, EGO)
    _check_flags(output, local)
    assert output.pooled.tolist() == [False] and output.gate_open.tolist() == [False]
    np.testing.assert_array_equal(output.forecasts.mean_xy_m[0], local.mean_xy_m[0])


def test_kf_gate_matches_the_track_bank_definition() -> None:
    # the compiled gate recomputes trace(P) and the running median: check both against TrackBank
    rng = np.random.default_rng(3)
    bank = _tracks(*[(100 + i, int(rng.integers(0, 6)), float(rng.uniform(0.3, 3.0))) for i in range(12)])
    history = rng.uniform(0.5, 2.0, bank.cov_trace_history.shape)
    history[rng.uniform(size=history.shape) < 0.4] = np.nan  # partly filled histories
    history[0] = np.nan  # nothing filled yet: the ratio test is closed
    bank = dataclasses.replace(bank, cov_trace_history=history, covariance=bank.covariance * rng.uniform(0.5, 2.0, (12, 1, 1)))
    config = FusionConfig(enabled=True, method="ivw")
    layer = CollaborationLayer(config)
    node_ids = np.array([105, 100, 999, 111, 103, -1], dtype=np.int64)
    ratio = bank.cov_trace / np.maximum(bank.cov_trace_median, 1e-12)
    expected_open = (bank.streak >= config.min_streak) | (ratio >= config.cov_ratio)
    expected = np.array([expected_open[list(bank.track_id).index(t)] if t in bank.track_id else False for t in node_ids])
    np.testing.assert_array_equal(layer._gate(bank, node_ids), expected)
    assert expected.any() and not expected.all()


@pytest.mark.parametrize("method", ["gp", "gp-exact"])
@pytest.mark.parametrize("age_s", [0.1, 0.037, 0.163])
def test_out_of_phase_agreeing_share_leaves_a_gated_open_forecast_unchanged(method: str, age_s: float) -> None:
    """A coasting L node (gate open) and a peer, out of phase by age_s, forecasting the same
    trajectory: its samples are compared with the local forecast at their own times (from the
    track's state at t = 0), so nothing moves (the old clamped comparison read a false residual of
    speed x age here, 0.5 m at 5 m/s)."""
    layer = CollaborationLayer(FusionConfig(method=method))
    local = _local((1, (10.0, 3.0)))
    output = layer.cycle(local, _tracks((1, 5, 1.0)), [_packet("iv_9", [(7, (10.0, 3.0), (0.0, 0.0))], age_s=age_s)], T_NS, EGO)
    row = _row(output, 1)
    assert output.gate_open[row] and output.pooled[row]
    np.testing.assert_allclose(output.forecasts.mean_xy_m[row], local.mean_xy_m[0], atol=0.01)


@pytest.mark.parametrize(("forecast_var_m2", "pooled_into_l"), [(0.001, False), (2.0, True)], ids=["confident-track", "uncertain-track"])
def test_association_gates_l_nodes_by_their_own_forecasts_certainty(forecast_var_m2: float, pooled_into_l: bool) -> None:
    """An L node's state variance in the Mahalanobis gate is the filter's P (here 2 m^2, which
    overstates the error as raw Kalman variances do) but never more than its track's own one-step
    forecast variance: a confident track does not take a neighbour's share 1.7 m away (that share
    becomes an S node); an uncertain one does."""
    layer = CollaborationLayer(FusionConfig(method="gp"))
    local = _local((1, (10.0, 0.0)))
    local = dataclasses.replace(local, var_xy_m2=np.full_like(local.var_xy_m2, forecast_var_m2))
    tracks = _tracks((1, 5, 1.0))
    tracks = dataclasses.replace(tracks, covariance=tracks.covariance * 200.0)  # P[0, 0] = 2 m^2
    output = layer.cycle(local, tracks, [_packet("iv_1", [(51, (10.0, 0.0), (0.0, 1.7))])], T_NS, EGO)
    _check_flags(output, local)
    row = _row(output, 1)
    assert bool(output.pooled[row]) is pooled_into_l
    assert output.counters["s_nodes_created"] == (0 if pooled_into_l else 1)
    assert output.forecasts.n_targets == (1 if pooled_into_l else 2)


def test_s_nodes_are_counted_by_their_latest_sender_and_expire_without_shares() -> None:
    layer = CollaborationLayer(FusionConfig(method="none"))  # map.s_expiry_cycles = 3
    both, only_1 = (20.0, 6.0), (-20.0, 8.0)
    packets = [_packet("iv_1", [(77, both, (0.0, 0.0)), (78, only_1, (0.0, 0.0))]), _packet("iv_2", [(5, both, (0.0, 0.0))])]
    layer.cycle(_local(), _tracks(), packets, T_NS, EGO)
    assert layer.s_nodes_by_last_sender() == {"iv_1": 1, "iv_2": 1}  # iv_2's share of the common target came last
    counts = []
    for k in range(1, 6):  # iv_1 falls silent; iv_2 keeps sharing the common target
        t_ns = T_NS + round(k * STEP_S * NS)
        share = dataclasses.replace(_packet("iv_2", [(5, both, (0.0, 0.0))], age_s=-k * STEP_S), sequence=1 + k)
        layer.cycle(ForecastSet.empty(t_ns, STEP_S, N_STEPS), _tracks(), [share], t_ns, EGO)
        counts.append(layer.s_nodes_by_last_sender().get("iv_1", 0))
    assert counts == [1, 1, 1, 1, 0]  # unmatched in cycles 1-4, more than 3: gone at the start of cycle 5
    assert layer.s_nodes_by_last_sender()["iv_2"] == 1
