"""Certificates over Zenoh: every agent answers queries for its own certificate on
`v2v/<run>/cert/<vehicle>`; a receiver asks a peer's key on worker threads of its own when the
peer appears, and again when a packet names a digest it does not know. Neither side blocks a
Zenoh callback thread: queries are answered, and asked, on worker threads.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable

import zenoh

from vehicle_agent.process import log
from vehicle_agent.transport.keys import RunKeys

FETCH_TIMEOUT_S = 5.0  # generous: a starved peer answers late; its held packets wait that long at most
FETCH_WORKERS = 4  # fetches under way at once
_STOP = ""  # no vehicle id is empty: the worker's end-of-work marker


class CertificateServer:
    """The queryable that answers with this vehicle's encoded certificate. Replies go out from a
    thread of its own: a reply can block while the session's queue is full (the agent's records
    to the collector are large), and a Zenoh callback thread that blocks stops the session
    reading, which can stall the router and, through it, the peers."""

    def __init__(self, session: zenoh.Session, keys: RunKeys, vehicle_id: str, encoded: bytes) -> None:
        self._encoded = encoded
        self.served = 0
        self.errors = 0
        self._queries: queue.SimpleQueue[zenoh.Query | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._work, name="certificate-server", daemon=True)
        self._thread.start()
        self._queryable = session.declare_queryable(keys.cert(vehicle_id), self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        self._queries.put(query)  # the query stays open until the worker replies and drops it

    def _work(self) -> None:
        while (query := self._queries.get()) is not None:
            try:
                query.reply(query.key_expr, self._encoded)
                self.served += 1
            except Exception as error:  # noqa: BLE001 -- a failed reply is the asker's timeout, not a dead server
                self.errors += 1
                log("certificate_reply_error", error=repr(error))
            finally:
                del query  # finalizes the query: the asker learns there is no more

    def close(self, timeout_s: float = FETCH_TIMEOUT_S) -> None:
        self._queryable.undeclare()
        self._queries.put(None)
        self._thread.join(timeout_s)


class CertificateFetcher:
    """Fetches senders' certificates on `workers` threads of its own, one fetch each at a time (a
    fleet's peers appear together: their round trips overlap instead of queueing behind each other,
    and one that times out holds up only its worker): `request` only enqueues.

    on_result(sender, encoded or None) is called on a worker thread with the first reply's
    bytes, or None when no reply came within `timeout_s`.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: RunKeys,
        on_result: Callable[[str, bytes | None], None],
        timeout_s: float = FETCH_TIMEOUT_S,
        workers: int = FETCH_WORKERS,
    ) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self._session = session
        self._keys = keys
        self._on_result = on_result
        self._timeout_s = timeout_s
        self._requests: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.errors = 0
        self._threads = [threading.Thread(target=self._work, name=f"certificate-fetcher-{k}", daemon=True) for k in range(workers)]
        for thread in self._threads:
            thread.start()

    def request(self, sender: str) -> None:
        self._requests.put(sender)

    def _work(self) -> None:
        while (sender := self._requests.get()) != _STOP:
            encoded: bytes | None = None
            try:
                for reply in self._session.get(self._keys.cert(sender), timeout=self._timeout_s):
                    if reply.ok is not None:
                        encoded = reply.ok.payload.to_bytes()
                        break
            except Exception as error:  # noqa: BLE001 -- a failed query is a failed fetch, not a dead worker
                self.errors += 1
                log("certificate_fetch_error", sender=sender, error=repr(error))
            try:
                self._on_result(sender, encoded)
            except Exception as error:  # noqa: BLE001 -- the worker serves every later request too
                self.errors += 1
                log("certificate_result_error", sender=sender, error=repr(error))

    def close(self, timeout_s: float = FETCH_TIMEOUT_S + 1.0) -> None:
        """Stop after the fetches under way (before the session closes)."""
        for _ in self._threads:
            self._requests.put(_STOP)
        deadline = time.monotonic() + timeout_s
        for thread in self._threads:
            thread.join(max(deadline - time.monotonic(), 0.0))
