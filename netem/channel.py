"""Channel models applied in the application, at the receiver, per (sender, receiver, packet).

A model decides the emulated arrival time or the loss of every packet from the run seed and the
link's stable key, so lockstep runs deliver identically whatever the OS scheduling. Times are
GPS nanoseconds in lockstep and wall-derived GPS nanoseconds in realtime.

The V2V model (paper section 5.3), per packet of b bytes on a link within range:

* dropped with probability p_drop(b): 0 for b <= 400, 0.08 for 400 < b <= 900, 0.10 above;
* otherwise delayed by  delay_ms = s * (k * b + X),  ln X ~ N(mu, sigma^2),  k = 0.0197 ms/B,
  mu = 3.135, sigma = 0.182 (X in ms), s = delay_scale = 1 (0: no delay; the draws are the
  same at every scale, so a packet's delay at scale 2 is twice its delay at scale 1);
* beyond the communication range (default 300 m) the packet is lost as `out_of_range`.

Every parameter can be overridden per (sender, receiver) link (`LinkOverride`, glob patterns,
`*` = any vehicle); the parameters and their validation: netem/params.py. Profiles:
`make_channel(profile, seed)`; TOML profile files: netem/profile.py.

Randomness: the draws of packet `sequence` on link (sender -> receiver) are the output words of
`np.random.SeedSequence([seed, stable_hash(sender), stable_hash(receiver), sequence])`:
word 0 decides the drop, words 1 and 2 give the delay's normal variate (Box-Muller), so the
two are independent streams and a packet gets the same delay whether drops are on or off.
SeedSequence is numpy's hash-based seed generator; its words are used directly because
building a PCG64 Generator per packet costs about 3x more (the receive path calls `deliver`
for every packet on Zenoh's threads).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from netem.hashing import stable_hash
from netem.params import IDEAL_PARAMS, INF, ChannelParams, LinkOverride
from netem.profile import load_profile

_U53 = 2.0**-53  # one unit of a 53-bit uniform
_TWO_PI = 2.0 * math.pi
_NS_PER_MS = 1_000_000


@dataclasses.dataclass(frozen=True, slots=True)
class Delivery:
    """Outcome of one packet on one link."""

    arrival_ns: int | None  # None: lost on the channel; else send_ns + delay_ns
    reason: str | None = None  # why it was lost ("out_of_range", "dropped", ...)
    delay_ns: int | None = None  # emulated channel delay; None when lost

    @property
    def lost(self) -> bool:
        return self.arrival_ns is None


class ChannelModel(Protocol):
    @property
    def name(self) -> str:
        """The profile's name."""
        ...

    @property
    def params(self) -> ChannelParams:
        """The parameters of links without an override."""
        ...

    def deliver(self, sender: str, receiver: str, sequence: int, size_bytes: int, send_ns: int, distance_m: float) -> Delivery:
        """Arrival time (or loss) of packet `sequence` from `sender` at `receiver`."""
        ...


# --- seeding ------------------------------------------------------------------------------------


def _uint32_words(value: int) -> list[int]:
    """`value` as little-endian 32-bit words, the way SeedSequence splits an int of its entropy
    list, so a pre-split entropy array seeds exactly like [seed, hash, hash, sequence]."""
    words = [value & 0xFFFFFFFF]
    value >>= 32
    while value:
        words.append(value & 0xFFFFFFFF)
        value >>= 32
    return words


def packet_seed_sequence(seed: int, sender: str, receiver: str, sequence: int) -> np.random.SeedSequence:
    """The seed of the draws of one packet on one link (the reference form; `deliver` builds
    the same sequence from pre-split words)."""
    return np.random.SeedSequence([int(seed), stable_hash(sender), stable_hash(receiver), int(sequence)])


# --- models -------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class IdealChannel:
    """No delay, no loss, unlimited range: the profile `none`."""

    name: str = "none"

    @property
    def params(self) -> ChannelParams:
        return IDEAL_PARAMS

    def link_params(self, sender: str, receiver: str) -> ChannelParams:
        return IDEAL_PARAMS

    def deliver(self, sender: str, receiver: str, sequence: int, size_bytes: int, send_ns: int, distance_m: float) -> Delivery:
        return Delivery(arrival_ns=send_ns, delay_ns=0)


class NetemChannel:
    """The V2V model of paper section 5.3 with a range cut-off and per-link overrides.

    Thread-safe: the only state is a cache of resolved links (a dict; resolving twice is harmless).
    A distance that is NaN counts as out of range when the link's range is finite.
    """

    def __init__(self, params: ChannelParams, seed: int, links: Sequence[LinkOverride] = (), name: str = "netem") -> None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"channel seed must be a non-negative integer, got {seed!r}")
        self.name = name
        self.params = params
        self.seed = int(seed)
        self.links = tuple(links)
        self._seed_words = _uint32_words(self.seed)
        self._link_cache: dict[tuple[str, str], tuple[ChannelParams, list[int]]] = {}

    def __repr__(self) -> str:
        return f"NetemChannel(name={self.name!r}, seed={self.seed}, params={self.params!r}, links={len(self.links)})"

    def link_params(self, sender: str, receiver: str) -> ChannelParams:
        """The parameters in force on the link sender -> receiver."""
        matching = sorted(
            ((link.specificity, index, link) for index, link in enumerate(self.links) if link.matches(sender, receiver)),
            key=lambda item: item[:2],
        )
        overrides: dict[str, Any] = {}
        for _, _, link in matching:  # least specific first, so the most specific is applied last
            overrides.update(link.overrides)
        return dataclasses.replace(self.params, **overrides) if overrides else self.params

    def _link(self, sender: str, receiver: str) -> tuple[ChannelParams, list[int]]:
        key = (sender, receiver)
        link = self._link_cache.get(key)
        if link is None:
            prefix = self._seed_words + _uint32_words(stable_hash(sender)) + _uint32_words(stable_hash(receiver))
            link = (self.link_params(sender, receiver), prefix)
            self._link_cache[key] = link
        return link

    def deliver(self, sender: str, receiver: str, sequence: int, size_bytes: int, send_ns: int, distance_m: float) -> Delivery:
        params, prefix = self._link(sender, receiver)
        if params.range_m != INF and not distance_m <= params.range_m:
            return Delivery(arrival_ns=None, reason="out_of_range")
        if not (params.delay_enabled or params.drop_enabled):
            return Delivery(arrival_ns=send_ns, delay_ns=0)
        if sequence < 0:
            raise ValueError(f"packet sequence must be non-negative, got {sequence}")
        entropy = np.array(prefix + _uint32_words(int(sequence)), dtype=np.uint32)
        w_drop, w_normal_1, w_normal_2 = np.random.SeedSequence(entropy).generate_state(3, np.uint64).tolist()
        if params.drop_enabled and (w_drop >> 11) * _U53 < params.drop_probability(size_bytes):
            return Delivery(arrival_ns=None, reason="dropped")
        if not params.delay_enabled:
            return Delivery(arrival_ns=send_ns, delay_ns=0)
        u1 = ((w_normal_1 >> 11) + 1) * _U53  # (0, 1]: log never sees 0
        u2 = (w_normal_2 >> 11) * _U53
        z = math.sqrt(-2.0 * math.log(u1)) * math.cos(_TWO_PI * u2)
        delay_ms = params.delay_scale * (params.k_ms_per_byte * size_bytes + math.exp(params.lognormal_mu + params.lognormal_sigma * z))
        delay_ns = round(delay_ms * _NS_PER_MS)
        return Delivery(arrival_ns=send_ns + delay_ns, delay_ns=delay_ns)


# --- profiles -----------------------------------------------------------------------------------

NO_CHANNEL = "none"  # the profile of an ideal link: no delay, loss or range
PROFILES = (NO_CHANNEL, "paper-delay", "paper-delay-drop")


def _profile_file(profile: str) -> Path | None:
    """The profile file `profile` names; None for a built-in name; ValueError for neither."""
    if profile in PROFILES:
        return None
    path = Path(profile)
    if path.suffix == ".toml" or path.exists():
        return path
    raise ValueError(f"unknown channel profile {profile!r}; available: {', '.join(PROFILES)}, or the path of a .toml profile file")


def make_channel(profile: str, seed: int) -> ChannelModel:
    """The channel model of a run profile: a built-in name (PROFILES) or a TOML profile file."""
    path = _profile_file(profile)
    if path is not None:
        loaded = load_profile(path)
        return NetemChannel(loaded.params, seed, loaded.links, name=loaded.name)
    if profile == "none":
        return IdealChannel()
    if profile == "paper-delay":
        return NetemChannel(ChannelParams(drop_enabled=False), seed, name=profile)
    return NetemChannel(ChannelParams(), seed, name=profile)  # paper-delay-drop


def profile_clock_overrides(profile: str) -> dict[str, Any] | None:
    """The [clock] table of a run profile as `make_channel` accepts it (a copy, "sync" a nested
    dict): the clock settings that override every vehicle's; None for a built-in profile or a file
    without [clock]. Keys and basic types are checked (netem/profile.py), values by the launcher."""
    path = _profile_file(profile)
    if path is None:
        return None
    clock = load_profile(path).clock
    return copy.deepcopy(clock) if clock is not None else None
