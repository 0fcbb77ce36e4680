"""Event-time lockstep with real processes: phases, compute latency and channel delay decide which
of a receiver's cycles uses each packet, exactly as the timeline model says; freshness is judged on
each receiver's own clock.

The fleet: vehicle a at phase 0, b at phase 50 ms, both with a fixed compute latency, and c whose
offset estimate is 1.5 s off. The channel delays every packet by 45 ms and loses none.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from launcher.evaluation.evaluate import load_vehicle_outputs
from launcher.run import vehicle_schedule
from tests.integration.support import launch_concurrently, read_metrics
from vehicle_agent.config import AgentConfig
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, Scenario

MS = 1_000_000
DELAY_MS = 45.0


def _scenario(path: Path) -> Path:
    """Three IVs and three cars driving east at 10 m/s for 3 s (10 Hz), all within each other's range."""
    n_frames, t0 = 31, 1_700_000_000 * NS_PER_S
    timestamps = t0 + np.arange(n_frames, dtype=np.int64) * 100 * MS
    start_xy = np.array([[0.0, 0.0], [20.0, 0.0], [10.0, -10.0], [5.0, 5.0], [15.0, 8.0], [25.0, -5.0]])
    t_s = (timestamps - t0) / NS_PER_S
    position = np.zeros((n_frames, len(start_xy), 3))
    position[..., 0] = start_xy[:, 0][None, :] + 10.0 * t_s[:, None]
    position[..., 1] = start_xy[:, 1][None, :]
    velocity = np.zeros((n_frames, len(start_xy), 2))
    velocity[..., 0] = 10.0
    scenario = Scenario(
        name="test:event-time",
        timestamps_ns=timestamps,
        object_ids=np.arange(len(start_xy), dtype=np.int64),
        object_class=np.full(len(start_xy), ObjectClass.CAR.value, dtype=np.int64),
        size_m=np.tile([4.5, 1.8, 1.5], (len(start_xy), 1)),
        position_m=position,
        yaw_rad=np.zeros((n_frames, len(start_xy))),
        velocity_mps=velocity,
        valid=np.ones((n_frames, len(start_xy)), dtype=bool),
        iv_ids=(0, 1, 2),
    )
    scenario.save(path)
    return path


def _files(tmp: Path, latency_ms: float) -> tuple[Path, Path]:
    fleet = tmp / "fleet.toml"
    exact = '{ sync = { model = "custom", error_std_ms = 0.0 } }'
    fleet.write_text(
        f"[defaults]\nclock = {exact}\n"
        f'[[vehicle]]\nid = "a"\niv_index = 0\ncycle = {{ phase_s = 0.0, latency_median_ms = {latency_ms}, latency_sigma = 0.0 }}\n'
        f'[[vehicle]]\nid = "b"\niv_index = 1\ncycle = {{ phase_s = 0.05, latency_median_ms = {latency_ms}, latency_sigma = 0.0 }}\n'
        '[[vehicle]]\nid = "c"\niv_index = 2\ncycle = { phase_s = 0.02 }\n'
        'clock = { sync = { model = "custom", error_std_ms = 0.0, bias_ms = -1500.0 } }\n'
    )
    profile = tmp / "fixed-delay.toml"
    profile.write_text(
        'name = "fixed-delay"\n[model]\ndelay = true\nk_ms_per_byte = 0.0\n'
        f"lognormal_mu = {math.log(DELAY_MS)!r}\nlognormal_sigma = 1e-9\ndrop = false\nrange_m = inf\n"
    )
    return fleet, profile


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[float, Path]:
    """One run per compute latency (10 ms and none), same phases and channel."""
    base = tmp_path_factory.mktemp("event_time")
    scenario = _scenario(base / "scene.npz")
    out, arg_lists = {}, []
    for latency_ms in (10.0, 0.0):
        tmp = base / f"latency{latency_ms:g}"
        tmp.mkdir()
        fleet, profile = _files(tmp, latency_ms)
        out[latency_ms] = tmp / "run"
        arg_lists.append(["run", "--scenario", f"file:{scenario}", "--fleet", str(fleet), "--netem", str(profile)])
        arg_lists[-1] += ["--out", str(out[latency_ms]), "--no-progress"]
    for result in launch_concurrently(arg_lists):
        assert result.returncode == 0, result.stderr[-3000:]
    return out


def _timelines(run_dir: Path) -> dict[str, np.ndarray]:
    scenario = Scenario.load(run_dir / "scenario.npz")
    return {v: vehicle_schedule(AgentConfig.load(run_dir / "configs" / f"{v}.json"), scenario).start_gps_ns for v in ("a", "b", "c")}


def _used(run_dir: Path, receiver: str, sender: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(send times, arrival times, receiver cycle that used it) of the packets `sender` -> `receiver`."""
    done = load_vehicle_outputs(run_dir / "collected" / f"{receiver}.rec").done
    assert done is not None and done.channel_sender is not None
    rows = done.channel_sender == sender
    assert done.channel_send_gps_ns is not None and done.channel_arrival_gps_ns is not None and done.channel_used_cycle is not None
    return done.channel_send_gps_ns[rows], done.channel_arrival_gps_ns[rows], done.channel_used_cycle[rows]


def _judged(run_dir: Path, receiver: str, sender: str) -> int:
    """How many of sender's packets reached a cycle of receiver (the last ones arrive after its last cycle)."""
    last_start_ns = _timelines(run_dir)[receiver][-1]
    send, arrival, _ = _used(run_dir, receiver, sender)
    return int(np.count_nonzero((arrival <= last_start_ns) & (send < last_start_ns)))


@pytest.mark.parametrize("latency_ms", [10.0, 0.0])
def test_each_packet_is_used_by_the_first_cycle_that_starts_after_it_arrived(runs: dict[float, Path], latency_ms: float) -> None:
    run_dir = runs[latency_ms]
    starts = _timelines(run_dir)
    for receiver, sender in (("a", "b"), ("b", "a")):
        send, arrival, used = _used(run_dir, receiver, sender)
        assert send.size > 20
        assert np.all(arrival - send == int(DELAY_MS * MS))
        first = np.searchsorted(starts[receiver], arrival, side="left")  # first start at or after the arrival
        in_run = first < starts[receiver].size - 1  # the last cycles' packets may arrive after the run ends
        assert np.array_equal(used[in_run], first[in_run]), (receiver, sender)
        # and never the cycle before: a packet that arrives after a cycle started waits for the next one
        assert np.all(starts[receiver][used[in_run]] >= arrival[in_run])
        assert np.all(starts[receiver][np.maximum(used[in_run] - 1, 0)][used[in_run] > 0] < arrival[in_run][used[in_run] > 0])


def test_latency_moves_a_packet_across_the_receivers_frame_boundary(runs: dict[float, Path]) -> None:
    # a -> b: a's cycle k broadcasts at 100k + latency ms, arrives 45 ms later; b's cycles start at 50 + 100j.
    # With 10 ms the packet (at 100k + 55) misses b's cycle k (at 100k + 50); with none (100k + 45) it makes it.
    for latency_ms, shift in ((10.0, 1), (0.0, 0)):
        run_dir = runs[latency_ms]
        starts = _timelines(run_dir)
        send, _, used = _used(run_dir, "b", "a")
        sender_cycle = np.searchsorted(starts["a"], send - int(latency_ms * MS))
        rows = (used >= 0) & (sender_cycle + shift < starts["b"].size)
        assert rows.sum() > 20
        assert np.all(used[rows] == sender_cycle[rows] + shift), latency_ms


def test_freshness_is_judged_on_each_receivers_own_clock(runs: dict[float, Path]) -> None:
    metrics = read_metrics(runs[10.0])
    c = metrics["vehicles"]["c"]
    # c's clock is right but it believes it is 1.5 s later: every packet looks older than the 1 s limit
    judged = _judged(runs[10.0], "c", "a") + _judged(runs[10.0], "c", "b")
    assert judged > 40 and c["packets"]["rejected"]["stale"] == judged
    assert c["packets"]["usable"] == 0
    assert c["clock"]["sync_error_ms_mean"] == pytest.approx(-1500.0, abs=1e-3)
    for name in ("a", "b"):
        packets = metrics["vehicles"][name]["packets"]
        assert packets["rejected"]["stale"] == 0
        # c states its mistaken offset, so its packets are dated 1.5 s ahead of the receivers' clocks
        assert packets["rejected"]["future"] == _judged(runs[10.0], name, "c") > 20
        assert packets["usable"] > 0


def test_the_run_reports_each_vehicles_timeline(runs: dict[float, Path]) -> None:
    vehicles = read_metrics(runs[10.0])["vehicles"]
    assert vehicles["b"]["cycle"] == {"rate_hz": 10.0, "phase_s": 0.05, "latency_median_ms": 10.0, "latency_sigma": 0.0}
    assert vehicles["a"]["deadlines"] == {"frames": 31, "missed": 0, "lag_ms_p95": 0.0}
    assert vehicles["b"]["deadlines"]["frames"] == 30  # its last slot, 3.05 s, is after the scenario's end
