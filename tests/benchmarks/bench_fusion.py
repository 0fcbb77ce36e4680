"""Benchmark the late-fusion operators (vehicle_agent/collaboration/fusion/), single thread.

Workload: N targets, each seen by S senders whose 2 s forecasts at 10 Hz (H = 20 steps) are
pooled on the receiver's timeline; fuse_local on N Category L nodes, fuse_shared on N Category S
nodes, and fuse_cycle on both at once (the same N pools as N Category L and N Category S nodes,
as one collaboration cycle). Prints, per fuser kind, ms per fusion step for the first call (cold
cache) and the steady state (repeated calls with slightly perturbed inputs, warm cache), the fused
ADE against the ground truth, and the largest fused-mean difference between "gp" and "gp-exact".
"steady ms" is the call's wall time; "CPU ms" the process's CPU time per steady call.

By default shares are on the receiver's tick grid (lockstep peers: senders' prediction times are
whole ticks earlier, so their samples coincide in time); --jitter-ms spreads every share's times
by a random offset, as peers with unsynchronized clocks in realtime mode would.

Usage: python tests/benchmarks/bench_fusion.py [--nodes 50] [--shares 6] [--steps 20] [--jitter-ms 0]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np

from vehicle_agent import compiled
from vehicle_agent.collaboration.fusion import FUSER_KINDS, Fuser, LocalNodes, PooledSamples, SharedNodes, make_fuser
from vehicle_agent.typing import NDArrayFloat

DT_S = 0.1


def build_workload(n: int, shares: int, steps: int, jitter_s: float, seed: int) -> dict[str, NDArrayFloat | PooledSamples]:
    """Smooth constant-turn trajectories; ego forecast with a drifting bias; shares with per-sender
    bias and noise scaled by their stated variance, each anchored 0..3 ticks before the receiver."""
    rng = np.random.default_rng(seed)
    query = np.arange(1, steps + 1) * DT_S
    speed = rng.uniform(2.0, 15.0, n)
    heading = rng.uniform(-np.pi, np.pi, n)
    yaw_rate = rng.normal(0.0, 0.2, n)
    start = rng.uniform(-50.0, 50.0, (n, 2))

    def position(i: int, t: NDArrayFloat) -> NDArrayFloat:
        ang = heading[i] + yaw_rate[i] * t
        return start[i] + np.stack([speed[i] * t * np.cos(ang), speed[i] * t * np.sin(ang)], axis=-1)

    truth = np.stack([position(i, query) for i in range(n)])
    ego_var = np.broadcast_to((0.05 + 0.3 * query**2)[None, :, None], (n, steps, 2)).copy()
    ego = truth + rng.normal(0.0, 0.5, (n, 1, 2)) * query[None, :, None]
    # the ego's current state (t = 0): 5 cm of filter error, from its own generator (the pools stay those of the seed)
    ego_state = start + np.random.default_rng([seed, 1]).normal(0.0, 0.05, (n, 2))
    times, means, variances = [], [], []
    for i in range(n):
        t_i, m_i, v_i = [], [], []
        for _ in range(shares):
            delay_ticks = int(rng.integers(0, 4))
            horizon = np.arange(1, steps + 1) * DT_S
            t = horizon - delay_ticks * DT_S + rng.uniform(-jitter_s, jitter_s)
            keep = t > 0.0  # the aligner drops samples before the receiver's prediction time
            var = (0.02 + 0.1 * horizon**2)[:, None] * np.ones(2) * rng.uniform(0.5, 2.0)
            bias = rng.normal(0.0, 0.3, 2) * horizon[:, None]
            obs = position(i, t) + bias + rng.normal(0.0, 1.0, (steps, 2)) * np.sqrt(var) * 0.5
            t_i.append(t[keep]), m_i.append(obs[keep]), v_i.append(var[keep])
        times.append(np.concatenate(t_i)), means.append(np.concatenate(m_i)), variances.append(np.concatenate(v_i))
    return {
        "query": query,
        "truth": truth,
        "ego": ego,
        "ego_state": ego_state,
        "ego_var": ego_var,
        "pool": PooledSamples.from_lists(times, means, variances),
    }


def perturbed(pool: PooledSamples, rng: np.random.Generator) -> PooledSamples:
    """The pool of the next cycle, roughly: positions move by ~2 cm, variances by ~5 %."""
    return PooledSamples(
        times_s=pool.times_s,
        mean_xy_m=pool.mean_xy_m + rng.normal(0.0, 0.02, pool.mean_xy_m.shape),
        var_xy_m2=pool.var_xy_m2 * np.exp(rng.normal(0.0, 0.05, pool.var_xy_m2.shape)),
        mask=pool.mask,
    )


def ade_m(mean: NDArrayFloat, truth: NDArrayFloat) -> float:
    return float(np.linalg.norm(mean - truth, axis=-1).mean())


def run_kind(kind: str, work: dict, category: str, pools: list[PooledSamples]) -> dict[str, object]:
    """Cold call on the base pool, then one call per perturbed pool (warm cache)."""
    keys = list(range(work["pool"].n_nodes))

    def call(f: Fuser, pool: PooledSamples) -> tuple[NDArrayFloat, NDArrayFloat]:
        if category == "local":
            return f.fuse_local(keys, work["query"], work["ego"], work["ego_var"], pool, work["ego_state"])
        return f.fuse_shared(keys, work["query"], pool)

    return _timed_calls(make_fuser(kind), call, work, pools)


def _timed_calls(fuser: Fuser, call, work: dict, pools: list[PooledSamples]) -> dict[str, object]:
    """A cold call on the base pool, then one timed call per perturbed pool."""
    start = time.perf_counter()
    cold_out = call(fuser, work["pool"])
    cold_ms = (time.perf_counter() - start) * 1e3
    steady_ms, steady_out = [], []
    cpu_start = time.process_time()
    for pool in pools:
        start = time.perf_counter()
        steady_out.append(call(fuser, pool))
        steady_ms.append((time.perf_counter() - start) * 1e3)
    cpu_ms = (time.process_time() - cpu_start) * 1e3 / max(len(pools), 1)
    return {"cold_ms": cold_ms, "steady_ms": steady_ms, "cpu_ms": cpu_ms, "cold": cold_out, "steady": steady_out}


def run_cycle_kind(kind: str, work: dict, pools: list[PooledSamples]) -> dict[str, object]:
    """fuse_cycle with the N pools as Category L nodes (keys 0..N-1) and as Category S nodes
    (keys N..2N-1): a cold call on the base pool, then one call per perturbed pool."""
    n = work["pool"].n_nodes
    local_keys, shared_keys = list(range(n)), list(range(n, 2 * n))

    def call(f: Fuser, pool: PooledSamples) -> tuple[NDArrayFloat, ...]:
        return f.fuse_cycle(
            work["query"], LocalNodes(local_keys, work["ego_state"], work["ego"], work["ego_var"], pool), SharedNodes(shared_keys, pool)
        )

    fuser = make_fuser(kind)
    return _timed_calls(fuser, call, work, pools)


def report_cycle(work: dict, pools: list[PooledSamples], exact_repeats: int) -> None:
    """fuse_cycle of "gp" and "gp-exact": ms per cycle (cold, steady), ADE per category, gp vs gp-exact."""
    print()
    print(
        f"{'fuse_cycle':<10} {'kind':<10} {'cold ms':>9} {'steady ms (median)':>19} {'steady ms (mean)':>17} {'CPU ms (mean)':>14} "
        f"{'ADE L m':>8} {'ADE S m':>8}"
    )
    results = {}
    for kind in ("gp", "gp-exact"):
        res = run_cycle_kind(kind, work, pools[:exact_repeats] if kind == "gp-exact" else pools)
        results[kind] = res
        steady = res["steady_ms"]
        print(
            f"{'L + S':<10} {kind:<10} {res['cold_ms']:9.2f} {statistics.median(steady):19.3f} {statistics.fmean(steady):17.3f} "
            f"{res['cpu_ms']:14.3f} "
            f"{ade_m(res['cold'][0], work['truth']):8.4f} {ade_m(res['cold'][2], work['truth']):8.4f}"
        )
    gp, exact = results["gp"], results["gp-exact"]
    for label, idx in (("L", 0), ("S", 2)):
        cold = float(np.abs(gp["cold"][idx] - exact["cold"][idx]).max())
        steady = [float(np.abs(g[idx] - e[idx]).max()) for g, e in zip(gp["steady"], exact["steady"])]
        print(f"  gp vs gp-exact ({label}): max |mean diff| cold {cold:.2e} m, steady (first {len(steady)} cycles) {max(steady):.2e} m")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=50)
    parser.add_argument("--shares", type=int, default=6)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--jitter-ms", type=float, default=0.0)
    parser.add_argument("--repeats", type=int, default=50, help="steady-state calls per kind")
    parser.add_argument("--exact-repeats", type=int, default=3, help="steady-state calls for gp-exact (slow)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    # "gp" runs compiled kernels: load them (or compile them, once) before anything is timed
    started = time.perf_counter()
    compiled.warm_up(["gp-fusion"])
    print(f"gp kernels loaded in {time.perf_counter() - started:.2f} s (compiled when not cached yet)")
    work = build_workload(args.nodes, args.shares, args.steps, args.jitter_ms * 1e-3, args.seed)
    rng = np.random.default_rng(args.seed + 1)
    pools = [perturbed(work["pool"], rng) for _ in range(args.repeats)]
    pool = work["pool"]
    print(
        f"workload: {args.nodes} nodes x {args.shares} shares x {args.steps} steps, "
        f"{int(pool.mask.sum())} samples (M = {pool.times_s.shape[1]}), "
        f"{len(np.unique(np.round(pool.times_s[pool.mask], 9)))} distinct sample times, jitter {args.jitter_ms:g} ms"
    )
    header = (
        f"{'category':<8} {'kind':<10} {'cold ms':>9} {'steady ms (median)':>19} {'steady ms (mean)':>17} {'CPU ms (mean)':>14} "
        f"{'ADE m':>8}"
    )

    def row(category: str, label: str, res: dict[str, object]) -> str:
        steady = res["steady_ms"]
        return (
            f"{category:<8} {label:<10} {res['cold_ms']:9.2f} {statistics.median(steady):19.3f} "
            f"{statistics.fmean(steady):17.3f} {res['cpu_ms']:14.3f} {ade_m(res['cold'][0], work['truth']):8.4f}"
        )

    for category in ("local", "shared"):
        print()
        print(header)
        results: dict[str, dict[str, object]] = {}
        for kind in FUSER_KINDS:
            kind_pools = pools[: args.exact_repeats] if kind == "gp-exact" else pools
            results[kind] = run_kind(kind, work, category, kind_pools)
            print(row(category, kind, results[kind]))
        gp, exact = results["gp"], results["gp-exact"]
        diff_cold = float(np.abs(gp["cold"][0] - exact["cold"][0]).max())
        diffs = [float(np.abs(g[0] - e[0]).max()) for g, e in zip(gp["steady"], exact["steady"])]
        var_rel = float(np.max(np.abs(gp["cold"][1] - exact["cold"][1]) / exact["cold"][1]))
        pairs = list(zip(gp["steady"], exact["steady"]))
        ade_gap = max(abs(ade_m(g[0], work["truth"]) - ade_m(e[0], work["truth"])) for g, e in pairs)
        print(
            f"  gp vs gp-exact: max |mean diff| cold {diff_cold:.2e} m, steady (first {len(diffs)} calls) {max(diffs):.2e} m; "
            f"max rel. variance diff cold {var_rel:.2e}; max ADE gap {ade_gap:.2e} m"
        )
    report_cycle(work, pools, args.exact_repeats)


if __name__ == "__main__":
    main()
