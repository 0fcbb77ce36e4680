"""Benchmark the V2V wire format on real forecasts: bytes per target, budget use, codec timings.

Replays the default scenario (builtin:urban, seed 0) and, when their excerpts are present, the
Argoverse 2 log and the Lyft L5 scene, takes every vehicle's forecasts at every tick as it would broadcast them
(signed, within the 1500-byte budget, priority by the nearest peer with the staleness credit),
and prints the mean bytes per target (packet bytes / targets, header and signature included;
pooled over the vehicles, then the range of the vehicles' own figures), the packet sizes, the part of a
packet that does not depend on its targets (B fixed: header, sender id, signature) and the bytes per
target beyond it (B/tgt net), how often the budget rule had to leave targets out, and the time of codec
encode, codec decode, Ed25519 sign and verify for a 50-target, 20-step packet.
Usage: python tests/benchmarks/bench_codec.py [--seed 0] [--predictor kf|lstm|transformer] [--max-bytes 1500] [--repeats 7]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from launcher.train_dictionary import replay_forecasts
from vehicle_agent.codec.packet import DEFAULT_POSITION_QUANTUM_M, ForecastPacket, decode_packet, encode_packet, encode_within_budget
from vehicle_agent.codec.priority import LeftOutTracker, priority_order
from vehicle_agent.codec.signing import PacketSigner, PacketVerifier, derive_keypair
from vehicle_agent.prediction.forecast import ForecastSet

DATASETS = Path(__file__).resolve().parents[2].parent / "shared" / "datasets"
AV2_LOG = DATASETS / "av2" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
L5_SCENE = DATASETS / "lyft_l5kit_single_scene" / "single_scene.zarr"


def replay_sizes(
    spec: str, seed: int, max_bytes: int, quantum_m: float, predictor: str = "kf"
) -> tuple[dict[str, float], list[tuple[tuple[float, float, float], ForecastSet]]]:
    records = list(replay_forecasts(spec, seed, predictor))
    poses_by_tick: dict[int, dict[str, tuple[float, float, float]]] = collections.defaultdict(dict)
    for vehicle, tick, _, pose, _ in records:
        poses_by_tick[tick][vehicle] = pose
    signers = {vehicle: PacketSigner(derive_keypair(seed, vehicle)[0]) for vehicle in {r[0] for r in records}}
    verifier = PacketVerifier({vehicle: signer.public_key_bytes for vehicle, signer in signers.items()})
    trackers = {vehicle: LeftOutTracker() for vehicle in signers}
    sizes, targets, budgeted, left_out = [], [], 0, 0
    fixed_bytes = []  # the same packet without its targets: header, sender id, signature
    empty_bytes: dict[str, int] = {}
    vehicle_bytes: dict[str, int] = collections.Counter()
    vehicle_targets: dict[str, int] = collections.Counter()
    for vehicle, tick, gps_ns, pose, forecasts in records:
        peers = np.array([p[:2] for v, p in poses_by_tick[tick].items() if v != vehicle]).reshape(-1, 2)
        tracker = trackers[vehicle]
        order = priority_order(forecasts, peers, tracker.packets_since_sent(forecasts.target_id))
        packet = ForecastPacket(vehicle, tick, gps_ns, pose, forecasts, position_quantum_m=quantum_m)
        encoded = encode_within_budget(packet, signers[vehicle], max_bytes, order)
        tracker.record(forecasts.target_id, encoded.included)
        decoded = decode_packet(encoded.payload, verifier)  # every packet must survive its receiver
        assert decoded.forecasts.n_targets == encoded.included.shape[0]
        sizes.append(len(encoded.payload))
        targets.append(int(encoded.included.shape[0]))
        if vehicle not in empty_bytes:  # depends only on the sender id (and the header's fixed size)
            empty = ForecastSet.empty(forecasts.prediction_time_ns, forecasts.step_s, forecasts.n_steps)
            empty_bytes[vehicle] = len(encode_packet(dataclasses.replace(packet, forecasts=empty), signers[vehicle]))
        fixed_bytes.append(empty_bytes[vehicle])
        vehicle_bytes[vehicle] += len(encoded.payload)
        vehicle_targets[vehicle] += int(encoded.included.shape[0])
        budgeted += encoded.left_out > 0
        left_out += encoded.left_out
    sizes_a, targets_a = np.array(sizes), np.array(targets)
    carrying = targets_a > 0
    per_vehicle = [vehicle_bytes[v] / vehicle_targets[v] for v in vehicle_bytes if vehicle_targets[v]]
    summary = {
        "packets": len(sizes),
        "targets_mean": float(targets_a.mean()),
        "targets_max": int(targets_a.max()),
        "bytes_per_target": float(sizes_a.sum() / max(targets_a.sum(), 1)),
        "bytes_per_target_vehicle_min": min(per_vehicle),
        "bytes_per_target_vehicle_max": max(per_vehicle),
        "bytes_per_target_packet_mean": float(np.mean(sizes_a[carrying] / targets_a[carrying])),
        "bytes_mean": float(sizes_a.mean()),
        "fixed_bytes_mean": float(np.mean(fixed_bytes)),
        "target_bytes": float((sizes_a.sum() - np.sum(fixed_bytes)) / max(targets_a.sum(), 1)),
        "bytes_max": int(sizes_a.max()),
        "budget_share": budgeted / len(sizes),
        "left_out": left_out,
    }
    return summary, [(pose, forecasts) for _, _, _, pose, forecasts in records]


def fifty_targets(
    records: list[tuple[tuple[float, float, float], ForecastSet]], n: int = 50
) -> tuple[tuple[float, float, float], ForecastSet]:
    """A realistic n-target forecast set: the largest real one topped up with other real targets."""
    pose, base = max(records, key=lambda r: r[1].n_targets)
    pool = [base] + [f for _, f in records if f.n_targets and f.n_steps == base.n_steps]
    fields = [f.name for f in ForecastSet.__dataclass_fields__.values() if f.name not in ("prediction_time_ns", "step_s")]
    merged = {name: np.concatenate([getattr(f, name) for f in pool[:50]])[:n] for name in fields}
    merged["target_id"] = np.arange(n, dtype=np.int64) + 1  # distinct ids
    return pose, ForecastSet(prediction_time_ns=base.prediction_time_ns, step_s=base.step_s, **merged)


def timed_us(fn: object, repeats: int, number: int) -> tuple[float, float]:
    """(best, median) microseconds per call over `repeats` runs of `number` calls."""
    runs = []
    for _ in range(repeats):
        started = time.perf_counter()
        for _ in range(number):
            fn()  # type: ignore[operator]
        runs.append((time.perf_counter() - started) / number * 1e6)
    return min(runs), statistics.median(runs)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--predictor", default="kf", choices=["kf", "lstm", "transformer"], help="whose forecasts the packets carry")
    parser.add_argument("--max-bytes", type=int, default=1500)
    parser.add_argument("--quantum", type=float, default=DEFAULT_POSITION_QUANTUM_M, help="forecast position quantum (m)")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()

    specs = [("builtin:urban", f"builtin:urban seed {args.seed}")]
    if AV2_LOG.exists():
        specs.append((f"av2:{AV2_LOG}", "av2 7fab2350"))
    if L5_SCENE.exists():
        specs.append((f"l5kit:{L5_SCENE}", "l5kit single scene"))
    print(
        f"predictor {args.predictor}, max_bytes {args.max_bytes}, forecast quantum {args.quantum} m (max position error "
        f"{args.quantum / 2:.3f} m), signed (Ed25519)"
    )
    print(
        f"{'scenario':>24} {'packets':>7} {'tgt/pkt':>7} {'tgt max':>7} {'B/target':>8} {'per vehicle':>11} {'B/tgt/pkt':>9} "
        f"{'B mean':>7} {'B max':>6} {'B fixed':>7} {'B/tgt net':>9} {'budget':>7} {'left out':>8}"
    )
    urban_records = None
    for spec, label in specs:
        summary, records = replay_sizes(spec, args.seed, args.max_bytes, args.quantum, args.predictor)
        urban_records = urban_records or records
        print(
            f"{label:>24} {summary['packets']:7d} {summary['targets_mean']:7.1f} {summary['targets_max']:7d} "
            f"{summary['bytes_per_target']:8.2f} "
            f"{summary['bytes_per_target_vehicle_min']:5.1f}-{summary['bytes_per_target_vehicle_max']:<5.1f} "
            f"{summary['bytes_per_target_packet_mean']:9.2f} {summary['bytes_mean']:7.0f} {summary['bytes_max']:6d} "
            f"{summary['fixed_bytes_mean']:7.1f} {summary['target_bytes']:9.2f} {summary['budget_share']:7.1%} {summary['left_out']:8d}"
        )

    assert urban_records is not None
    pose, forecasts = fifty_targets(urban_records)
    signer = PacketSigner(derive_keypair(0, "iv_0")[0])
    verifier = PacketVerifier({"iv_0": signer.public_key_bytes})
    packet = ForecastPacket("iv_0", 1, 0, pose, forecasts, position_quantum_m=args.quantum)
    payload = encode_packet(packet, max_bytes=None)
    signed = encode_packet(packet, signer, max_bytes=None)
    body, signature = signed[:-64], signed[-64:]
    number = 400
    timings = {
        "codec encode": timed_us(lambda: encode_packet(packet, max_bytes=None), args.repeats, number),
        "codec decode": timed_us(lambda: decode_packet(payload), args.repeats, number),
        "Ed25519 sign": timed_us(lambda: signer.sign(body), args.repeats, number),
        "Ed25519 verify": timed_us(lambda: verifier.verify("iv_0", body, signature), args.repeats, number),
    }
    print(
        f"\n{forecasts.n_targets} targets x {forecasts.n_steps} steps: {len(payload)} bytes unsigned, {len(signed)} signed "
        f"({len(signed) / forecasts.n_targets:.1f} B/target)"
    )
    for name, (best, median) in timings.items():
        print(f"{name:>16}: best {best:7.1f} us, median {median:7.1f} us")
    best_total = timings["codec encode"][0] + timings["codec decode"][0]
    median_total = timings["codec encode"][1] + timings["codec decode"][1]
    print(f"{'codec total':>16}: best {best_total:7.1f} us, median {median_total:7.1f} us (budget 200 us; sign + verify apart)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
