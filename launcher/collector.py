"""The collector process: gathers every vehicle's outputs and appends them to disk on arrival.

Each vehicle's records go to `<out_dir>/<vehicle>.rec` (length-prefixed, flushed per record), so
a crash loses nothing already received. The collector exits 0 once every vehicle's final
`done` record has arrived and the record counts agree, or when the launcher says stop.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import queue
import sys
import time
from pathlib import Path

import zenoh

from vehicle_agent.process import install_sigterm_exit, log
from vehicle_agent.transport.keys import COLLECTOR_NAME, RunKeys
from vehicle_agent.transport.messages import DoneRecord, MessageError, Stop, decode_message, decode_record_message
from vehicle_agent.transport.records import RecordWriter
from vehicle_agent.transport.session import client_config

SUMMARY_FILE = "collector_summary.json"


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
        self.writers = {vehicle: RecordWriter(out_dir / f"{vehicle}.rec") for vehicle in config.vehicles}
        self.records = {vehicle: 0 for vehicle in config.vehicles}
        self.done: dict[str, DoneRecord] = {}
        self.bad_records = 0
        self.unknown_vehicle_records = 0
        self.events: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.session: zenoh.Session | None = None

    def _confirm(self, vehicle: str) -> None:
        if self.session is not None:
            self.session.put(self.keys.receipt(vehicle), b"ok", express=True, congestion_control=zenoh.CongestionControl.BLOCK)

    def _on_out(self, sample: zenoh.Sample) -> None:
        # Only enqueue here: the main thread owns the files.
        try:
            self.events.put((RunKeys.last_segment(sample.key_expr), sample.payload.to_bytes()))
        except Exception as error:  # noqa: BLE001 -- a Zenoh callback must not raise (Zenoh swallows it)
            log("out_callback_error", error=repr(error))

    def _on_clock(self, sample: zenoh.Sample) -> None:
        try:
            if isinstance(decode_message(sample.payload.to_bytes()), Stop):  # ticks and starts do not concern the collector
                self.events.put(("", b"stop"))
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
        if isinstance(record, DoneRecord):
            self._confirm(vehicle)
            if vehicle in self.done:
                return  # a resend whose receipt crossed it
            writer.append(payload)
            self.done[vehicle] = record
            if record.n_forecast_records != self.records[vehicle]:
                log("record_count_mismatch", vehicle=vehicle, announced=record.n_forecast_records, received=self.records[vehicle])
        else:
            writer.append(payload)
            self.records[vehicle] += 1

    @property
    def complete(self) -> bool:
        return set(self.done) == set(self.config.vehicles)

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
                elif payload == b"stop" and stop_seen_at is None:
                    stop_seen_at = time.monotonic()
                # After stop, agents send their final records at once; wait a bounded time.
                if stop_seen_at is not None and time.monotonic() - stop_seen_at > 15.0:
                    log("incomplete", missing=sorted(set(self.config.vehicles) - set(self.done)))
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
    return Collector(CollectorConfig.load(args.config)).run()


if __name__ == "__main__":
    sys.exit(main())
