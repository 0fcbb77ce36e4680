"""Zenoh session configuration for the run's router and its clients, all on explicit endpoints."""

from __future__ import annotations

import dataclasses
import json
import socket
from collections.abc import Sequence

import zenoh


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the router binds it right after)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])


def _base_config(mode: str) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    # Telemetry/admin space are not needed and cost start-up time.
    config.insert_json5("adminspace/enabled", "false")
    return config


# With `launch-scenario run --sender-rate-cap` (realtime, one host), the run's router passes each
# session at most SENDER_RATE_CAP_FACTOR x the fleet's highest broadcast rate on the forecast keys:
# one sender's flood (on any forecast key, its own or a member's) is cut in the router, in Rust,
# before any receiver's process spends a callback on it. Agents space their own sends by
# 1 / (SEND_SPACING_FACTOR x their broadcast rate), far above the cap's minimum interval. Zenoh's
# cap is a minimum interval between a session's packets, not a token bucket: a router too
# loaded to read each packet as it comes reads queued ones back to back and cuts genuine ones,
# which is why the cap is not on by default.
SENDER_RATE_CAP_FACTOR = 10.0
SEND_SPACING_FACTOR = 4.0


@dataclasses.dataclass(frozen=True)
class SenderRateCap:
    """At most `rate_hz` puts per session on `key_expr`, counted at the router's ingress per
    connected session (Zenoh downsampling keeps one clock per rule and session); the rest dropped."""

    key_expr: str
    rate_hz: float

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"sender rate cap must be positive, got {self.rate_hz} Hz")

    def to_json(self) -> list[dict[str, object]]:
        return [{"messages": ["put"], "flows": ["ingress"], "rules": [{"key_expr": self.key_expr, "freq": self.rate_hz}]}]


def router_config(endpoint: str, connect: Sequence[str] = (), sender_cap: SenderRateCap | None = None) -> zenoh.Config:
    """Router listening only on `endpoint` (e.g. "tcp/127.0.0.1:7447") and connecting only to the
    routers `connect` (another host's, e.g. "tcp/10.0.0.1:7447"); it keeps retrying those, so
    either side may start first and a lost link comes back. `sender_cap`: what each connected
    session may put on the forecast keys (never on a router that links hosts: the link between
    two routers is one session carrying many vehicles' packets)."""
    config = _base_config("router")
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if sender_cap is not None:
        config.insert_json5("downsampling", json.dumps(sender_cap.to_json()))
    return config


def client_config(router_endpoint: str) -> zenoh.Config:
    """Client that talks only through the run's router and listens nowhere."""
    config = _base_config("client")
    config.insert_json5("connect/endpoints", json.dumps([router_endpoint]))
    config.insert_json5("listen/endpoints", "[]")
    return config


def open_session(config: zenoh.Config) -> zenoh.Session:
    return zenoh.open(config)
