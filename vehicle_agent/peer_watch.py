"""Which peers' shares reach a vehicle's fusion, cycle by cycle: a partition or a dead peer as the
receiver lives it, in its log, and a check that no stale share is ever fused.

The agent hands over, per collaboration cycle, the packets it fuses (`fused`) and then the map's
S nodes counted by the sender of their latest share (`after_cycle`). Events (the agent's log):

    stale_share_fused     a packet older than the freshness limit reached fusion (never expected:
                          the inbox rejects those when it drains; counted, `packets.stale_fused`)
    peer_silent           no packet of a peer fused for longer than the limit, after some were;
                          with how long after its last share its S nodes were all gone
    peer_s_nodes_expired  a silent peer's last S nodes left the map later than that
    peer_back             a silent peer's packets are fused again; gap_s: GPS time from the last
                          packet fused before the silence to the first after it
"""

from __future__ import annotations

import collections

from vehicle_agent.codec.packet import ForecastPacket
from vehicle_agent.process import log


class PeerWatch:
    def __init__(self, max_age_ns: int) -> None:
        if max_age_ns <= 0:
            raise ValueError(f"max_age_ns must be positive, got {max_age_ns}")
        self.max_age_ns = max_age_ns
        self.last_fused_ns: dict[str, int] = {}  # per peer, the GPS send time of its latest packet fused
        self.silent_since_ns: dict[str, int] = {}  # silent peers: the GPS time they were found silent
        self.s_gone_ns: dict[str, int] = {}  # per peer, since when none of the S nodes is its (absent: some are)
        self.s_pending: set[str] = set()  # silent peers whose S nodes were still in the map then
        self.stale_fused = 0

    def fused(self, packets: list[ForecastPacket], now_gps_ns: int) -> int:
        """Book the packets a cycle at GPS time `now_gps_ns` fuses; how many of them were stale."""
        stale = 0
        for packet in packets:
            sent_ns = packet.gps_send_time_ns - packet.clock_offset_ns  # its stamp less its stated offset, as the inbox judges it
            sender = packet.sender_id
            if now_gps_ns - sent_ns > self.max_age_ns:
                stale += 1
                log("stale_share_fused", peer=sender, sequence=packet.sequence, age_ms=(now_gps_ns - sent_ns) / 1e6)
            if sender in self.silent_since_ns:
                last_ns = self.last_fused_ns[sender]
                log("peer_back", peer=sender, sent_gps_ns=sent_ns, last_before_gps_ns=last_ns, gap_s=(sent_ns - last_ns) / 1e9)
                del self.silent_since_ns[sender]
                self.s_pending.discard(sender)
            self.last_fused_ns[sender] = max(self.last_fused_ns.get(sender, sent_ns), sent_ns)
        self.stale_fused += stale
        return stale

    def after_cycle(self, s_nodes_by_sender: collections.Counter[str], now_gps_ns: int) -> None:
        """The map's S nodes by the sender of their latest share, once the cycle at `now_gps_ns` fused."""
        for peer in self.last_fused_ns:
            if s_nodes_by_sender.get(peer, 0):
                self.s_gone_ns.pop(peer, None)
            else:
                self.s_gone_ns.setdefault(peer, now_gps_ns)
        for peer, last_ns in self.last_fused_ns.items():
            if peer in self.silent_since_ns or now_gps_ns - last_ns <= self.max_age_ns:
                continue
            self.silent_since_ns[peer] = now_gps_ns
            gone_ns = self.s_gone_ns.get(peer)
            log(
                "peer_silent",
                peer=peer,
                last_sent_gps_ns=last_ns,
                now_gps_ns=now_gps_ns,
                s_nodes=s_nodes_by_sender.get(peer, 0),
                s_nodes_gone_after_s=None if gone_ns is None else max(gone_ns - last_ns, 0) / 1e9,
            )
            if gone_ns is None:
                self.s_pending.add(peer)
        for peer in sorted(self.s_pending):
            gone_ns = self.s_gone_ns.get(peer)
            if gone_ns is not None:
                log("peer_s_nodes_expired", peer=peer, after_last_share_s=(gone_ns - self.last_fused_ns[peer]) / 1e9)
                self.s_pending.discard(peer)
