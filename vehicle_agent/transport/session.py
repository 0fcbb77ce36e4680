"""Zenoh session configuration for the run's router and its clients, all on explicit endpoints."""

from __future__ import annotations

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


def router_config(endpoint: str, connect: Sequence[str] = ()) -> zenoh.Config:
    """Router listening only on `endpoint` (e.g. "tcp/127.0.0.1:7447") and connecting only to the
    routers `connect` (another host's, e.g. "tcp/10.0.0.1:7447"); it keeps retrying those, so
    either side may start first and a lost link comes back."""
    config = _base_config("router")
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return config


def client_config(router_endpoint: str) -> zenoh.Config:
    """Client that talks only through the run's router and listens nowhere."""
    config = _base_config("client")
    config.insert_json5("connect/endpoints", json.dumps([router_endpoint]))
    config.insert_json5("listen/endpoints", "[]")
    return config


def open_session(config: zenoh.Config) -> zenoh.Session:
    return zenoh.open(config)
