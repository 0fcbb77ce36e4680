"""A vehicle's local clock: GPS time seen through a true offset and drift, and the vehicle's own,
imperfect, estimate of that offset from its synchronisation method.

The vehicle schedules its frames, predictions and broadcasts on its local clock. It knows its
clock error only through its synchronisation (`ClockConfig.sync`), and states that estimate in its
packets; receivers align with it. So a synchronisation error shows up in what peers receive
exactly as it would on the road.

True clock (ClockConfig): local = gps + offset_s + drift_ppm * 1e-6 * (gps - epoch).

Estimate (ClockSyncConfig): the vehicle refreshes its offset estimate at sync updates
n = 0, 1, 2, ... at the local readings local(epoch) + n * update_interval_s. At update n the
estimate is the true offset at that instant plus

    e_n = bias + x_n,   x_0 ~ N(0, std^2),   x_n = rho * x_(n-1) + sqrt(1 - rho^2) * std * w_n,
    rho = exp(-update_interval_s / correlation_s),   w_n ~ N(0, 1) independent,

an AR(1) (discretised first-order Gauss-Markov) sequence of stationary std `error_std_ms`. Between
updates the estimate holds, so the drift accrues as real error (drift_ppm * 1e-6 * elapsed).
Readings before update 0 use update 0. With sync model "none" (or offset_known = false) the
vehicle states 0. The w_n are the standard normals of one numpy Generator per clock, seeded from
`SeedSequence([run seed, stable_hash(vehicle id), SYNC_STREAM_KEY])` and drawn in update order in
blocks of SYNC_DRAW_BLOCK, so the values do not depend on the order of the queries.

Published defaults per model (config.SYNC_MODEL_DEFAULTS; a fleet file or profile overrides any):

* gnss: std 1 us, update 1 s. The figure covers a system clock disciplined by a GNSS receiver's
  1PPS output through kernel PPS (RFC 2783): the GPSD Time Service HOWTO (gpsd project,
  www/gpsd-time-service-howto.adoc, table "Summary of typical accuracy") gives +-1 us for kernel
  PPS, +-5 us for PPS timestamped in user space, and +-50 ns for the GPS top-of-second itself. The
  receiver's time pulse is that much better than the system clock, but the software stamps with
  the system clock, so 1 us. Update: one pulse per second (1PPS). Correlation 10 s: no published
  time constant found; an assumption that the disciplined clock's residual follows a servo that
  averages over some ten pulses (pulse jitter alone is white; the slower "wobble" from
  temperature and satellite geometry that the same HOWTO describes lasts longer).
* ptp: std 1 us, update 0.125 s. IEEE 1588 PTP with hardware timestamping synchronises clocks on
  Ethernet to better than 1 us (Cisco APIC System Management Configuration Guide 5.2(x),
  "Precision Time Protocol"); IEEE 802.1AS (gPTP) sets a 1 us target over up to seven hops (the
  standard's own text was not retrieved here, so 1 us is taken as the std, not as a peak bound).
  Update: Sync messages every 2^-3 s = 125 ms, the gPTP default logSyncInterval = -3 (linuxptp
  configs/gPTP.cfg and configs/automotive-master.cfg; Zephyr CONFIG_NET_GPTP_INIT_LOG_SYNC_ITV,
  default -3). Correlation 1 s: no published figure found; an assumption of a servo that averages
  some eight Syncs.
* ntp: std 10 ms, update 64 s. The case is a vehicle synchronising over its (cellular) internet
  link to public servers, not a LAN: RFC 5905 puts NTP over the public internet at a few tens of
  milliseconds (quoted by the GPSD Time Service HOWTO, whose table gives ~+-30 ms for network NTP
  and up to +-100 ms with asymmetric routes), against better than 1 ms on a LAN under ideal
  conditions (the usual summary, e.g. Wikipedia "Network Time Protocol"). The +-30 ms is read
  here as a 3-sigma bound: std 10 ms. Update: the default minimum poll interval 2^6 = 64 s
  (ntpd/ntpsec `minpoll` default 6; Red Hat Enterprise Linux 6 Deployment Guide, "Configuring the
  Poll Interval"). Correlation 1024 s: no published figure found; NTP's error is dominated by path
  asymmetry, which lasts as long as the route, so an assumption of the order of the default
  maximum poll interval 2^10 = 1024 s (same sources).
* none: the vehicle states 0; its whole clock error reaches its peers.
* custom: error_std_ms required; defaults correlation 0 s (independent updates), update 1 s.
"""

from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np

from netem.hashing import stable_hash
from vehicle_agent.config import ClockConfig
from vehicle_agent.scenario.model import NS_PER_S

SYNC_STREAM_KEY = 0x636C6F636B  # "clock": keys the sync-error stream apart from the run's other streams
SYNC_DRAW_BLOCK = 256  # normals drawn at a time, so the draws never depend on the query pattern
_NS_PER_MS = 1_000_000


class LocalClock:
    """One vehicle's local clock and its synchronisation error (module docstring).

    Thread-safe: the only state is the lazily extended sequence of sync errors, under a lock.
    """

    def __init__(self, config: ClockConfig, epoch_gps_ns: int, seed: int = 0, vehicle_id: str = "") -> None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"clock seed must be a non-negative integer, got {seed!r}")
        self.config = config
        self.epoch_gps_ns = int(epoch_gps_ns)  # drift accumulates from here (the scenario start)
        self.seed = int(seed)
        self.vehicle_id = vehicle_id
        self._offset_ns = config.offset_s * NS_PER_S
        self._rate = config.drift_ppm * 1e-6
        sync = config.sync
        self._states_offset = config.states_offset
        self._interval_ns = max(1, int(round(sync.effective_update_interval_s * NS_PER_S)))
        self._std_ns = sync.effective_error_std_ms * _NS_PER_MS
        self._bias_ns = sync.bias_ms * _NS_PER_MS
        correlation_s = sync.effective_correlation_s
        self._rho = math.exp(-sync.effective_update_interval_s / correlation_s) if correlation_s > 0 else 0.0
        self._first_update_local_ns = self.local_ns(self.epoch_gps_ns)
        self._rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, stable_hash(vehicle_id), SYNC_STREAM_KEY])))
        self._errors_ns: list[float] = []  # e_n of the updates so far, in ns
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return f"LocalClock(config={self.config!r}, epoch_gps_ns={self.epoch_gps_ns}, seed={self.seed}, vehicle_id={self.vehicle_id!r})"

    # --- the true clock ---------------------------------------------------------------------------

    def local_ns(self, gps_ns: int) -> int:
        """The local clock reading when GPS time is `gps_ns`."""
        elapsed_ns = gps_ns - self.epoch_gps_ns
        return gps_ns + int(round(self._offset_ns + self._rate * elapsed_ns))

    def gps_ns_at_local(self, local_ns: int) -> int:
        """The GPS time at which the clock reads `local_ns` (the inverse of local_ns, within 1 ns)."""
        guess = self.epoch_gps_ns + int(round((local_ns - self.epoch_gps_ns - self._offset_ns) / (1.0 + self._rate)))
        return min((guess - 1, guess, guess + 1), key=lambda gps_ns: (abs(self.local_ns(gps_ns) - local_ns), gps_ns))

    # --- the vehicle's estimate -------------------------------------------------------------------

    def stated_offset_ns(self, local_ns: int) -> int:
        """The vehicle's estimate of (local - GPS) at its local reading `local_ns`: the true offset
        at its last sync update plus that update's error; 0 for sync model none / offset_known false."""
        if not self._states_offset:
            return 0
        n = max(0, (local_ns - self._first_update_local_ns) // self._interval_ns)
        update_local_ns = self._first_update_local_ns + n * self._interval_ns
        true_offset_ns = update_local_ns - self.gps_ns_at_local(update_local_ns)
        return true_offset_ns + int(round(self._error_ns(n)))

    @property
    def stated_std_ns(self) -> int | None:
        """The accuracy the vehicle states for its offset estimate: its sync model's error std (ns);
        None when it states no offset (sync model none, offset_known false). It does not know its
        bias, nor the drift that accrues between updates: those are the errors it cannot state."""
        if not self._states_offset:
            return None
        return int(round(self._std_ns))

    def gps_estimate_ns(self, local_ns: int) -> int:
        """The vehicle's own estimate of GPS time at its local reading `local_ns`."""
        return local_ns - self.stated_offset_ns(local_ns)

    def sync_error_ns(self, gps_ns: int) -> int:
        """The estimate minus the true offset at GPS time `gps_ns` (diagnostics and metrics)."""
        local_ns = self.local_ns(gps_ns)
        return self.stated_offset_ns(local_ns) - (local_ns - gps_ns)

    def _error_ns(self, n: int) -> float:
        """e_n in ns: the bias plus the AR(1) term of update n, extending the sequence as needed."""
        errors = self._errors_ns
        if n >= len(errors):
            with self._lock:
                while n >= len(errors):
                    self._extend()
        return self._bias_ns + errors[n]

    def _extend(self) -> None:
        """Append the AR(1) terms of the next SYNC_DRAW_BLOCK updates (caller holds the lock)."""
        normals = self._rng.standard_normal(SYNC_DRAW_BLOCK).tolist()
        std, rho = self._std_ns, self._rho
        innovation = math.sqrt(1.0 - rho * rho) * std
        errors = self._errors_ns
        previous = errors[-1] if errors else None
        block = []
        for w in normals:
            previous = std * w if previous is None else rho * previous + innovation * w
            block.append(previous)
        errors.extend(block)  # one extend, so that a reader without the lock sees whole blocks only


SLACK_FRACTION = 0.05  # of a RateGate period: 5 ms at 10 Hz


@dataclasses.dataclass
class RateGate:
    """Says when a periodic task (frames, predictions, broadcasts) is due on the local clock.

    A task is due at the first clock reading at or past its next slot, less a slack of
    SLACK_FRACTION of the period (at least 0.5 ms, for rounding of non-integer periods): recorded
    sensor timestamps jitter around their nominal grid (real 10 Hz logs by about +-1 ms), and a
    frame stamped just before its slot must not be skipped. Slots are on the grid
    `first_ns + k * period`, so a run whose ticks are finer than the rate never drifts.
    """

    rate_hz: float
    next_due_ns: int | None = None

    @property
    def period_ns(self) -> int:
        return int(round(NS_PER_S / self.rate_hz))

    @property
    def slack_ns(self) -> int:
        return max(500_000, int(SLACK_FRACTION * self.period_ns))

    def due(self, local_ns: int) -> bool:
        if self.next_due_ns is None:
            self.next_due_ns = local_ns
        slack_ns = self.slack_ns
        if local_ns + slack_ns < self.next_due_ns:
            return False
        while self.next_due_ns <= local_ns + slack_ns:
            self.next_due_ns += self.period_ns
        return True


@dataclasses.dataclass
class SendSpacing:
    """Keeps a vehicle's sends at least `spacing_ns` apart on the monotonic clock (a router with the
    sender cap drops a session's packets that come faster, transport/session.py): `wait_ns` says
    how long a send due at `now_ns` must wait, `sent` notes when one left."""

    spacing_ns: int
    last_sent_ns: int | None = None

    def __post_init__(self) -> None:
        if self.spacing_ns < 0:
            raise ValueError(f"send spacing must not be negative, got {self.spacing_ns} ns")

    def wait_ns(self, now_ns: int) -> int:
        if self.last_sent_ns is None:
            return 0
        return max(0, self.last_sent_ns + self.spacing_ns - now_ns)

    def sent(self, now_ns: int) -> None:
        self.last_sent_ns = now_ns
