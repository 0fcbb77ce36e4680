"""The `Fuser` protocol: one entry point per collaboration cycle, plus `forget`.

Every fuser also offers `fuse_local` and `fuse_shared` (one category alone, through `FuserBase`),
which count as cycles of their own.
"""

from __future__ import annotations

from collections.abc import Collection, Hashable, Sequence
from typing import NamedTuple, Protocol

import numpy as np

from vehicle_agent.collaboration.fusion.pooled import LocalNodes, PooledSamples, SharedNodes, check_query
from vehicle_agent.typing import NDArrayFloat


class FusedCycle(NamedTuple):
    """One cycle's fused forecasts on the query times (H,)."""

    local_mean_xy_m: NDArrayFloat  # (N_L, H, 2)
    local_var_xy_m2: NDArrayFloat
    shared_mean_xy_m: NDArrayFloat  # (N_S, H, 2)
    shared_var_xy_m2: NDArrayFloat


class Fuser(Protocol):
    name: str

    def fuse_cycle(self, query_times_s: NDArrayFloat, local: LocalNodes, shared: SharedNodes) -> FusedCycle:
        """One collaboration cycle, called exactly once per cycle (also when both categories are
        empty): the fused mean and variance of every Category L node (ego + correction) and of
        every Category S node (from its pool alone), on query_times_s (H,)."""
        ...

    def forget(self, live_keys: Collection[Hashable]) -> None:
        """Drop any per-node state whose key is not in live_keys."""
        ...


class FuserBase:
    """`fuse_local` and `fuse_shared` for any fuser with a `fuse_cycle`."""

    name: str

    def fuse_cycle(self, query_times_s: NDArrayFloat, local: LocalNodes, shared: SharedNodes) -> FusedCycle:
        raise NotImplementedError

    def forget(self, live_keys: Collection[Hashable]) -> None:
        """Stateless by default: nothing to drop."""

    def fuse_local(
        self,
        node_keys: Sequence[Hashable],
        query_times_s: NDArrayFloat,
        ego_mean_xy_m: NDArrayFloat,
        ego_var_xy_m2: NDArrayFloat,
        pooled: PooledSamples,
        ego_state_xy_m: NDArrayFloat | None = None,
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        """Category L nodes alone: (N, H, 2) fused mean and variance (see `LocalNodes`)."""
        tq = check_query(query_times_s)
        out = self.fuse_cycle(tq, LocalNodes(node_keys, ego_state_xy_m, ego_mean_xy_m, ego_var_xy_m2, pooled), SharedNodes.none())
        return out.local_mean_xy_m, out.local_var_xy_m2

    def fuse_shared(
        self, node_keys: Sequence[Hashable], query_times_s: NDArrayFloat, pooled: PooledSamples
    ) -> tuple[NDArrayFloat, NDArrayFloat]:
        """Category S nodes alone: (N, H, 2) fused mean and variance from the pool."""
        tq = check_query(query_times_s)
        out = self.fuse_cycle(tq, LocalNodes.none(tq.size), SharedNodes(node_keys, pooled))
        return out.shared_mean_xy_m, out.shared_var_xy_m2


def empty_result(n_steps: int) -> tuple[NDArrayFloat, NDArrayFloat]:
    return np.zeros((0, n_steps, 2)), np.ones((0, n_steps, 2))
