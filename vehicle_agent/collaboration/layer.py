"""The collaboration layer of one aggregating vehicle: one cycle per local prediction.

cycle = advance S nodes to t_i -> Algorithm 1 (local forecasts) -> for each received packet:
align + associate + Algorithm 2 -> fuse (KF gate + residual GP for L, GP for S, one fuser call)
-> reset pools. The fused map is returned on the receiver's own prediction timeline. Every step
works on the map's node table as a whole (numpy over nodes, or one compiled numba kernel where a
cycle's handful of small arrays made numpy's per-call overhead the cost), none loops over nodes
in Python. The kernels are cached on disk and loaded in the background from the moment the layer
is built (`vehicle_agent.compiled.start_warm_up`); the agent waits for them before it declares
itself ready (`wait_for_kernels`), else the first cycle does.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import operator
import time
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
from numba import njit

from vehicle_agent import compiled
from vehicle_agent.codec.packet import ForecastPacket
from vehicle_agent.collaboration import prediction_map
from vehicle_agent.collaboration.alignment import align_packet, clock_time_var_s2
from vehicle_agent.collaboration.association import associate
from vehicle_agent.collaboration.fusion import LocalNodes, SharedNodes, make_fuser
from vehicle_agent.collaboration.prediction_map import Category, NodeTable, PredictionMap
from vehicle_agent.collaboration.recording import CycleRecorder
from vehicle_agent.compiled import kernel_array
from vehicle_agent.config import AssociationGate, FusionConfig
from vehicle_agent.perception.tracker import TrackBank
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.scenario.model import NS_PER_S
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt


@dataclasses.dataclass(frozen=True, eq=False)
class CollaborativeOutput:
    """The fused map of one cycle (K nodes) and the per-node flags the evaluation needs."""

    forecasts: ForecastSet  # fused forecasts of every node (L: local where nothing fused)
    category: npt.NDArray[np.int8]  # (K,) Category values
    pooled: NDArrayBool  # (K,) the node received shares this cycle
    gate_open: NDArrayBool  # (K,) L nodes fused by the residual GP
    local_mean_xy_m: NDArrayFloat  # (K, H, 2) local forecast (zeros for S nodes)
    local_var_xy_m2: NDArrayFloat  # (K, H, 2) its variance (ones for S nodes)
    runtime_s: float
    counters: dict[str, int]
    kernel_wait_s: float = 0.0  # of runtime_s: waiting for the compiled kernels to load (the first cycle)


class CollaborationLayer:
    def __init__(self, config: FusionConfig, name: str = "", own_clock_std_s: float = 0.0) -> None:
        """name: the vehicle's, for the fusion recording (`recording.RECORD_ENV`); own_clock_std_s:
        the accuracy of the vehicle's own GPS-time estimate (its sync model's), which every share's
        alignment also carries."""
        self.config = config
        self.own_clock_std_s = own_clock_std_s
        self.map = PredictionMap(config.map)
        self.fuser = make_fuser(config.method)
        self._warm_up = compiled.start_warm_up(warm_up_steps(config.method))
        self._removals_forgotten = 0
        self.counters: collections.Counter[str] = collections.Counter()
        self.recorder = CycleRecorder.from_environment(name)
        self._s_last_sender: dict[int, str] = {}  # S node uid -> the sender of the latest share it pooled

    def wait_for_kernels(self) -> float:
        """Block until the compiled kernels are loaded (or compiled); the seconds waited. The agent
        calls this before it declares itself ready; a layer used without it waits in its first cycle."""
        if self._warm_up is None:
            return 0.0
        started = time.perf_counter()
        self._warm_up.join()
        self._warm_up = None
        return time.perf_counter() - started

    def cycle(
        self, local: ForecastSet, tracks: TrackBank, packets: list[ForecastPacket], prediction_time_gps_ns: int, ego_xy_m: NDArrayFloat
    ) -> CollaborativeOutput:
        """Run one collaboration cycle at the receiver's prediction time (GPS estimate).

        `local` must be the forecasts of `tracks` in the same row order (as the predictors make them).
        """
        started = time.perf_counter()
        kernel_wait_s = self.wait_for_kernels()  # 0 unless this is the first cycle and they are still loading
        query_s = np.arange(1, local.n_steps + 1, dtype=np.float64) * local.step_s
        self._advance_shared_nodes(prediction_time_gps_ns, local.step_s)
        # A node's current-state variance gates association (Mahalanobis): the filter's raw P, but
        # never looser than the track's own (calibrated) one-step forecast, which the filtered
        # state is at least as certain as. Raw P overstates the error several times over
        # (prediction/kalman_calibration.py), which let a neighbour's share 1.7 m away through.
        track_var = np.empty((len(tracks), 2))
        track_var[:, 0], track_var[:, 1] = tracks.covariance[:, 0, 0], tracks.covariance[:, 1, 1]
        if local.n_steps:
            track_var = np.minimum(track_var, local.var_xy_m2[:, 0])
        self.map.update_by_predictor(local, track_var)
        for packet in packets:
            if packet.forecasts.n_targets == 0:
                self.counters["empty_packets"] += 1
                continue
            time_var_s2 = clock_time_var_s2(packet.clock_std_ns, self.own_clock_std_s, self.config.unsynchronised_clock_std_ms / 1e3)
            shares = align_packet(packet, prediction_time_gps_ns, time_var_s2)
            if shares is None:
                self.counters["stale_packets"] += 1  # every sample older than t_i
                continue
            matched, created = self.map.update_by_association(shares, ego_xy_m)
            self.counters["shares_matched"] += matched
            self.counters["s_nodes_created"] += created
            self.counters["shares_unused"] += shares.n_targets - matched - created

        self._note_s_senders()
        rows = self.map.rows
        is_l = rows.category == int(Category.L)
        # 1-D masks: ndarray.nonzero, the indices np.flatnonzero gives without its two Python calls
        fuse_l = (is_l & rows.pooled & self._gate(tracks, rows.track_id)).nonzero()[0]
        fuse_s = (~is_l & rows.pooled).nonzero()[0]
        inputs = self.map.gather_fusion_inputs(fuse_l, fuse_s)
        pools_s = inputs.shared
        # L nodes: their ego forecast as a function of time from the track's current state at t = 0,
        # which the residual GP corrects toward the pooled shares (paper, "Fusion for Category L");
        # S nodes: their pools alone
        local_nodes = LocalNodes(
            rows.uid[fuse_l].tolist(), rows.state_xy_m[fuse_l], rows.local_mean_xy_m[fuse_l], rows.local_var_xy_m2[fuse_l], inputs.local
        )
        shared_nodes = SharedNodes(rows.uid[fuse_s].tolist(), inputs.shared_pooled)
        fused = self.fuser.fuse_cycle(query_s, local_nodes, shared_nodes)
        if self.recorder is not None:
            self.recorder.record(self.fuser.name, query_s, local_nodes, shared_nodes, fused, (rows.uid[fuse_l], rows.uid[fuse_s]))
        # L nodes: fused where the gate opened, else their local forecast; S nodes: their fused
        # forecast, whose variance never claims more certainty than all shares together (a GP
        # fitted to near-constant shares can report ~0: the inverse-variance sum of their smallest
        # variances is the floor), and their pooled current state. One compiled pass.
        table = _table_arrays(rows)  # the same arrays for _commit and _output: both work on them in place
        _commit(
            table,
            CycleResult(
                fuse_l,
                kernel_array(fused.local_mean_xy_m),
                kernel_array(fused.local_var_xy_m2),
                fuse_s,
                kernel_array(fused.shared_mean_xy_m),
                kernel_array(fused.shared_var_xy_m2),
                inputs.shared_variance_floor,
                pools_s.state_xy_m,
                pools_s.state_var_xy_m2,
            ),
            int(prediction_time_gps_ns),
            int(Category.L),
        )
        self.counters["fused_l"] += fuse_l.size
        self.counters["fused_s"] += fuse_s.size
        self.counters["s_nodes_expired"] = self.map.s_nodes_expired

        gate_open = np.zeros(len(rows), dtype=bool)
        gate_open[fuse_l] = True
        output = self._output(rows, table, gate_open, local, started)
        self.map.reset_pools()
        if self.map.removals != self._removals_forgotten:  # cached keys are live until a node leaves
            self.fuser.forget(set(self.map.rows.uid.tolist()))
            self._removals_forgotten = self.map.removals
        return dataclasses.replace(output, kernel_wait_s=kernel_wait_s) if kernel_wait_s else output

    def _note_s_senders(self) -> None:
        """Remember, per S node, whose share it pooled last (the latest packet's sender wins)."""
        rows = self.map.rows
        is_s = rows.category == int(Category.S)
        for sender, node_rows in self.map.pooled_senders():
            for uid in rows.uid[node_rows[is_s[node_rows]]].tolist():
                self._s_last_sender[uid] = sender

    def s_nodes_by_last_sender(self) -> collections.Counter[str]:
        """The map's S nodes counted by the sender of the latest share each pooled: a peer's count
        falls to 0 within s_expiry_cycles of its last share (Algorithm 1), unless another peer
        shares the same targets."""
        rows = self.map.rows
        live = set(rows.uid[rows.category == int(Category.S)].tolist())
        self._s_last_sender = {uid: sender for uid, sender in self._s_last_sender.items() if uid in live}
        return collections.Counter(self._s_last_sender.values())

    def _gate(self, tracks: TrackBank, track_id: NDArrayInt) -> NDArrayBool:
        """KF gate of the tracks `track_id` (NO_TRACK: closed): streak >= lambda_min_streak or
        trace / running median >= lambda_cov_ratio."""
        if not len(tracks):
            return np.zeros(track_id.shape, dtype=bool)
        # TrackBank.cov_trace / cov_trace_median in the same pass (the median's numpy sort was
        # most of this step's time); tests check it against the TrackBank properties
        return _kf_gate(
            kernel_array(track_id, np.int64),
            kernel_array(tracks.track_id, np.int64),
            kernel_array(tracks.covariance),
            kernel_array(tracks.cov_trace_history),
            kernel_array(tracks.streak, np.int64),
            int(self.config.min_streak),
            float(self.config.cov_ratio),
        )

    def _advance_shared_nodes(self, now_gps_ns: int, step_s: float) -> None:
        """Move S nodes' fused forecasts onto the new prediction time (for association and output).

        Fused forecasts live on the receiver's own timeline (samples at (k + 1) * step_s), so
        one interpolation on that uniform grid serves every S node; past the last sample the
        forecast is extended with its final velocity.
        """
        r = self.map.rows
        if len(r) and self.map.n_steps:
            _advance_kernel(
                r.category, r.has_fused, r.fused_time_ns, r.state_xy_m, r.fused_mean_xy_m, int(now_gps_ns), float(step_s), int(Category.S)
            )

    def _output(
        self, rows: NodeTable, table: TableArrays, gate_open: NDArrayBool, local: ForecastSet, started: float
    ) -> CollaborativeOutput:
        if not rows.has_fused.any():
            h = local.n_steps
            return CollaborativeOutput(
                forecasts=ForecastSet.empty(local.prediction_time_ns, local.step_s, h),
                category=np.zeros(0, dtype=np.int8),
                pooled=np.zeros(0, dtype=bool),
                gate_open=np.zeros(0, dtype=bool),
                local_mean_xy_m=np.zeros((0, h, 2)),
                local_var_xy_m2=np.ones((0, h, 2)),
                runtime_s=time.perf_counter() - started,
                counters=dict(self.counters),
            )
        # the rows with a fused forecast, gathered in one compiled pass (a dozen fancy indexings)
        target_id, target_class, size, state, velocity, yaw, mean, var, category, pooled, gate, local_mean, local_var = _live_rows(
            table, gate_open, float(local.step_s), int(Category.L)
        )
        forecasts = ForecastSet(
            prediction_time_ns=local.prediction_time_ns,
            step_s=local.step_s,
            target_id=target_id,
            target_class=target_class,
            size_m=size,
            state_xy_m=state,
            velocity_mps=velocity,
            yaw_rad=yaw,
            mean_xy_m=mean,
            var_xy_m2=var,
        )
        return CollaborativeOutput(
            forecasts=forecasts,
            category=category,
            pooled=pooled,
            gate_open=gate,
            local_mean_xy_m=local_mean,
            local_var_xy_m2=local_var,
            runtime_s=time.perf_counter() - started,
            counters=dict(self.counters),
        )


def warm_up_steps(method: str) -> tuple[str, ...]:
    """The `vehicle_agent.compiled` warm-up steps a layer with this fuser needs."""
    return ("collaboration", "gp-fusion") if method.startswith("gp") else ("collaboration",)


@compiled.warm_up_step("collaboration")
def warm_up_kernels() -> None:
    """Load (or compile) the layer's kernels, the map's and association's, with the argument types
    of a real cycle."""
    _kf_gate(
        np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64), np.ones((1, 6, 6)), np.ones((1, 2)), np.zeros(1, dtype=np.int64), 1, 1.0
    )
    t = NodeTable.blank(1, 1)
    _live_rows(_table_arrays(t), t.pooled, 0.1, int(Category.L))
    none, results, pairs = np.zeros(0, dtype=np.int64), np.zeros((0, 1, 2)), np.zeros((0, 2))
    _commit(_table_arrays(t), CycleResult(none, results, results, none, results, results, pairs, pairs, pairs), 0, int(Category.L))
    _advance_kernel(
        np.zeros(0, dtype=np.int8),
        np.zeros(0, dtype=bool),
        np.zeros(0, dtype=np.int64),
        np.zeros((0, 2)),
        np.zeros((0, 1, 2)),
        0,
        0.1,
        int(Category.S),
    )
    xy = np.zeros((1, 2))
    associate(xy, np.ones((1, 2)), np.zeros(1, dtype=np.int64), xy, np.ones((1, 2)), np.zeros(1, dtype=np.int64), AssociationGate())
    prediction_map.warm_up_kernels()


class TableArrays(NamedTuple):
    """The node table's arrays as the cycle's kernels read and write them."""

    category: npt.NDArray[np.int8]
    track_id: NDArrayInt
    uid: NDArrayInt
    object_class: NDArrayInt
    size_m: NDArrayFloat
    yaw_rad: NDArrayFloat
    state_xy_m: NDArrayFloat
    state_var_xy_m2: NDArrayFloat
    has_local: NDArrayBool
    local_mean_xy_m: NDArrayFloat
    local_var_xy_m2: NDArrayFloat
    has_fused: NDArrayBool
    fused_mean_xy_m: NDArrayFloat
    fused_var_xy_m2: NDArrayFloat
    fused_time_ns: NDArrayInt
    pooled: NDArrayBool


_TABLE_FIELDS = operator.attrgetter(*TableArrays._fields)  # all of them in one C call


def _table_arrays(rows: NodeTable) -> TableArrays:
    return TableArrays(*_TABLE_FIELDS(rows))


class CycleResult(NamedTuple):
    """One cycle's fused rows for `_commit`."""

    local_rows: NDArrayInt  # (N_L,) rows fused as Category L
    local_mean: NDArrayFloat  # (N_L, H, 2)
    local_var: NDArrayFloat
    shared_rows: NDArrayInt  # (N_S,)
    shared_mean: NDArrayFloat  # (N_S, H, 2)
    shared_var: NDArrayFloat
    shared_var_floor: NDArrayFloat  # (N_S, 2)
    shared_state: NDArrayFloat  # (N_S, 2) pooled current state
    shared_state_var: NDArrayFloat


@njit(cache=True, nogil=True)
def _kf_gate(node_track_id, track_id, p, trace_history, streak, min_streak, cov_ratio):
    """(N,) KF gate of each node's track (the first track with its id; closed where none): streak
    >= min_streak or trace(P) / running median of the trace history (NaN = not filled yet; the
    median of the filled part, `TrackBank.cov_trace_median`) >= cov_ratio."""
    n_tracks, n_hist = trace_history.shape
    open_ = np.empty(n_tracks, dtype=np.bool_)
    filled = np.empty(max(n_hist, 1))
    for j in range(n_tracks):
        trace = 0.0
        for i in range(p.shape[1]):
            trace += p[j, i, i]
        count = 0
        for v in trace_history[j]:
            if not math.isnan(v):  # insertion sort of the filled values
                q = count
                while q > 0 and filled[q - 1] > v:
                    filled[q] = filled[q - 1]
                    q -= 1
                filled[q] = v
                count += 1
        ratio_open = False
        if count:
            median = 0.5 * (filled[(count - 1) // 2] + filled[count // 2])
            ratio_open = trace / max(median, 1e-12) >= cov_ratio
        open_[j] = streak[j] >= min_streak or ratio_open
    out = np.zeros(node_track_id.size, dtype=np.bool_)
    for i in range(node_track_id.size):
        for j in range(n_tracks):
            if track_id[j] == node_track_id[i]:
                out[i] = open_[j]
                break
    return out


@njit(cache=True, nogil=True)
def _commit(table, result, now_ns, l_category):
    """Write one cycle's fusion results into the node table's arrays (see `CollaborationLayer.cycle`)."""
    category, has_fused, fused_mean, fused_var = table.category, table.has_fused, table.fused_mean_xy_m, table.fused_var_xy_m2
    h = fused_mean.shape[1]
    for r in range(category.size):
        if category[r] == l_category:
            has_fused[r] = True
            for k in range(h):
                for c in range(2):
                    fused_mean[r, k, c] = table.local_mean_xy_m[r, k, c]
                    fused_var[r, k, c] = table.local_var_xy_m2[r, k, c]
    for q in range(result.local_rows.size):
        r = result.local_rows[q]
        for k in range(h):
            for c in range(2):
                fused_mean[r, k, c] = result.local_mean[q, k, c]
                fused_var[r, k, c] = result.local_var[q, k, c]
    for q in range(result.shared_rows.size):
        r = result.shared_rows[q]
        has_fused[r] = True
        for c in range(2):
            table.state_xy_m[r, c] = result.shared_state[q, c]
            table.state_var_xy_m2[r, c] = result.shared_state_var[q, c]
            for k in range(h):
                fused_mean[r, k, c] = result.shared_mean[q, k, c]
                fused_var[r, k, c] = max(result.shared_var[q, k, c], result.shared_var_floor[q, c])
    for r in range(category.size):
        if category[r] == l_category or (has_fused[r] and table.pooled[r]):
            table.fused_time_ns[r] = now_ns


@njit(cache=True, nogil=True)
def _live_rows(table, gate_open, step_s, l_category):
    """The output arrays of `CollaborationLayer._output` for the rows with a fused forecast, in row
    order: target id (L: track id, S: -uid), class, size, state, velocity (first fused step minus
    state, over step_s), yaw, fused mean and variance, category, pooled, gate, local mean and
    variance (0 and 1 for S)."""
    has_fused, fused_mean = table.has_fused, table.fused_mean_xy_m
    h = fused_mean.shape[1]
    n = 0
    for r in range(has_fused.size):
        if has_fused[r]:
            n += 1
    target_id, target_class = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    size, state, velocity, yaw = np.empty((n, 3)), np.empty((n, 2)), np.empty((n, 2)), np.empty(n)
    mean, var, local, local_var = np.empty((n, h, 2)), np.empty((n, h, 2)), np.zeros((n, h, 2)), np.ones((n, h, 2))
    cat, pool, gate = np.empty(n, dtype=np.int8), np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.bool_)
    q = 0
    for r in range(has_fused.size):
        if not has_fused[r]:
            continue
        is_l = table.category[r] == l_category
        target_id[q] = table.track_id[r] if is_l else -table.uid[r]
        target_class[q] = table.object_class[r]
        yaw[q] = table.yaw_rad[r]
        cat[q], pool[q], gate[q] = table.category[r], table.pooled[r], gate_open[r]
        for a in range(3):
            size[q, a] = table.size_m[r, a]
        for c in range(2):
            state[q, c] = table.state_xy_m[r, c]
            velocity[q, c] = (fused_mean[r, 0, c] - table.state_xy_m[r, c]) / step_s
            for k in range(h):
                mean[q, k, c] = fused_mean[r, k, c]
                var[q, k, c] = table.fused_var_xy_m2[r, k, c]
                if table.has_local[r]:
                    local[q, k, c] = table.local_mean_xy_m[r, k, c]
                    local_var[q, k, c] = table.local_var_xy_m2[r, k, c]
        q += 1
    return target_id, target_class, size, state, velocity, yaw, mean, var, cat, pool, gate, local, local_var


@njit(cache=True, nogil=True)
def _advance_kernel(category, has_fused, fused_time_ns, state_xy_m, fused_mean_xy_m, now_ns, step_s, s_category):
    """`CollaborationLayer._advance_shared_nodes` in place on the node table's arrays: every S node
    with a fused forecast anchored elsewhere than now_ns gets [state, forecast] (old t = 0 .. H)
    linearly interpolated at the new t = 0 .. H (extrapolated with the last segment past its end)."""
    h = fused_mean_xy_m.shape[1]
    track = np.empty((h + 1, 2))
    for r in range(category.size):
        if category[r] != s_category or not has_fused[r] or fused_time_ns[r] == now_ns:
            continue
        shift_s = (now_ns - fused_time_ns[r]) / NS_PER_S
        for a in range(2):
            track[0, a] = state_xy_m[r, a]
            for k in range(h):
                track[k + 1, a] = fused_mean_xy_m[r, k, a]
        for k in range(h + 1):
            position = (k * step_s + shift_s) / step_s  # in old steps
            left = min(max(math.floor(position), 0), h - 1)
            weight = position - left  # > 1 past the end: linear extrapolation
            for a in range(2):
                moved = (1.0 - weight) * track[left, a] + weight * track[left + 1, a]
                if k == 0:
                    state_xy_m[r, a] = moved
                else:
                    fused_mean_xy_m[r, k - 1, a] = moved
        fused_time_ns[r] = now_ns
