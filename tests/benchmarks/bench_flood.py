"""Benchmark: the default scenario in realtime, undisturbed and under a flood of hostile packets.

Each flooded run gets the integration test's intruder (tests/integration/support.py): six
targeted attacks, then 100,000 hostile buffers at 10,000 packets/s on a genuine vehicle's own key
(garbage, replays, mutated, cut and overwritten copies of genuine packets, and copies signed by
the intruder under an unknown certificate digest or under its revoked certificate), then 1,000 on
a rogue key. Prints per run and vehicle the fused ADE and TSR_0.5, the agent's CPU seconds, its
missed frames and the hostile packets that reached it, then per vehicle the spread (min..max) of
the undisturbed runs next to the flooded ones, and how many genuine packets went missing on the
way (sent by a peer, never received or refused: with --sender-rate-cap, the router must cut none of them).
Usage: python tests/benchmarks/bench_flood.py [--runs 2] [--sender-rate-cap]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # run from anywhere in the checkout

from tests.integration.support import read_metrics, run_realtime_under_attack


def _figures(out: Path) -> dict[str, tuple[float, float, float, int, int, int]]:
    """Per vehicle: fused ADE, TSR_0.5, CPU s, missed frames, hostile packets refused, genuine
    packets of its peers it never received."""
    vehicles = read_metrics(out)["vehicles"]
    sent = {name: v["packets"]["sent"] for name, v in vehicles.items()}
    figures = {}
    for name, v in vehicles.items():
        packets = v["packets"]
        missing = sum(sent[peer] - packets["received_by_sender"].get(peer, 0) for peer in sent if peer != name)
        # every refusal less the peers' packets it did not take (the genuine refusals, where none
        # was lost on the way): replays of old packets are refused as stale on arrival, for one
        hostile = sum(packets["rejected"].values()) - missing
        fusion = v["settings"]["fusion"]
        figures[name] = (fusion["ade_m"], fusion["tsr_0_5"], v["cpu_s"], v["deadlines"]["missed"], hostile, missing)
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=2, help="runs of each kind")
    parser.add_argument(
        "--sender-rate-cap", action=argparse.BooleanOptionalAction, default=False, help="the router's per-session cap in the flooded runs"
    )
    args = parser.parse_args()
    results: dict[str, list[dict[str, tuple[float, float, float, int, int, int]]]] = {"undisturbed": [], "flooded": []}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.runs):
            for kind, runs in results.items():
                out = Path(tmp) / f"{kind}{k}"
                if kind == "flooded":
                    attacked = run_realtime_under_attack(out, sender_rate_cap=args.sender_rate_cap)
                    code = attacked.result.returncode
                else:
                    command = [sys.executable, "-m", "launcher", "run", "--mode", "realtime", "--out", str(out), "--no-progress"]
                    code = subprocess.run(command, capture_output=True, check=False).returncode
                if code != 0:
                    print(f"{kind} run {k} failed (exit {code}); see {out}/logs", file=sys.stderr)
                    return 1
                figures = _figures(out)
                runs.append(figures)
                for name, (ade, tsr, cpu, missed, hostile, missing) in sorted(figures.items()):
                    print(
                        f"{kind:>11} {k} {name}: fused ADE {ade:.4f} m, TSR {tsr:.4f}, CPU {cpu:.1f} s, missed {missed} frames, "
                        f"hostile packets received {hostile}, peers' packets not received or refused {missing}"
                    )
    print("per vehicle, min..max over the runs: undisturbed | flooded")
    for name in sorted(results["undisturbed"][0]):
        parts = []
        for kind in ("undisturbed", "flooded"):
            columns = list(zip(*(run[name] for run in results[kind]), strict=True))
            parts.append(
                f"ADE {min(columns[0]):.4f}..{max(columns[0]):.4f} TSR {min(columns[1]):.4f}..{max(columns[1]):.4f} "
                f"CPU {min(columns[2]):.1f}..{max(columns[2]):.1f} s"
            )
        print(f"{name}: {parts[0]} | {parts[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
