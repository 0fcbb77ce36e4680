"""Benchmark the collaborative cycle of every vehicle of the default scenario, in one process.

Replays the fleet in lockstep without Zenoh (packets are encoded and decoded as on the wire, and
used one tick later, as in a lockstep run) and prints per vehicle the p50/p95 of the individual
stack and of the collaborative cycle (stack + alignment + association + fusion) and their ratio.

--phases random shifts each vehicle's frames by its own offset in [0, 100) ms (drawn from the
seed): its forecasts, and the packets that carry them, are stamped that much later, so the shares a
receiver pools no longer fall on its own prediction times (asynchronous pools, as vehicles out of
phase produce). A timing benchmark: the positions are those of the scenario's frames, not
re-simulated at the shifted instants.
Usage: python tests/benchmarks/bench_collaboration.py [--seed 0] [--method gp] [--phases aligned|random] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import os
import pstats
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from launcher.scenarios import resolve_scenario
from vehicle_agent.codec.packet import ForecastPacket, decode_packet, encode_packet
from vehicle_agent.collaboration.layer import CollaborationLayer
from vehicle_agent.config import AgentConfig, FusionConfig
from vehicle_agent.stack import VehicleStack


def replay(seed: int, method: str, phases: str = "aligned") -> dict[str, tuple[np.ndarray, np.ndarray]]:
    scenario = resolve_scenario("builtin:urban", seed)
    ids = [f"iv_{k}" for k in range(len(scenario.iv_ids))]
    rng = np.random.default_rng([seed, 13])
    phase_ns = {v: int(rng.uniform(0.0, 100e6)) if phases == "random" else 0 for v in ids}
    stacks, layers = {}, {}
    for vehicle, object_id in zip(ids, scenario.iv_ids):
        config = AgentConfig(
            run_id="bench",
            vehicle_id=vehicle,
            object_id=object_id,
            scenario_path="-",
            router_endpoint="-",
            peers=tuple(v for v in ids if v != vehicle),
            fusion=FusionConfig(method=method),
        )
        stacks[vehicle] = VehicleStack(config, scenario)
        layers[vehicle] = CollaborationLayer(config.fusion)
    timings = {v: ([], []) for v in ids}
    outbox: dict[str, bytes] = {}
    for tick, gps_ns in enumerate(scenario.timestamps_ns.tolist()):
        inbox = {v: [decode_packet(payload) for sender, payload in outbox.items() if sender != v] for v in ids}
        outbox = {}
        for vehicle in ids:
            stack = stacks[vehicle]
            output = stack.step(gps_ns)
            assert output.forecasts is not None and output.forecast_frame_index is not None
            x, y, yaw = stack.ego_pose(output.forecast_frame_index)
            forecasts = dataclasses.replace(output.forecasts, prediction_time_ns=output.forecasts.prediction_time_ns + phase_ns[vehicle])
            fused = layers[vehicle].cycle(forecasts, stack.tracks, inbox[vehicle], gps_ns + phase_ns[vehicle], np.array([x, y]))
            timings[vehicle][0].append(output.runtime_s * 1e3)
            timings[vehicle][1].append((output.runtime_s + fused.runtime_s) * 1e3)
            outbox[vehicle] = encode_packet(ForecastPacket(vehicle, tick, gps_ns + phase_ns[vehicle], (x, y, yaw), forecasts))
    return {v: (np.array(a), np.array(b)) for v, (a, b) in timings.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--method", default="gp")
    parser.add_argument("--phases", choices=("aligned", "random"), default="aligned")
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    profiler = cProfile.Profile() if args.profile else None
    if profiler:
        profiler.enable()
    timings = replay(args.seed, args.method, args.phases)
    if profiler:
        profiler.disable()
        pstats.Stats(profiler).sort_stats("tottime").print_stats(25)
    print(f"method {args.method}, seed {args.seed}, phases {args.phases}")
    print(f"{'vehicle':>8} {'ind p50':>8} {'ind p95':>8} {'col p50':>8} {'col p95':>8} {'ratio p50':>9}")
    for vehicle, (individual, collaborative) in timings.items():
        i50, c50 = np.percentile(individual, 50), np.percentile(collaborative, 50)
        print(
            f"{vehicle:>8} {i50:8.2f} {np.percentile(individual, 95):8.2f} {c50:8.2f} {np.percentile(collaborative, 95):8.2f} "
            f"{c50 / i50:9.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
