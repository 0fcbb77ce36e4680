"""An agent's records until the collector confirms them: nothing is lost when the collector dies.

Every forecast record gets the vehicle's next running number (`ForecastRecord.index`) and stays
here, encoded, until a `Receipt` says the collector stored it (receipts are cumulative: records
0 .. stored - 1). The agent resends everything still unconfirmed when the collector's liveliness
token comes back (a restarted collector), when the oldest unconfirmed record has waited longer
than the resend timeout (a receipt or record lost on the way), and before its final record. The
collector stores each index once and in order, so a resend never duplicates a record.

The timeout starts at `resend_after_s` and doubles with each resend it causes (up to
`max_resend_after_s`), back to the start at the next receipt that confirms anything: a collector
that is only slow (a saturated machine) is not sent the fleet's whole backlog again every few
seconds, which would slow it further (congestion collapse).

Receipts arrive on Zenoh's threads; the agent's thread adds and resends: one lock guards it.
"""

from __future__ import annotations

import collections
import threading
import time


class RecordOutbox:
    """The encoded records not yet confirmed, by index, in order."""

    def __init__(self, resend_after_s: float = 2.0, max_resend_after_s: float | None = None) -> None:
        """max_resend_after_s: the longest the timeout grows to (default 16 x resend_after_s)."""
        max_resend_after_s = 16.0 * resend_after_s if max_resend_after_s is None else max_resend_after_s
        if not 0 < resend_after_s <= max_resend_after_s:
            raise ValueError(f"need 0 < resend_after_s <= max_resend_after_s, got {resend_after_s}, {max_resend_after_s}")
        self.resend_after_s = resend_after_s
        self.max_resend_after_s = max_resend_after_s
        self._timeout_s = resend_after_s  # now: doubled by each timed-out resend, reset by progress
        self._lock = threading.Lock()
        self._unconfirmed: collections.OrderedDict[int, tuple[float, bytes]] = collections.OrderedDict()  # index -> (sent at, payload)
        self._next_index = 0
        self._stored = 0  # the collector's latest cumulative receipt
        self._done_confirmed = threading.Event()
        self._resend_requested = False
        self.resent = 0  # records sent more than once (for the final statistics)

    @property
    def next_index(self) -> int:
        with self._lock:
            return self._next_index

    @property
    def stored(self) -> int:
        """The collector's latest cumulative receipt: records 0 .. stored - 1 are on its disk."""
        with self._lock:
            return self._stored

    @property
    def unconfirmed(self) -> int:
        with self._lock:
            return len(self._unconfirmed)

    def add(self, index: int, payload: bytes) -> None:
        """Keep the encoded record `index` (the next one: records are numbered in the order they are made)."""
        with self._lock:
            if index != self._next_index:
                raise ValueError(f"record {index} added where record {self._next_index} is next")
            self._unconfirmed[index] = (time.monotonic(), payload)
            self._next_index += 1

    def confirm(self, stored: int, done: bool) -> None:
        """A receipt: records below `stored` are on disk (and the final record, if `done`)."""
        with self._lock:
            if stored > self._stored:
                self._timeout_s = self.resend_after_s  # the collector is storing again
            self._stored = max(self._stored, stored)
            while self._unconfirmed and next(iter(self._unconfirmed)) < self._stored:
                self._unconfirmed.popitem(last=False)
        if done:
            self._done_confirmed.set()

    def request_resend(self) -> None:
        """The collector (re)appeared: resend everything unconfirmed at the next chance."""
        with self._lock:
            self._resend_requested = True

    def due_for_resend(self, force: bool = False) -> list[bytes]:
        """The unconfirmed payloads in order when a resend is due (requested, forced, or the oldest
        waited too long), else []; their send times restart."""
        now = time.monotonic()
        with self._lock:
            if not self._unconfirmed:
                self._resend_requested = False
                return []
            oldest_sent = next(iter(self._unconfirmed.values()))[0]
            timed_out = now - oldest_sent > self._timeout_s
            if not (force or self._resend_requested or timed_out):
                return []
            if timed_out and not (force or self._resend_requested):
                self._timeout_s = min(2.0 * self._timeout_s, self.max_resend_after_s)
            self._resend_requested = False
            payloads = [payload for _, payload in self._unconfirmed.values()]
            for index, (_, payload) in list(self._unconfirmed.items()):
                self._unconfirmed[index] = (now, payload)
            self.resent += len(payloads)
            return payloads

    def wait_done(self, timeout_s: float) -> bool:
        """Whether the collector confirmed the final record within `timeout_s`."""
        return self._done_confirmed.wait(timeout_s)
