"""The collaboration layer of one aggregating vehicle: one cycle per local prediction.

cycle = advance S nodes to t_i -> Algorithm 1 (local forecasts) -> for each received packet:
align + associate + Algorithm 2 -> fuse (KF gate + residual GP for L, GP for S, one fuser call)
-> reset pools. The fused map is returned on the receiver's own prediction timeline. Every step
works on the map's node table as a whole (numpy over nodes, or one compiled numba kernel where a
cycle's handful of small arrays made numpy's per-call overhead the cost), none loops over nodes
in Python. The kernels are cached on disk and loaded in the background from the moment the layer
is built (`start_warm_up`); the first cycle waits for them.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import math
import os
import tempfile
import threading
import time
import warnings
from collections.abc import Iterator

import numpy as np
import numpy.typing as npt
from numba import njit

from vehicle_agent.codec.packet import ForecastPacket
from vehicle_agent.collaboration import prediction_map
from vehicle_agent.collaboration.alignment import align_packet
from vehicle_agent.collaboration.association import associate
from vehicle_agent.collaboration.fusion import PooledSamples, make_fuser
from vehicle_agent.collaboration.gp_kernels import kernel_array
from vehicle_agent.collaboration.prediction_map import Category, NodeTable, PredictionMap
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
    runtime_s: float
    counters: dict[str, int]


class CollaborationLayer:
    def __init__(self, config: FusionConfig) -> None:
        self.config = config
        self.map = PredictionMap(config.map)
        self.fuser = make_fuser(config.method)
        self._warm_up = start_warm_up(config.method)
        self._removals_forgotten = 0
        self.counters: collections.Counter[str] = collections.Counter()

    def cycle(self, local: ForecastSet, tracks: TrackBank, packets: list[ForecastPacket], prediction_time_gps_ns: int, ego_xy_m: NDArrayFloat) -> CollaborativeOutput:
        """Run one collaboration cycle at the receiver's prediction time (GPS estimate).

        `local` must be the forecasts of `tracks` in the same row order (as the predictors make them).
        """
        started = time.perf_counter()
        if self._warm_up is not None:  # the first cycle waits for the kernels (loaded or compiled)
            self._warm_up.join()
            self._warm_up = None
        query_s = np.arange(1, local.n_steps + 1) * local.step_s
        self._advance_shared_nodes(prediction_time_gps_ns, local.step_s)
        track_var = np.stack([tracks.p[:, 0, 0], tracks.p[:, 1, 1]], axis=1) if len(tracks) else np.zeros((0, 2))
        self.map.update_by_predictor(local, track_var)
        for packet in packets:
            if packet.forecasts.n_targets == 0:
                self.counters["empty_packets"] += 1
                continue
            shares = align_packet(packet, prediction_time_gps_ns)
            if shares is None:
                self.counters["stale_packets"] += 1  # every sample older than t_i
                continue
            matched, created = self.map.update_by_association(shares, ego_xy_m)
            self.counters["shares_matched"] += matched
            self.counters["s_nodes_created"] += created
            self.counters["shares_unused"] += shares.n_targets - matched - created

        rows = self.map.rows
        is_l = rows.category == int(Category.L)
        fuse_l = np.flatnonzero(is_l & rows.pooled & self._gate(tracks, rows.track_id))
        fuse_s = np.flatnonzero(~is_l & rows.pooled)
        ego_mean, ego_var = rows.local_mean_xy_m[fuse_l], rows.local_var_xy_m2[fuse_l]
        # Paper Eq. 5 fuses Z_ki together with the ego's own forecast: its samples enter the
        # residual GP as zero residuals with the ego's variance, so a confident ego is kept.
        inputs = self.map.gather_fusion_inputs(fuse_l, fuse_s, query_s, ego_mean, ego_var)
        pools_s = inputs.shared
        mean_l, var_l, mean_s, var_s = self.fuser.fuse_cycle(query_s, rows.uid[fuse_l].tolist(), ego_mean, ego_var, inputs.local, rows.uid[fuse_s].tolist(), inputs.shared_pooled)
        # L nodes: fused where the gate opened, else their local forecast; S nodes: their fused
        # forecast, whose variance never claims more certainty than all shares together (a GP
        # fitted to near-constant shares can report ~0: the inverse-variance sum of their smallest
        # variances is the floor), and their pooled current state. One compiled pass.
        _commit(
            rows.category, rows.pooled, rows.has_fused, rows.fused_time_ns, rows.local_mean_xy_m, rows.local_var_xy_m2, rows.fused_mean_xy_m,
            rows.fused_var_xy_m2, rows.state_xy_m, rows.state_var_xy_m2, fuse_l, kernel_array(mean_l), kernel_array(var_l), fuse_s,
            kernel_array(mean_s), kernel_array(var_s), inputs.shared_variance_floor, pools_s.state_xy_m, pools_s.state_var_xy_m2,
            int(prediction_time_gps_ns), int(Category.L),
        )  # fmt: skip
        self.counters["fused_l"] += fuse_l.size
        self.counters["fused_s"] += fuse_s.size

        gate_open = np.zeros(len(rows), dtype=bool)
        gate_open[fuse_l] = True
        output = self._output(rows, gate_open, local, started)
        self.map.reset_pools()
        if self.map.removals != self._removals_forgotten:  # cached keys are live until a node leaves
            self.fuser.forget(set(self.map.rows.uid.tolist()))
            self._removals_forgotten = self.map.removals
        return output

    def _gate(self, tracks: TrackBank, track_id: NDArrayInt) -> NDArrayBool:
        """KF gate of the tracks `track_id` (NO_TRACK: closed): streak >= lambda_min_streak or
        trace / running median >= lambda_cov_ratio."""
        if not len(tracks):
            return np.zeros(track_id.shape, dtype=bool)
        # TrackBank.cov_trace / cov_trace_median in the same pass (the median's numpy sort was
        # most of this step's time); tests check it against the TrackBank properties
        return _kf_gate(
            kernel_array(track_id, np.int64), kernel_array(tracks.track_id, np.int64), kernel_array(tracks.p), kernel_array(tracks.cov_trace_history),
            kernel_array(tracks.streak, np.int64), int(self.config.min_streak), float(self.config.cov_ratio),
        )  # fmt: skip

    def _advance_shared_nodes(self, now_gps_ns: int, step_s: float) -> None:
        """Move S nodes' fused forecasts onto the new prediction time (for association and output).

        Fused forecasts live on the receiver's own timeline (samples at (k + 1) * step_s), so
        one interpolation on that uniform grid serves every S node; past the last sample the
        forecast is extended with its final velocity.
        """
        r = self.map.rows
        if len(r) and self.map.n_steps:
            _advance_kernel(r.category, r.has_fused, r.fused_time_ns, r.state_xy_m, r.fused_mean_xy_m, int(now_gps_ns), float(step_s), int(Category.S))

    def _output(self, rows: NodeTable, gate_open: NDArrayBool, local: ForecastSet, started: float) -> CollaborativeOutput:
        if not rows.has_fused.any():
            h = local.n_steps
            return CollaborativeOutput(
                forecasts=ForecastSet.empty(local.prediction_time_ns, local.step_s, h),
                category=np.zeros(0, dtype=np.int8),
                pooled=np.zeros(0, dtype=bool),
                gate_open=np.zeros(0, dtype=bool),
                local_mean_xy_m=np.zeros((0, h, 2)),
                runtime_s=time.perf_counter() - started,
                counters=dict(self.counters),
            )
        # the rows with a fused forecast, gathered in one compiled pass (a dozen fancy indexings)
        target_id, target_class, size, state, velocity, yaw, mean, var, category, pooled, gate, local_mean = _live_rows(
            rows.has_fused, rows.category, rows.track_id, rows.uid, rows.object_class, rows.size_m, rows.state_xy_m, rows.yaw_rad,
            rows.fused_mean_xy_m, rows.fused_var_xy_m2, rows.pooled, gate_open, rows.has_local, rows.local_mean_xy_m, float(local.step_s),
            int(Category.L),
        )  # fmt: skip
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
            runtime_s=time.perf_counter() - started,
            counters=dict(self.counters),
        )


_WARM: set[str] = set()  # fuser kinds whose kernels this process has loaded
_WARMING: dict[str, threading.Thread] = {}


def start_warm_up(method: str) -> threading.Thread | None:
    """`warm_up_kernels` on a background thread (one per process and fuser kind), so that a process
    that has to compile them (the first after an installation) still comes up at once; None when
    they are loaded already."""
    if method in _WARM:
        return None
    thread = _WARMING.get(method)
    if thread is None:
        thread = threading.Thread(target=_warm_up_quietly, args=(method,), name=f"warm-up-{method}", daemon=True)
        _WARMING[method] = thread
        thread.start()
    return thread


def _warm_up_quietly(method: str) -> None:
    try:
        warm_up_kernels(method)
    except Exception as error:  # noqa: BLE001 - a failed warm-up only means the first cycle compiles instead
        warnings.warn(f"collaboration kernels warm-up failed: {error!r}", RuntimeWarning, stacklevel=1)


def warm_up_kernels(method: str) -> None:
    """Load the layer's compiled (numba) kernels now, not in the first cycle: from the on-disk
    cache in ~0.3 s, or, the first time after an installation or a change of their code, by
    compiling them (~10-15 s of one core, once). Processes started together (a fleet) compile
    one after the other under a file lock, so the later ones load what the first has cached
    instead of compiling in parallel on the same cores."""
    if method in _WARM:
        return
    with _compile_lock():
        _kf_gate(np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64), np.ones((1, 6, 6)), np.ones((1, 2)), np.zeros(1, dtype=np.int64), 1, 1.0)
        t = NodeTable.blank(1, 1)
        _live_rows(
            t.has_fused, t.category, t.track_id, t.uid, t.object_class, t.size_m, t.state_xy_m, t.yaw_rad, t.fused_mean_xy_m, t.fused_var_xy_m2,
            t.pooled, t.pooled, t.has_local, t.local_mean_xy_m, 0.1, int(Category.L),
        )  # fmt: skip
        none, results, pairs = np.zeros(0, dtype=np.int64), np.zeros((0, 1, 2)), np.zeros((0, 2))
        _commit(
            t.category, t.pooled, t.has_fused, t.fused_time_ns, t.local_mean_xy_m, t.local_var_xy_m2, t.fused_mean_xy_m, t.fused_var_xy_m2,
            t.state_xy_m, t.state_var_xy_m2, none, results, results, none, results, results, pairs, pairs, pairs, 0, int(Category.L),
        )  # fmt: skip
        _advance_kernel(np.zeros(0, dtype=np.int8), np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros((0, 1, 2)), 0, 0.1, int(Category.S))
        xy = np.zeros((1, 2))
        associate(xy, np.ones((1, 2)), np.zeros(1, dtype=np.int64), xy, np.ones((1, 2)), np.zeros(1, dtype=np.int64), AssociationGate())
        prediction_map.warm_up_kernels()
        # one tiny cycle of the fuser: every kind checks its inputs with `gp_kernels.cycle_inputs_ok`,
        # and "gp" also runs its own kernels
        query = np.array([0.1, 0.2, 0.3])
        track = np.stack([query, 0.5 * query], axis=1)
        pool = PooledSamples.from_lists([query], [track + 0.1], [np.full((3, 2), 0.2)])
        make_fuser(method).fuse_cycle(query, [0], track[None], np.full((1, 3, 2), 0.5), pool, [1], pool)
    _WARM.add(method)


@contextlib.contextmanager
def _compile_lock() -> Iterator[None]:
    """An exclusive lock shared by every process of this machine (a no-op where none can be had)."""
    try:
        import fcntl

        handle = open(os.path.join(tempfile.gettempdir(), "collab-late-fusion-numba.lock"), "a")  # noqa: SIM115 (closed below)
    except (ImportError, OSError):
        yield
        return
    with handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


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
def _commit(
    category, pooled, has_fused, fused_time_ns, local_mean, local_var, fused_mean, fused_var, state, state_var,
    fuse_l, mean_l, var_l, fuse_s, mean_s, var_s, floor_s, state_s, state_var_s, now_ns, l_category,
):
    """Write one cycle's fusion results into the node table's arrays (see `CollaborationLayer.cycle`)."""
    h = fused_mean.shape[1]
    for r in range(category.size):
        if category[r] == l_category:
            has_fused[r] = True
            for k in range(h):
                for c in range(2):
                    fused_mean[r, k, c] = local_mean[r, k, c]
                    fused_var[r, k, c] = local_var[r, k, c]
    for q in range(fuse_l.size):
        r = fuse_l[q]
        for k in range(h):
            for c in range(2):
                fused_mean[r, k, c] = mean_l[q, k, c]
                fused_var[r, k, c] = var_l[q, k, c]
    for q in range(fuse_s.size):
        r = fuse_s[q]
        has_fused[r] = True
        for c in range(2):
            state[r, c] = state_s[q, c]
            state_var[r, c] = state_var_s[q, c]
            for k in range(h):
                fused_mean[r, k, c] = mean_s[q, k, c]
                fused_var[r, k, c] = max(var_s[q, k, c], floor_s[q, c])
    for r in range(category.size):
        if category[r] == l_category or (has_fused[r] and pooled[r]):
            fused_time_ns[r] = now_ns


@njit(cache=True, nogil=True)
def _live_rows(
    has_fused, category, track_id, uid, object_class, size_m, state_xy_m, yaw_rad, fused_mean, fused_var, pooled, gate_open, has_local, local_mean,
    step_s, l_category,
):
    """The output arrays of `CollaborationLayer._output` for the rows with a fused forecast, in row
    order: target id (L: track id, S: -uid), class, size, state, velocity (first fused step minus
    state, over step_s), yaw, fused mean and variance, category, pooled, gate, local mean (0 for S)."""
    h = fused_mean.shape[1]
    n = 0
    for r in range(has_fused.size):
        if has_fused[r]:
            n += 1
    target_id, target_class = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    size, state, velocity, yaw = np.empty((n, 3)), np.empty((n, 2)), np.empty((n, 2)), np.empty(n)
    mean, var, local = np.empty((n, h, 2)), np.empty((n, h, 2)), np.zeros((n, h, 2))
    cat, pool, gate = np.empty(n, dtype=np.int8), np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.bool_)
    q = 0
    for r in range(has_fused.size):
        if not has_fused[r]:
            continue
        is_l = category[r] == l_category
        target_id[q] = track_id[r] if is_l else -uid[r]
        target_class[q] = object_class[r]
        yaw[q] = yaw_rad[r]
        cat[q], pool[q], gate[q] = category[r], pooled[r], gate_open[r]
        for a in range(3):
            size[q, a] = size_m[r, a]
        for c in range(2):
            state[q, c] = state_xy_m[r, c]
            velocity[q, c] = (fused_mean[r, 0, c] - state_xy_m[r, c]) / step_s
            for k in range(h):
                mean[q, k, c] = fused_mean[r, k, c]
                var[q, k, c] = fused_var[r, k, c]
                if has_local[r]:
                    local[q, k, c] = local_mean[r, k, c]
        q += 1
    return target_id, target_class, size, state, velocity, yaw, mean, var, cat, pool, gate, local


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
