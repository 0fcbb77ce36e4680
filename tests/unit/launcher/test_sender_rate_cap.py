"""The router's per-session cap on the forecast keys: when a run sets one, and at what rate."""

from __future__ import annotations

import pytest

from launcher.run import RunOptions, sender_rate_cap
from vehicle_agent.config import AgentConfig, LinkConfig, RunMode
from vehicle_agent.transport.keys import RunKeys
from vehicle_agent.transport.session import SEND_SPACING_FACTOR, SENDER_RATE_CAP_FACTOR, SenderRateCap


def _config(vehicle_id: str, broadcast_rate_hz: float) -> AgentConfig:
    return AgentConfig(
        run_id="r",
        vehicle_id=vehicle_id,
        object_id=0,
        scenario_path="-",
        router_endpoint="-",
        peers=(),
        link=LinkConfig(broadcast_rate_hz=broadcast_rate_hz),
    )


FLEET = [_config("iv_0", 10.0), _config("iv_1", 20.0)]


def test_realtime_on_one_host_caps_every_session_at_the_factor_times_the_fleets_highest_rate() -> None:
    cap = sender_rate_cap(RunOptions(mode=RunMode.REALTIME, sender_rate_cap=True), FLEET, RunKeys("r"), with_hosts=False)
    assert cap == SenderRateCap("v2v/r/pred/**", SENDER_RATE_CAP_FACTOR * 20.0)


@pytest.mark.parametrize(
    ("options", "with_hosts"),
    [
        (RunOptions(mode=RunMode.LOCKSTEP, sender_rate_cap=True), False),  # wall-clock rates are the machine's speed
        (RunOptions(mode=RunMode.REALTIME, sender_rate_cap=True), True),  # a host's router link is one session for many vehicles
        (RunOptions(mode=RunMode.REALTIME), False),  # the default: no cap
    ],
)
def test_no_cap_in_lockstep_with_hosts_or_by_default(options: RunOptions, with_hosts: bool) -> None:
    assert sender_rate_cap(options, FLEET, RunKeys("r"), with_hosts=with_hosts) is None


def test_a_vehicles_own_spacing_is_wider_than_the_routers_minimum_interval() -> None:
    """Every vehicle spaces its sends by 1 / (SEND_SPACING_FACTOR x its rate): never closer than
    the router's 1 / cap, with room for the router to read two of them closer than they left."""
    cap = sender_rate_cap(RunOptions(mode=RunMode.REALTIME, sender_rate_cap=True), FLEET, RunKeys("r"), with_hosts=False)
    assert cap is not None
    for config in FLEET:
        spacing_s = 1.0 / (SEND_SPACING_FACTOR * config.link.broadcast_rate_hz)
        assert spacing_s >= 2.0 / cap.rate_hz


def test_the_cap_is_zenoh_downsampling_on_the_routers_ingress() -> None:
    rules = SenderRateCap("v2v/r/pred/**", 100.0).to_json()
    assert rules == [{"messages": ["put"], "flows": ["ingress"], "rules": [{"key_expr": "v2v/r/pred/**", "freq": 100.0}]}]
