"""The collaboration layer of one aggregating vehicle: one cycle per local prediction.

cycle = advance S nodes to t_i -> Algorithm 1 (local forecasts) -> for each received packet:
align + associate + Algorithm 2 -> fuse (KF gate + residual GP for L, GP for S) -> reset pools.
The fused map is returned on the receiver's own prediction timeline.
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
from vehicle_agent.collaboration.prediction_map import Category, Node, PredictionMap
from vehicle_agent.config import FusionConfig
from vehicle_agent.perception.tracker import TrackBank
from vehicle_agent.prediction.forecast import ForecastSet
from vehicle_agent.scenario.model import NS_PER_S
from vehicle_agent.typing import NDArrayBool, NDArrayFloat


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

        gate_by_track = self._gate(tracks)
        nodes = list(self.map.nodes.values())
        fuse_l = [n for n in nodes if n.category is Category.L and n.pool and gate_by_track.get(n.track_id, False)]
        fuse_s = [n for n in nodes if n.category is Category.S and n.pool]
        if fuse_l:
            ego_mean = np.stack([n.local_mean_xy_m for n in fuse_l])
            ego_var = np.stack([n.local_var_xy_m2 for n in fuse_l])
            # Paper Eq. 5 fuses Z_ki together with the ego's own forecast: its samples enter the
            # residual GP as zero residuals with the ego's variance, so a confident ego is kept.
            pooled = _pool(fuse_l, ego=(query_s, ego_mean, ego_var))
            mean, var = self.fuser.fuse_local([n.uid for n in fuse_l], query_s, ego_mean, ego_var, pooled)
            for row, node in enumerate(fuse_l):
                node.fused_mean_xy_m, node.fused_var_xy_m2 = mean[row], var[row]
        if fuse_s:
            pooled_s = _pool(fuse_s)
            mean, var = self.fuser.fuse_shared([n.uid for n in fuse_s], query_s, pooled_s)
            # A GP fitted to near-constant shares can report ~0 variance; never claim more
            # certainty than all shares together (inverse-variance sum of their smallest variances).
            var = np.maximum(var, _variance_floor(pooled_s, fuse_s)[:, None, :])
            state, state_var = _pooled_states(fuse_s)
            for row, node in enumerate(fuse_s):
                node.fused_mean_xy_m, node.fused_var_xy_m2 = mean[row], var[row]
                node.state_xy_m, node.state_var_xy_m2 = state[row], state_var[row]
        fused_uids = {n.uid for n in fuse_l}
        for node in nodes:
            if node.category is Category.L and node.uid not in fused_uids:
                node.fused_mean_xy_m, node.fused_var_xy_m2 = node.local_mean_xy_m, node.local_var_xy_m2
            if node.fused_mean_xy_m is not None and (node.category is Category.L or node.pool):
                node.fused_time_ns = prediction_time_gps_ns
        self.counters["fused_l"] += len(fuse_l)
        self.counters["fused_s"] += len(fuse_s)

        output = self._output(nodes, local, fused_uids, started)
        self.map.reset_pools()
        self.fuser.forget(set(self.map.nodes))
        return output

    def _gate(self, tracks: TrackBank) -> dict[int, bool]:
        """KF gate per track: streak >= lambda_min_streak or trace/median >= lambda_cov_ratio."""
        if not len(tracks):
            return {}
        ratio = tracks.cov_trace / np.maximum(tracks.cov_trace_median, 1e-12)
        open_ = (tracks.streak >= self.config.min_streak) | (ratio >= self.config.cov_ratio)
        return dict(zip(tracks.track_id.tolist(), open_.tolist()))

    def _advance_shared_nodes(self, now_gps_ns: int, step_s: float) -> None:
        """Move S nodes' fused forecasts onto the new prediction time (for association and output).

        Fused forecasts live on the receiver's own timeline (samples at (k + 1) * step_s), so
        one vectorized interpolation on that uniform grid serves every S node; past the last
        sample the forecast is extended with its final velocity.
        """
        nodes = [n for n in self.map.nodes_of(Category.S) if n.fused_mean_xy_m is not None and n.fused_time_ns is not None and n.fused_time_ns != now_gps_ns]
        if not nodes:
            return
        shift_s = np.array([(now_gps_ns - n.fused_time_ns) / NS_PER_S for n in nodes])  # type: ignore[operator]
        origin = np.array([n.state_xy_m for n in nodes])[:, None, :]  # (N, 1, 2) at old t = 0
        track = np.concatenate([origin, np.array([n.fused_mean_xy_m for n in nodes])], axis=1)  # (N, H + 1, 2)
        h = track.shape[1] - 1
        query = np.arange(0, h + 1)[None, :] * step_s + shift_s[:, None]  # new t = 0 .. H, in old time
        position = query / step_s
        left = np.clip(np.floor(position).astype(np.int64), 0, h - 1)
        weight = (position - left)[..., None]  # > 1 past the end: linear extrapolation
        rows = np.arange(len(nodes))[:, None]
        moved = (1.0 - weight) * track[rows, left] + weight * track[rows, left + 1]
        for row, node in enumerate(nodes):
            node.state_xy_m = moved[row, 0]
            node.fused_mean_xy_m = moved[row, 1:]
            node.fused_time_ns = now_gps_ns

    def _output(self, nodes: list[Node], local: ForecastSet, fused_uids: set[int], started: float) -> CollaborativeOutput:
        live = [n for n in nodes if n.fused_mean_xy_m is not None]
        k, h = len(live), local.n_steps
        if k == 0:
            forecasts = ForecastSet.empty(local.prediction_time_ns, local.step_s, h)
        else:
            forecasts = ForecastSet(
                prediction_time_ns=local.prediction_time_ns,
                step_s=local.step_s,
                target_id=np.array([n.track_id if n.category is Category.L else -n.uid for n in live], dtype=np.int64),
                target_class=np.array([n.object_class for n in live], dtype=np.int64),
                size_m=np.array([n.size_m for n in live]),
                state_xy_m=np.array([n.state_xy_m for n in live]),
                velocity_mps=np.array([_velocity(n, local.step_s) for n in live]),
                yaw_rad=np.array([n.yaw_rad for n in live]),
                mean_xy_m=np.array([n.fused_mean_xy_m for n in live]),
                var_xy_m2=np.array([n.fused_var_xy_m2 for n in live]),
            )
        local_mean = np.zeros((k, h, 2))
        for row, node in enumerate(live):
            if node.local_mean_xy_m is not None:
                local_mean[row] = node.local_mean_xy_m
        return CollaborativeOutput(
            forecasts=forecasts,
            category=np.array([int(n.category) for n in live], dtype=np.int8),
            pooled=np.array([bool(n.pool) for n in live], dtype=bool),
            gate_open=np.array([n.uid in fused_uids for n in live], dtype=bool),
            local_mean_xy_m=local_mean,
            runtime_s=time.perf_counter() - started,
            counters=dict(self.counters),
        )


def _pool(nodes: list[Node], ego: tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat] | None = None) -> PooledSamples:
    """Pooled samples per node; with `ego` = (query_s (H,), mean (N, H, 2), var (N, H, 2)) the
    ego forecast of each node is pooled too."""
    times, means, variances = [], [], []
    for row, node in enumerate(nodes):
        shares = [node.pool[sender] for sender in sorted(node.pool)]  # deterministic order
        node_times = [s.times_s for s in shares]
        node_means = [s.mean_xy_m for s in shares]
        node_vars = [s.var_xy_m2 for s in shares]
        if ego is not None:
            node_times.append(ego[0])
            node_means.append(ego[1][row])
            node_vars.append(ego[2][row])
        times.append(np.concatenate(node_times))
        means.append(np.concatenate(node_means))
        variances.append(np.concatenate(node_vars))
    return PooledSamples.from_lists(times, means, variances)


def _variance_floor(pooled: PooledSamples, nodes: list[Node]) -> NDArrayFloat:
    """(N, 2) smallest pooled variance per node and axis divided by its number of senders."""
    masked = np.where(pooled.mask[..., None], pooled.var_xy_m2, np.inf)
    senders = np.array([max(len(n.pool), 1) for n in nodes], dtype=np.float64)
    return masked.min(axis=1) / senders[:, None]


def _pooled_states(nodes: list[Node]) -> tuple[NDArrayFloat, NDArrayFloat]:
    """(N, 2) inverse-variance combination of each node's pooled current states, and its variance."""
    owner = np.concatenate([np.full(len(n.pool), row) for row, n in enumerate(nodes)])
    states = np.array([s.state_xy_m for n in nodes for s in n.pool.values()])
    weights = 1.0 / np.maximum(np.array([s.state_var_xy_m2 for n in nodes for s in n.pool.values()]), 1e-9)
    weight_sum = np.zeros((len(nodes), 2))
    weighted = np.zeros((len(nodes), 2))
    np.add.at(weight_sum, owner, weights)
    np.add.at(weighted, owner, weights * states)
    return weighted / weight_sum, 1.0 / weight_sum


def _velocity(node: Node, step_s: float) -> NDArrayFloat:
    mean = node.fused_mean_xy_m
    assert mean is not None
    return (mean[0] - node.state_xy_m) / step_s
