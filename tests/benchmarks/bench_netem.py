"""Benchmark the channel model's per-packet cost: microseconds per `deliver` call per profile.

`deliver` runs for every received packet on Zenoh's callback threads. The calls cycle over 12
links of 4 vehicles, fresh sequences and sizes over 100..1500 bytes, all in range; the
`links` profile is paper-delay-drop plus three [[link]] overrides (resolved once per link, cached).
Usage: python tests/benchmarks/bench_netem.py [--calls 50000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from netem.channel import make_channel

LINKS_PROFILE = """
[model]
range_m = 300
[[link]]
sender = "iv_0"
receiver = "*"
range_m = 150
[[link]]
sender = "*"
receiver = "iv_3"
drop = false
[[link]]
sender = "iv_1"
receiver = "iv_2"
lognormal_mu = 3.3
"""


def bench(channel, calls: int, repeats: int) -> float:
    """Best-of-repeats mean µs per call."""
    vehicles = [f"iv_{k}" for k in range(4)]
    links = [(s, r) for s in vehicles for r in vehicles if s != r]
    sizes = np.random.default_rng(0).integers(100, 1501, calls).tolist()
    work = [(links[i % len(links)], i, sizes[i]) for i in range(calls)]
    best = float("inf")
    for repeat in range(repeats):
        offset = repeat * calls  # fresh sequences every repeat
        start = time.perf_counter()
        for (sender, receiver), sequence, size in work:
            channel.deliver(sender, receiver, offset + sequence, size, 0, 100.0)
        best = min(best, (time.perf_counter() - start) / calls * 1e6)
    return best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--calls", type=int, default=50_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        profile_path = Path(tmp) / "links.toml"
        profile_path.write_text(LINKS_PROFILE)
        for label, profile in (
            ("none", "none"),
            ("paper-delay", "paper-delay"),
            ("paper-delay-drop", "paper-delay-drop"),
            ("links (toml)", str(profile_path)),
        ):
            us = bench(make_channel(profile, seed=0), args.calls, args.repeats)
            print(f"{label:>18}: {us:6.2f} µs per deliver")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
