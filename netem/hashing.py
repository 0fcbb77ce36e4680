"""The stable 64-bit hash of vehicle ids that seeds every keyed random stream of a run.

The channel's packet draws (netem/channel.py) and the noisy detector's frame draws
(vehicle_agent/perception/noisy.py) key their seeds with it. It lives here, in a module of its
own with no dependencies, because netem imports nothing from vehicle_agent (vehicle_agent
imports netem), so this is the lowest place both can reach.
"""

from __future__ import annotations

import functools
import hashlib


@functools.lru_cache(maxsize=4096)
def stable_hash(text: str) -> int:
    """A 64-bit hash of `text`, the same in every process and Python version (the built-in
    hash is salted per process)."""
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "little")
