"""Recording of fusion cycles: every fuser call of a collaboration layer, inputs and outputs, as one
.npz file per cycle, for offline analysis and for the test fixtures
(tests/fixtures/fusion/, `python -m tests.fixtures.fusion.build`).

Turned on for every vehicle of a run by the environment variable RECORD_ENV (a directory):
`COLLAB_RECORD_FUSION=/tmp/cycles launch-scenario run`. Files are <vehicle>_<cycle>.npz with the
arrays of `CycleRecord`; `read_cycle` loads one back. A failure to write is reported once on
stderr and stops the recording; it never stops the vehicle.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from vehicle_agent.collaboration.fusion import FusedCycle, LocalNodes, PooledSamples, SharedNodes
from vehicle_agent.typing import NDArrayFloat, NDArrayInt

RECORD_ENV = "COLLAB_RECORD_FUSION"


@dataclasses.dataclass(frozen=True, eq=False)
class CycleRecord:
    """One fuser call: its inputs (keys as int64 uids) and its outputs."""

    fuser: str
    cycle: int
    query_s: NDArrayFloat
    local: LocalNodes
    shared: SharedNodes
    fused: FusedCycle


def _pool_arrays(prefix: str, pool: PooledSamples) -> dict[str, np.ndarray]:
    return {
        f"{prefix}_times_s": pool.times_s,
        f"{prefix}_mean_xy_m": pool.mean_xy_m,
        f"{prefix}_var_xy_m2": pool.var_xy_m2,
        f"{prefix}_mask": pool.mask,
    }


def cycle_arrays(record: CycleRecord) -> dict[str, np.ndarray]:
    local, shared = record.local, record.shared
    state = local.ego_state_xy_m if local.ego_state_xy_m is not None else np.full((len(local.keys), 2), np.nan)
    return {
        "fuser": np.array(record.fuser),
        "cycle": np.array(record.cycle),
        "query_s": record.query_s,
        "local_keys": np.asarray(local.keys, dtype=np.int64),
        "local_ego_state_xy_m": state,
        "local_ego_mean_xy_m": local.ego_mean_xy_m,
        "local_ego_var_xy_m2": local.ego_var_xy_m2,
        **_pool_arrays("local", local.pooled),
        "shared_keys": np.asarray(shared.keys, dtype=np.int64),
        **_pool_arrays("shared", shared.pooled),
        **{f"fused_{name}": value for name, value in record.fused._asdict().items()},
    }


def _pool(data: dict[str, np.ndarray], prefix: str) -> PooledSamples:
    return PooledSamples(
        data[f"{prefix}_times_s"], data[f"{prefix}_mean_xy_m"], data[f"{prefix}_var_xy_m2"], data[f"{prefix}_mask"].astype(bool)
    )


def cycle_from_arrays(data: dict[str, np.ndarray]) -> CycleRecord:
    state = np.asarray(data["local_ego_state_xy_m"], dtype=np.float64)
    keys_l: list[int] = np.asarray(data["local_keys"]).tolist()
    local = LocalNodes(
        keys_l, None if np.isnan(state).any() else state, data["local_ego_mean_xy_m"], data["local_ego_var_xy_m2"], _pool(data, "local")
    )
    shared = SharedNodes(np.asarray(data["shared_keys"]).tolist(), _pool(data, "shared"))
    fused = FusedCycle(*(np.asarray(data[f"fused_{name}"]) for name in FusedCycle._fields))
    return CycleRecord(str(data["fuser"]), int(data["cycle"]), np.asarray(data["query_s"]), local, shared, fused)


def read_cycle(path: Path) -> CycleRecord:
    with np.load(path) as data:
        return cycle_from_arrays(dict(data))


class CycleRecorder:
    """Writes the cycles of one layer (name: its vehicle) under a directory."""

    def __init__(self, directory: Path, name: str) -> None:
        self.directory = Path(directory)
        self.name = name or f"pid{os.getpid()}"
        self.cycles = 0
        self.failed = False

    @classmethod
    def from_environment(cls, name: str) -> CycleRecorder | None:
        directory = os.environ.get(RECORD_ENV)
        return cls(Path(directory), name) if directory else None

    def record(
        self,
        fuser: str,
        query_s: NDArrayFloat,
        local: LocalNodes,
        shared: SharedNodes,
        fused: FusedCycle,
        keys: tuple[NDArrayInt, NDArrayInt],
    ) -> None:
        self.cycles += 1
        if self.failed:
            return
        record = CycleRecord(
            fuser,
            self.cycles,
            query_s,
            LocalNodes(keys[0].tolist(), local.ego_state_xy_m, local.ego_mean_xy_m, local.ego_var_xy_m2, local.pooled),
            SharedNodes(keys[1].tolist(), shared.pooled),
            fused,
        )
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            arrays: dict[str, Any] = cycle_arrays(record)
            np.savez(self.directory / f"{self.name}_{self.cycles:06d}.npz", **arrays)
        except OSError as error:
            self.failed = True
            print(f"{RECORD_ENV}: cannot write fusion cycles under {self.directory}: {error}; recording stopped", file=sys.stderr)
