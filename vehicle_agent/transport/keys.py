"""Zenoh key expressions of a run; every key lives under `v2v/<run_id>/`."""

from __future__ import annotations

import dataclasses

COLLECTOR_NAME = "collector"


@dataclasses.dataclass(frozen=True)
class RunKeys:
    run_id: str

    def __post_init__(self) -> None:
        if not self.run_id or any(ch in self.run_id for ch in "/*$?#"):
            raise ValueError(f"run_id must be a non-empty name without '/', '*', '$', '?' or '#', got {self.run_id!r}")

    @property
    def root(self) -> str:
        return f"v2v/{self.run_id}"

    def pred(self, vehicle_id: str) -> str:
        """Broadcast forecast packets of one vehicle."""
        return f"{self.root}/pred/{vehicle_id}"

    @property
    def pred_all(self) -> str:
        return f"{self.root}/pred/*"

    @property
    def clock(self) -> str:
        """Launcher -> agents and collector: realtime start, stop."""
        return f"{self.root}/clock"

    def tick(self, vehicle_id: str) -> str:
        """Launcher -> one agent: its lockstep steps (Tick, Collaborate)."""
        return f"{self.root}/tick/{vehicle_id}"

    def ack(self, vehicle_id: str) -> str:
        """Agent -> launcher: tick acknowledgements and lifecycle events."""
        return f"{self.root}/ack/{vehicle_id}"

    @property
    def ack_all(self) -> str:
        return f"{self.root}/ack/*"

    def out(self, vehicle_id: str) -> str:
        """Agent -> collector: forecasts and final statistics."""
        return f"{self.root}/out/{vehicle_id}"

    @property
    def out_all(self) -> str:
        return f"{self.root}/out/*"

    def receipt(self, vehicle_id: str) -> str:
        """Collector -> agent: which of this vehicle's records are on disk (messages.Receipt)."""
        return f"{self.root}/receipt/{vehicle_id}"

    def cert(self, vehicle_id: str) -> str:
        """Queryable of one agent: its certificate (vehicle_agent/codec/certificates.py), for peers that meet its digest."""
        return f"{self.root}/cert/{vehicle_id}"

    def alive(self, name: str) -> str:
        """Liveliness token: the process is up and its subscribers are declared."""
        return f"{self.root}/alive/{name}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/*"

    def ready(self, name: str) -> str:
        """Liveliness token: the process has seen all the peers it talks to (start barrier)."""
        return f"{self.root}/ready/{name}"

    @property
    def ready_all(self) -> str:
        return f"{self.root}/ready/*"

    @staticmethod
    def last_segment(key: object) -> str:
        """The last segment of a key expression (a str, or a zenoh.KeyExpr: anything whose str() is the key)."""
        return str(key).rsplit("/", 1)[-1]
