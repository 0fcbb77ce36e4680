"""Benchmark: how the fleet scales, end to end with real processes (issue "Scale and speed").

For each fleet size it runs the built-in grid scene in realtime (fusion on, Kalman predictor) and
prints, over the fleet's vehicles:
- missed: the share of frames whose cycle ended after the next frame was due (`deadlines`);
- tick p50 / p95: the median over vehicles of each vehicle's tick p50, and the worst tick p95 (ms);
- CPU: the mean agent's CPU seconds per second of the run, from its clock's start on (1.0 = one
  core kept busy; start-up, ~40 % of a 16-vehicle run's wall time, is left out of both);
- RSS: the mean and the largest agent peak RSS (MB);
- pace: simulated seconds / (wall seconds - start-up), 1.0 for a run that keeps up.
Then the lockstep speed-up of the default scenario (4 vehicles, fusion on), as bench_lockstep.py.

Usage: python tests/benchmarks/bench_scale.py [--sizes 4 8 16 32] [--seed 0] [--phases aligned|random] [--lockstep-seeds 0]
(runs `python -m launcher` from the working directory: run it from another checkout to measure that
one; figures move with the machine's load, so compare sizes within one run)
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any


def _run(args: list[str], out: Path) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "launcher", "run", *args, "--out", str(out), "--no-progress"]
    result = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({result.returncode}):\n{result.stderr[-4000:]}")
    metrics: dict[str, Any] = json.loads((out / "metrics.json").read_text())
    return metrics


def _fleet_row(metrics: dict[str, Any]) -> dict[str, float]:
    vehicles = list(metrics["vehicles"].values())
    timing = metrics["timing"]
    run_s = timing["wall_s"] - timing["startup_s"]
    frames = sum(v["deadlines"]["frames"] for v in vehicles)
    missed = sum(v["deadlines"]["missed"] for v in vehicles)
    return {
        "vehicles": len(vehicles),
        "missed_pct": 100.0 * missed / max(frames, 1),
        "tick_p50_ms": statistics.median(v["runtime_ms"]["tick_p50"] for v in vehicles),
        "tick_p95_ms": max(v["runtime_ms"]["tick_p95"] for v in vehicles),
        # CPU from the run clock's start on over the run's own seconds (start-up left out of both)
        "cpu_per_s": statistics.mean(v["cpu_run_s"] for v in vehicles) / max(run_s, 1e-9),
        "rss_mean_mb": statistics.mean(v["rss_mb"] for v in vehicles),
        "rss_max_mb": max(v["rss_mb"] for v in vehicles),
        "pace": timing["sim_s"] / max(run_s, 1e-9),
        "startup_s": timing["startup_s"],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 16, 32])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fusion", default="gp")
    parser.add_argument(
        "--phases",
        choices=["aligned", "random"],
        default="random",
        help="the realtime fleet's frame phases (launch-scenario run --phases; random is its default)",
    )
    parser.add_argument("--lockstep-seeds", type=int, nargs="*", default=[0])
    args = parser.parse_args()
    heads = ["IVs", "missed", "tick p50", "tick p95", "CPU/agent", "RSS mean", "RSS max", "pace", "start-up"]
    widths = [4, 7, 9, 9, 9, 9, 8, 5, 8]
    print(" ".join(f"{head:>{width}}" for head, width in zip(heads, widths, strict=True)))
    for size in args.sizes:
        with tempfile.TemporaryDirectory() as out:
            spec = f"builtin:grid?ivs={size}"
            command = ["--scenario", spec, "--seed", str(args.seed), "--mode", "realtime", "--fusion", args.fusion, "--phases", args.phases]
            metrics = _run(command, Path(out) / "run")
        row = _fleet_row(metrics)
        cells = [
            f"{row['vehicles']:>4}",
            f"{row['missed_pct']:>6.2f}%",
            f"{row['tick_p50_ms']:>7.1f}ms",
            f"{row['tick_p95_ms']:>7.1f}ms",
            f"{row['cpu_per_s']:>8.2f}c",
            f"{row['rss_mean_mb']:>7.0f}MB",
            f"{row['rss_max_mb']:>6.0f}MB",
            f"{row['pace']:>4.2f}x",
            f"{row['startup_s']:>7.1f}s",
        ]
        print(" ".join(cells), flush=True)
    speedups = []
    for seed in args.lockstep_seeds:
        with tempfile.TemporaryDirectory() as out:
            metrics = _run(["--seed", str(seed), "--mode", "lockstep", "--fusion", args.fusion], Path(out) / "run")
        timing = metrics["timing"]
        speedups.append(timing["sim_s"] / (timing["wall_s"] - timing["startup_s"]))
        print(f"lockstep, default scenario, seed {seed}: {speedups[-1]:.1f}x real time (start-up {timing['startup_s']:.1f} s)", flush=True)
    if speedups:
        print(f"lockstep mean speed-up {statistics.mean(speedups):.1f}x real time")
    return 0


if __name__ == "__main__":
    sys.exit(main())
