"""The collaboration layer of one aggregating vehicle: one cycle per local prediction.

cycle = advance S nodes to t_i -> Algorithm 1 (local forecasts) -> for each received packet:
align + associate + Algorithm 2 -> fuse (KF gate + residual GP for L, GP for S, one fuser call)
-> reset pools. The fused map is returned on the receiver's own prediction timeline. Every step
works on the map's node table as a whole (numpy over nodes), none loops over nodes in Python.
"""

from __future__ import annotations

import collections
import dataclasses
import time

import numpy as np
import numpy.typing as npt

from vehicle_agent.codec.packet import ForecastPacket
from vehicle_agent.collaboration.alignment import align_packet
from vehicle_agent.collaboration.fusion import PooledSamples, make_fuser
from vehicle_agent.collaboration.prediction_map import Category, GatheredPools, NodeTable, PredictionMap
from vehicle_agent.config import FusionConfig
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
        self.counters: collections.Counter[str] = collections.Counter()

    def cycle(self, local: ForecastSet, tracks: TrackBank, packets: list[ForecastPacket], prediction_time_gps_ns: int, ego_xy_m: NDArrayFloat) -> CollaborativeOutput:
        """Run one collaboration cycle at the receiver's prediction time (GPS estimate).

        `local` must be the forecasts of `tracks` in the same row order (as the predictors make them).
        """
        started = time.perf_counter()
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
        pools = self.map.gather_pools(np.concatenate([fuse_l, fuse_s]))
        pools_l, pools_s = pools.take(slice(0, fuse_l.size)), pools.take(slice(fuse_l.size, None))
        ego_mean, ego_var = rows.local_mean_xy_m[fuse_l], rows.local_var_xy_m2[fuse_l]
        # Paper Eq. 5 fuses Z_ki together with the ego's own forecast: its samples enter the
        # residual GP as zero residuals with the ego's variance, so a confident ego is kept.
        pooled_l = _pooled(pools_l, ego=(query_s, ego_mean, ego_var))
        pooled_s = _pooled(pools_s)
        mean_l, var_l, mean_s, var_s = self.fuser.fuse_cycle(query_s, rows.uid[fuse_l].tolist(), ego_mean, ego_var, pooled_l, rows.uid[fuse_s].tolist(), pooled_s)
        # A GP fitted to near-constant shares can report ~0 variance; never claim more certainty
        # than all shares together (inverse-variance sum of their smallest variances).
        var_s = np.maximum(var_s, _variance_floor(pools_s)[:, None, :])

        l_rows = np.flatnonzero(is_l)
        rows.fused_mean_xy_m[l_rows], rows.fused_var_xy_m2[l_rows] = rows.local_mean_xy_m[l_rows], rows.local_var_xy_m2[l_rows]
        rows.fused_mean_xy_m[fuse_l], rows.fused_var_xy_m2[fuse_l] = mean_l, var_l
        rows.fused_mean_xy_m[fuse_s], rows.fused_var_xy_m2[fuse_s] = mean_s, var_s
        rows.state_xy_m[fuse_s], rows.state_var_xy_m2[fuse_s] = pools_s.state_xy_m, pools_s.state_var_xy_m2
        rows.has_fused[l_rows] = True
        rows.has_fused[fuse_s] = True
        rows.fused_time_ns[is_l | (rows.has_fused & rows.pooled)] = prediction_time_gps_ns
        self.counters["fused_l"] += fuse_l.size
        self.counters["fused_s"] += fuse_s.size

        gate_open = np.zeros(len(rows), dtype=bool)
        gate_open[fuse_l] = True
        output = self._output(rows, gate_open, local, started)
        self.map.reset_pools()
        self.fuser.forget(set(self.map.rows.uid.tolist()))
        return output

    def _gate(self, tracks: TrackBank, track_id: NDArrayInt) -> NDArrayBool:
        """KF gate of the tracks `track_id` (NO_TRACK: closed): streak >= lambda_min_streak or
        trace / running median >= lambda_cov_ratio."""
        if not len(tracks):
            return np.zeros(track_id.shape, dtype=bool)
        ratio = tracks.cov_trace / np.maximum(tracks.cov_trace_median, 1e-12)
        open_ = (tracks.streak >= self.config.min_streak) | (ratio >= self.config.cov_ratio)
        order = np.argsort(tracks.track_id, kind="stable")
        pos = np.minimum(np.searchsorted(tracks.track_id[order], track_id), len(tracks) - 1)
        return (tracks.track_id[order][pos] == track_id) & open_[order][pos]

    def _advance_shared_nodes(self, now_gps_ns: int, step_s: float) -> None:
        """Move S nodes' fused forecasts onto the new prediction time (for association and output).

        Fused forecasts live on the receiver's own timeline (samples at (k + 1) * step_s), so
        one vectorized interpolation on that uniform grid serves every S node; past the last
        sample the forecast is extended with its final velocity.
        """
        r = self.map.rows
        moving = np.flatnonzero((r.category == int(Category.S)) & r.has_fused & (r.fused_time_ns != now_gps_ns))
        if not moving.size or self.map.n_steps == 0:
            return
        shift_s = (now_gps_ns - r.fused_time_ns[moving]) / NS_PER_S
        track = np.concatenate([r.state_xy_m[moving][:, None, :], r.fused_mean_xy_m[moving]], axis=1)  # (N, H + 1, 2), old t = 0 first
        h = track.shape[1] - 1
        position = (np.arange(0, h + 1)[None, :] * step_s + shift_s[:, None]) / step_s  # new t = 0 .. H, in old steps
        left = np.clip(np.floor(position).astype(np.int64), 0, h - 1)
        weight = (position - left)[..., None]  # > 1 past the end: linear extrapolation
        index = np.arange(moving.size)[:, None]
        moved = (1.0 - weight) * track[index, left] + weight * track[index, left + 1]
        r.state_xy_m[moving] = moved[:, 0]
        r.fused_mean_xy_m[moving] = moved[:, 1:]
        r.fused_time_ns[moving] = now_gps_ns

    def _output(self, rows: NodeTable, gate_open: NDArrayBool, local: ForecastSet, started: float) -> CollaborativeOutput:
        live = np.flatnonzero(rows.has_fused)
        is_l = rows.category[live] == int(Category.L)
        h = local.n_steps
        if live.size == 0:
            forecasts = ForecastSet.empty(local.prediction_time_ns, local.step_s, h)
        else:
            mean = rows.fused_mean_xy_m[live]
            state = rows.state_xy_m[live]
            forecasts = ForecastSet(
                prediction_time_ns=local.prediction_time_ns,
                step_s=local.step_s,
                target_id=np.where(is_l, rows.track_id[live], -rows.uid[live]),
                target_class=rows.object_class[live].copy(),
                size_m=rows.size_m[live],
                state_xy_m=state,
                velocity_mps=(mean[:, 0] - state) / local.step_s,
                yaw_rad=rows.yaw_rad[live],
                mean_xy_m=mean,
                var_xy_m2=rows.fused_var_xy_m2[live],
            )
        return CollaborativeOutput(
            forecasts=forecasts,
            category=rows.category[live].astype(np.int8),
            pooled=rows.pooled[live].copy(),
            gate_open=gate_open[live],
            local_mean_xy_m=np.where(rows.has_local[live][:, None, None], rows.local_mean_xy_m[live], 0.0),
            runtime_s=time.perf_counter() - started,
            counters=dict(self.counters),
        )


def _pooled(pools: GatheredPools, ego: tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat] | None = None) -> PooledSamples:
    """Fuser input from gathered pools; with `ego` = (query_s (H,), mean (N, H, 2), var (N, H, 2))
    the ego forecast of each node is pooled too, after the shares."""
    if ego is None:
        return PooledSamples(times_s=pools.times_s, mean_xy_m=pools.mean_xy_m, var_xy_m2=pools.var_xy_m2, mask=pools.mask)
    query_s, mean, var = ego
    n = pools.times_s.shape[0]
    return PooledSamples(
        times_s=np.concatenate([pools.times_s, np.broadcast_to(query_s, (n, query_s.size))], axis=1),
        mean_xy_m=np.concatenate([pools.mean_xy_m, mean], axis=1),
        var_xy_m2=np.concatenate([pools.var_xy_m2, var], axis=1),
        mask=np.concatenate([pools.mask, np.ones((n, query_s.size), dtype=bool)], axis=1),
    )


def _variance_floor(pools: GatheredPools) -> NDArrayFloat:
    """(N, 2) smallest pooled variance per node and axis divided by its number of senders."""
    masked = np.where(pools.mask[..., None], pools.var_xy_m2, np.inf)
    floor = masked.min(axis=1, initial=np.inf) / np.maximum(pools.n_senders, 1)[:, None]
    return np.where(np.isfinite(floor), floor, 0.0)
