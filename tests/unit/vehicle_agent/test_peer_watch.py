"""PeerWatch: silent peers, their S nodes, their return, and the count of stale shares fused."""

from __future__ import annotations

import collections
import json

import numpy as np
import pytest

from vehicle_agent.codec.packet import ForecastPacket
from vehicle_agent.peer_watch import PeerWatch
from vehicle_agent.prediction.forecast import ForecastSet

MS = 1_000_000


def _packet(sender: str, sent_ms: int, offset_ms: int = 0) -> ForecastPacket:
    forecasts = ForecastSet.empty((sent_ms + offset_ms) * MS, 0.1, 5)
    return ForecastPacket(
        sender_id=sender,
        sequence=sent_ms,
        gps_send_time_ns=(sent_ms + offset_ms) * MS,
        sender_pose=(0.0, 0.0, 0.0),
        forecasts=forecasts,
        clock_offset_ns=offset_ms * MS,
    )


def _events(capsys: pytest.CaptureFixture[str]) -> list[dict[str, object]]:
    return [json.loads(line) for line in capsys.readouterr().err.splitlines()]


def test_a_partition_as_the_receiver_sees_it(capsys: pytest.CaptureFixture[str]) -> None:
    watch = PeerWatch(max_age_ns=1000 * MS)
    for t_ms in range(0, 1000, 100):  # both peers share; iv_1's S node lives until 500 ms
        assert watch.fused([_packet("iv_1", t_ms - 20, offset_ms=7), _packet("iv_2", t_ms - 30)], t_ms * MS) == 0
        watch.after_cycle(collections.Counter({"iv_1": 1, "iv_2": 2}), t_ms * MS)
    for t_ms in range(1000, 2600, 100):  # iv_1 cut off at 880 ms (its last share); its S node expires 300 ms later
        watch.fused([_packet("iv_2", t_ms - 30)], t_ms * MS)
        watch.after_cycle(collections.Counter({"iv_2": 2} | ({"iv_1": 1} if t_ms < 1200 else {})), t_ms * MS)
    assert watch.fused([_packet("iv_1", 2550)], 2600 * MS) == 0
    events = _events(capsys)
    assert [e["event"] for e in events] == ["peer_silent", "peer_back"]
    silent, back = events
    assert silent["peer"] == "iv_1" and silent["last_sent_gps_ns"] == 880 * MS and silent["now_gps_ns"] == 1900 * MS
    assert silent["s_nodes"] == 0 and silent["s_nodes_gone_after_s"] == pytest.approx(0.32)
    assert back["peer"] == "iv_1" and back["gap_s"] == pytest.approx(2.55 - 0.88)
    assert watch.stale_fused == 0


def test_a_stale_share_that_reaches_fusion_is_counted_and_logged(capsys: pytest.CaptureFixture[str]) -> None:
    watch = PeerWatch(max_age_ns=1000 * MS)
    assert watch.fused([_packet("iv_1", 0), _packet("iv_2", 1500)], 1600 * MS) == 1
    [event] = _events(capsys)
    assert event["event"] == "stale_share_fused" and event["peer"] == "iv_1" and event["age_ms"] == pytest.approx(1600.0)
    assert watch.stale_fused == 1 and np.isfinite(float(str(event["age_ms"])))
