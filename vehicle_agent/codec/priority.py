"""Which targets go out when a packet cannot carry them all (the budget rule).

Rule: a target's score is its distance to the nearest peer, minus `staleness_m` metres for every
packet it has been left out of since it was last sent; lower scores go first. A share is most
useful near its receiver (that is where the receiver needs to see past its occlusions), and the
staleness credit means a far target left out k times competes as if it were k * staleness_m
metres nearer, so no target starves: with the default 10 m, a target 100 m farther than the
rest goes out at least every 11th packet. Without peer positions the distance is taken to the
sender itself (near targets are the best perceived); with no reference at all, staleness alone
orders them. Ties keep the forecast order (stable sort).
"""

from __future__ import annotations

import numpy as np

from vehicle_agent.prediction.forecast import ForecastSet

STALENESS_CREDIT_M = 10.0


def priority_order(
    forecasts: ForecastSet,
    peer_xy_m: np.ndarray,
    packets_since_sent: np.ndarray | None = None,
    *,
    sender_xy_m: np.ndarray | None = None,
    staleness_m: float = STALENESS_CREDIT_M,
) -> np.ndarray:
    """Indices of `forecasts`' targets, highest priority first (see the module docstring).

    Args:
        forecasts: the targets to rank.
        peer_xy_m: (P, 2) positions of the peers (receivers); may be empty.
        packets_since_sent: (n,) per target, packets it was left out of since last sent (0 for
            a target sent in the previous packet); None counts as all zeros.
        sender_xy_m: (2,) the sender's position, the reference when there are no peers.
        staleness_m: metres of distance credited per packet left out.
    """
    n = forecasts.n_targets
    state = forecasts.state_xy_m
    peers = np.asarray(peer_xy_m, dtype=np.float64).reshape(-1, 2)
    # Euclidean norms written out (np.linalg.norm over a 2-vector axis: sqrt(x * x + y * y), the
    # same operations, without its Python-level dispatch)
    if peers.shape[0]:
        gap = state[:, None, :] - peers[None, :, :]
        distance_m = np.min(np.sqrt(gap[..., 0] * gap[..., 0] + gap[..., 1] * gap[..., 1]), axis=1)
    elif sender_xy_m is not None:
        gap = state - np.asarray(sender_xy_m, dtype=np.float64).reshape(1, 2)
        distance_m = np.sqrt(gap[:, 0] * gap[:, 0] + gap[:, 1] * gap[:, 1])
    else:
        distance_m = np.zeros(n)
    if packets_since_sent is not None:
        waited = np.asarray(packets_since_sent, dtype=np.float64)
        if waited.shape != (n,):
            raise ValueError(f"packets_since_sent has shape {waited.shape}, expected ({n},)")
        distance_m = distance_m - staleness_m * waited
    return np.argsort(distance_m, kind="stable")


class LeftOutTracker:
    """Per target id, how many packets in a row it was left out of (the staleness of the rule).

    Usage per packet: `waited = tracker.packets_since_sent(ids)`, rank and encode, then
    `tracker.record(ids, included)`. Ids absent from a packet's forecasts are forgotten.
    """

    def __init__(self) -> None:
        self._ids = np.zeros(0, dtype=np.int64)  # sorted
        self._waited = np.zeros(0, dtype=np.int64)

    def packets_since_sent(self, target_id: np.ndarray) -> np.ndarray:
        """(n,) packets each id was left out of since it was last sent (0 if unseen)."""
        ids = np.asarray(target_id, dtype=np.int64)
        if self._ids.size == 0:
            return np.zeros(ids.shape[0], dtype=np.int64)
        slot = np.minimum(np.searchsorted(self._ids, ids), self._ids.size - 1)
        return np.where(self._ids[slot] == ids, self._waited[slot], 0)

    def record(self, target_id: np.ndarray, included: np.ndarray, waited_before: np.ndarray | None = None) -> None:
        """Note one packet built from `target_id` of which the indices `included` went out;
        `waited_before`: what `packets_since_sent(target_id)` answered for this packet, if asked."""
        ids = np.asarray(target_id, dtype=np.int64)
        waited = (self.packets_since_sent(ids) if waited_before is None else np.asarray(waited_before, dtype=np.int64)) + 1
        waited[np.asarray(included, dtype=np.int64)] = 0
        order = np.argsort(ids, kind="stable")
        self._ids, self._waited = ids[order], waited[order]
