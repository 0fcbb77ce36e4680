"""The collector process: gathers every vehicle's outputs and appends them to disk on arrival.

Each vehicle's records go to `<out_dir>/<vehicle>.rec` (length-prefixed, flushed per record), so
a crash loses nothing already received. It stores each vehicle's numbered forecast records once
and in order (an index already stored is a resend; one beyond the next is left for the resend
that fills the gap) and confirms them with cumulative receipts (`Receipt`), which let the agent
forget them (vehicle_agent/transport/outbox.py). A restarted collector reads back what its files
hold and goes on from there; the agents resend what it missed. The final record is confirmed
once every forecast record it announces is stored. The collector exits 0 once every vehicle's
final record has arrived, those of the vehicles the launcher's stop names as departed (dead: no
final record comes) excepted; after a stop it waits a bounded time for the rest.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import queue
import sys
import time
from pathlib import Path

import zenoh

from vehicle_agent.process import exit_when_orphaned, install_sigterm_exit, log
from vehicle_agent.transport.keys import COLLECTOR_NAME, RunKeys
from vehicle_agent.transport.messages import (
    DoneRecord,
    MessageError,
    Receipt,
    Stop,
    decode_control,
    decode_message,
    decode_record_message,
    encode_message,
)
from vehicle_agent.transport.records import RecordWriter, read_records
from vehicle_agent.transport.session import client_config

SUMMARY_FILE = "collector_summary.json"
RECEIPT_INTERVAL_S = 0.5  # receipts are cumulative: one per vehicle this often is enough
ORPHANED_COLLECTOR_DELAY_S = 15.0  # launcher gone: agents get this long (their DONE_TIMEOUT_S and more) to send their final records


@dataclasses.dataclass(frozen=True)
class CollectorConfig:
    run_id: str
    router_endpoint: str
    vehicles: tuple[str, ...]
    out_dir: str

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(dataclasses.asdict(self), indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> CollectorConfig:
        data = json.loads(Path(path).read_text())
        return cls(
            run_id=data["run_id"], router_endpoint=data["router_endpoint"], vehicles=tuple(data["vehicles"]), out_dir=data["out_dir"]
        )


class Collector:
    def __init__(self, config: CollectorConfig) -> None:
        self.config = config
        self.keys = RunKeys(config.run_id)
        out_dir = Path(config.out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        # per (vehicle, incarnation): records stored of that process's life (the next index expected)
        self.stored: collections.Counter[tuple[str, int]] = collections.Counter()
        self.incarnation = {vehicle: 0 for vehicle in config.vehicles}  # the latest life heard of
        self.done: dict[str, DoneRecord] = {}
        self.recovered = self._read_back(out_dir)  # a restarted collector: what its files already hold
        self.writers = {vehicle: RecordWriter(out_dir / f"{vehicle}.rec") for vehicle in config.vehicles}
        self.duplicates = 0  # resent records already stored
        self.out_of_order = 0  # records beyond the next index, left for the resend
        self._unconfirmed_since: dict[str, float] = {}  # vehicles with records stored but not yet confirmed
        self.departed: set[str] = set()  # named by the launcher's stop: no final record will come
        self.bad_records = 0
        self.unknown_vehicle_records = 0
        self.events: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.session: zenoh.Session | None = None

    def _read_back(self, out_dir: Path) -> int:
        """Count the records already on disk (a restart); returns how many there were."""
        total = 0
        for vehicle in self.config.vehicles:
            path = out_dir / f"{vehicle}.rec"
            if not path.is_file():
                continue
            for payload in read_records(path):
                record = decode_record_message(payload)
                if isinstance(record, DoneRecord):
                    self.done[vehicle] = record
                else:
                    self.stored[vehicle, record.incarnation] += 1
                self.incarnation[vehicle] = max(self.incarnation[vehicle], record.incarnation)
                total += 1
        return total

    def _confirm(self, vehicle: str) -> None:
        self._unconfirmed_since.pop(vehicle, None)
        if self.session is not None:
            life = self.incarnation[vehicle]
            receipt = Receipt(vehicle, self.stored[vehicle, life], vehicle in self.done, incarnation=life)
            self.session.put(self.keys.receipt(vehicle), encode_message(receipt), congestion_control=zenoh.CongestionControl.BLOCK)

    def confirm_due(self, now: float) -> None:
        """Cumulative receipts, at most one per vehicle every RECEIPT_INTERVAL_S."""
        for vehicle, since in list(self._unconfirmed_since.items()):
            if now - since >= RECEIPT_INTERVAL_S:
                self._confirm(vehicle)

    def _on_out(self, sample: zenoh.Sample) -> None:
        # Only enqueue here: the main thread owns the files.
        try:
            self.events.put((RunKeys.last_segment(sample.key_expr), sample.payload.to_bytes()))
        except Exception as error:  # noqa: BLE001 -- a Zenoh callback must not raise (Zenoh swallows it)
            log("out_callback_error", error=repr(error))

    def _on_clock(self, sample: zenoh.Sample) -> None:
        try:
            message = decode_control(sample.payload.to_bytes())
            if isinstance(message, Stop):  # ticks and starts do not concern the collector
                self.events.put(("", encode_message(message)))
        except Exception as error:  # noqa: BLE001 -- a Zenoh callback must not raise
            log("clock_callback_error", error=repr(error))

    def handle(self, vehicle: str, payload: bytes) -> None:
        writer = self.writers.get(vehicle)
        if writer is None:
            self.unknown_vehicle_records += 1
            return
        try:
            record = decode_record_message(payload)
        except MessageError as error:
            self.bad_records += 1
            log("bad_record", vehicle=vehicle, error=str(error))
            return
        # each life (process) of a vehicle numbers its records afresh; receipts go to the latest
        life = record.incarnation
        self.incarnation[vehicle] = max(self.incarnation[vehicle], life)
        stored = self.stored[vehicle, life]
        if isinstance(record, DoneRecord):
            if vehicle not in self.done and record.n_forecast_records <= stored:
                writer.append(payload)
                self.done[vehicle] = record
                if record.n_forecast_records != stored:
                    log("record_count_mismatch", vehicle=vehicle, announced=record.n_forecast_records, received=stored)
            # not stored while records it announces are missing: the receipt says which, the agent resends
            self._confirm(vehicle)
            return
        if record.index >= 0 and record.index != stored:
            if record.index < stored:
                self.duplicates += 1
                self._unconfirmed_since.setdefault(vehicle, 0.0)  # confirm at once: the agent is resending
            else:
                self.out_of_order += 1
            return
        writer.append(payload)
        self.stored[vehicle, life] += 1
        self._unconfirmed_since.setdefault(vehicle, time.monotonic())

    @property
    def records(self) -> dict[str, int]:
        """Forecast records stored per vehicle, every life of it."""
        totals = dict.fromkeys(self.config.vehicles, 0)
        for (vehicle, _), count in self.stored.items():
            totals[vehicle] += count
        return totals

    @property
    def complete(self) -> bool:
        return set(self.done) >= set(self.config.vehicles) - self.departed

    def run(self) -> int:
        session = self.session = zenoh.open(client_config(self.config.router_endpoint))
        stop_seen_at: float | None = None
        try:
            subscribers = [
                session.declare_subscriber(self.keys.out_all, self._on_out),
                session.declare_subscriber(self.keys.clock, self._on_clock),
            ]
            token = session.liveliness().declare_token(self.keys.alive(COLLECTOR_NAME))
            ready = session.liveliness().declare_token(self.keys.ready(COLLECTOR_NAME))
            log("alive", pid=os.getpid(), vehicles=list(self.config.vehicles))
            while not self.complete:
                try:
                    vehicle, payload = self.events.get(timeout=0.5)
                except queue.Empty:
                    vehicle, payload = "", b""
                if vehicle:
                    self.handle(vehicle, payload)
                elif payload:
                    self.departed |= set(decode_message(payload, Stop).departed)
                    stop_seen_at = stop_seen_at if stop_seen_at is not None else time.monotonic()
                self.confirm_due(time.monotonic())
                # After stop, agents send their final records at once; wait a bounded time.
                if stop_seen_at is not None and time.monotonic() - stop_seen_at > 15.0:
                    log("incomplete", missing=sorted(set(self.config.vehicles) - self.departed - set(self.done)))
                    break
            for subscriber in subscribers:
                subscriber.undeclare()
            ready.undeclare()
            token.undeclare()
        finally:
            session.close()
            self._write_summary()
            for writer in self.writers.values():
                writer.close()
        return 0 if self.complete else 1

    def _write_summary(self) -> None:
        summary = {
            "complete": self.complete,
            "records": self.records,
            "done": sorted(self.done),
            "departed": sorted(self.departed),
            "recovered_at_start": self.recovered,
            "duplicates": self.duplicates,
            "out_of_order": self.out_of_order,
            "bad_records": self.bad_records,
            "unknown_vehicle_records": self.unknown_vehicle_records,
        }
        (Path(self.config.out_dir) / SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
        log("summary", **summary)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Collect a run's vehicle outputs (started by launch-scenario).")
    parser.add_argument("--config", required=True, type=Path)
    args = parser.parse_args(argv)
    install_sigterm_exit()
    # orphaned (the launcher killed): the agents exit too and send their final records first
    exit_when_orphaned(delay_s=ORPHANED_COLLECTOR_DELAY_S)
    return Collector(CollectorConfig.load(args.config)).run()


if __name__ == "__main__":
    sys.exit(main())
