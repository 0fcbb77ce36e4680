"""Benchmark: the default scenario in lockstep, end to end with real processes.

Prints, per seed, the speed-up over real time (sim_s / (wall_s - startup_s): the run and its
shutdown; timing.wall_s stops before the scoring), the speed-up of the clock loop alone (sim_s / the time from every
process ready to the last step done, from the launcher's log), and the start-up time.
Usage: python tests/benchmarks/bench_lockstep.py [--seeds 0 1 2] [--scenario builtin:urban]
(runs `python -m launcher` from the working directory: run it from another checkout to measure that one)
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def _loop_seconds(launcher_log: Path) -> float:
    """Seconds from every process ready to the end of the lockstep loop (the launcher's events)."""
    times = {}
    for line in launcher_log.read_text().splitlines():
        event = json.loads(line)
        times[event["event"]] = event["t_wall"]
    return float(times["lockstep_done"] - times["all_ready"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--scenario", default="builtin:urban")
    parser.add_argument("--mode", default="lockstep")
    args = parser.parse_args()
    speedups, loop_speedups, startups = [], [], []
    print(f"{'seed':>4} {'sim_s':>7} {'wall_s':>7} {'startup_s':>9} {'speed-up':>8} {'loop speed-up':>13}")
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
            loop_s = _loop_seconds(Path(out) / "logs" / "launcher.log")
        speedup = timing["sim_s"] / (timing["wall_s"] - timing["startup_s"])
        loop_speedup = timing["sim_s"] / loop_s
        speedups.append(speedup)
        loop_speedups.append(loop_speedup)
        startups.append(timing["startup_s"])
        figures = f"{timing['sim_s']:>7.2f} {timing['wall_s']:>7.2f} {timing['startup_s']:>9.2f}"
        print(f"{seed:>4} {figures} {speedup:>7.1f}x {loop_speedup:>12.1f}x")
    print(
        f"mean speed-up {statistics.mean(speedups):.1f}x real time (clock loop alone {statistics.mean(loop_speedups):.1f}x), "
        f"mean start-up {statistics.mean(startups):.2f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
