"""Benchmark: the default scenario in lockstep, end to end with real processes.

Prints, per seed, the speed-up over real time (sim_s / (wall_s - startup_s)) and start-up time.
Usage: python tests/benchmarks/bench_lockstep.py [--seeds 0 1 2] [--scenario builtin:urban]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--scenario", default="builtin:urban")
    parser.add_argument("--mode", default="lockstep")
    args = parser.parse_args()
    speedups, startups = [], []
    print(f"{'seed':>4} {'sim_s':>7} {'wall_s':>7} {'startup_s':>9} {'speed-up':>8}")
    for seed in args.seeds:
        with tempfile.TemporaryDirectory() as out:
            cmd = [
                sys.executable,
                "-m",
                "launcher",
                "run",
                "--scenario",
                args.scenario,
                "--seed",
                str(seed),
                "--mode",
                args.mode,
                "--out",
                out,
                "--no-progress",
            ]
            result = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if result.returncode != 0:
                print(result.stderr, file=sys.stderr)
                return 1
            timing = json.loads((Path(out) / "metrics.json").read_text())["timing"]
        speedup = timing["sim_s"] / (timing["wall_s"] - timing["startup_s"])
        speedups.append(speedup)
        startups.append(timing["startup_s"])
        print(f"{seed:>4} {timing['sim_s']:>7.2f} {timing['wall_s']:>7.2f} {timing['startup_s']:>9.2f} {speedup:>7.1f}x")
    print(f"mean speed-up {statistics.mean(speedups):.1f}x real time, mean start-up {statistics.mean(startups):.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
