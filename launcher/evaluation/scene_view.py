"""What one IV's bird's-eye picture shows at one of its prediction ticks, as data (`ViewFrame`).

The picture (launcher/evaluation/scene_render.py) draws nothing that is not here, so tests check
the content of a view on these arrays. A frame is built from the run directory's own files: the
scenario (ground truth, road map), the vehicle's config and its collected records (its individual
and fused forecasts). What the vehicle detected is not stored by a run: it is computed again with
the vehicle's own detector and config at the record's sensor-frame time, as the agent did.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from launcher.evaluation.evaluate import anchor_time_ns, load_vehicle_outputs
from vehicle_agent.config import AgentConfig, DetectorKind
from vehicle_agent.perception.detections import Detections, SceneReplay, SensorFrame
from vehicle_agent.scenario.model import NS_PER_S, RoadLayout, Scenario
from vehicle_agent.scenario.urban.layout import road_layout
from vehicle_agent.scenario.urban.scene import DEFAULT_LAYOUT, SCENARIO_NAME
from vehicle_agent.stack import make_detector
from vehicle_agent.transport.messages import ForecastRecord
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

# Box kinds of a frame; `ego` and `iv` are the vehicle itself and the other IVs (never targets).
BOX_KINDS = ("ground_truth", "detected", "occluded", "ego", "iv")
# Forecast kinds: the vehicle's own (individual) forecasts, its fused Category L nodes, and the
# fused nodes it knows only from its peers' shares (Category S).
FORECAST_KINDS = ("forecast", "fused", "shared_only")
CATEGORY_S = 1  # ForecastRecord.category of a node known only from shares (0: seen locally, L)


@dataclasses.dataclass(frozen=True, eq=False)
class Boxes:
    """B rotated boxes: object ids, centres and (B, 4, 2) corner polygons (counter-clockwise)."""

    object_id: NDArrayInt
    xy_m: NDArrayFloat
    corners_m: NDArrayFloat

    def __len__(self) -> int:
        return int(self.object_id.shape[0])


@dataclasses.dataclass(frozen=True, eq=False)
class Forecasts:
    """K forecasts: target ids, current positions, (K, H, 2) mean paths and per-axis variances
    (None when the record carries none)."""

    target_id: NDArrayInt
    state_xy_m: NDArrayFloat
    mean_xy_m: NDArrayFloat
    var_xy_m2: NDArrayFloat | None

    def __len__(self) -> int:
        return int(self.target_id.shape[0])


@dataclasses.dataclass(frozen=True, eq=False)
class ViewFrame:
    """Everything one picture of `vehicle_id`'s world shows at GPS time `gps_ns`."""

    vehicle_id: str
    gps_ns: int
    time_s: float  # since the scenario's first frame
    range_m: float  # the vehicle's perception range (drawn around the ego)
    ego_xy_m: NDArrayFloat
    boxes: dict[str, Boxes]  # BOX_KINDS
    forecasts: dict[str, Forecasts]  # FORECAST_KINDS


def box_corners(xy_m: NDArrayFloat, size_m: NDArrayFloat, yaw_rad: NDArrayFloat) -> NDArrayFloat:
    """(B, 4, 2) corners of boxes with (B, 2) centres, (B, >=2) length/width and (B,) headings."""
    half = 0.5 * np.asarray(size_m, dtype=np.float64)[:, :2]
    unit = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    local = unit[None, :, :] * half[:, None, :]  # (B, 4, 2) in the box frame
    c, s = np.cos(yaw_rad)[:, None], np.sin(yaw_rad)[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y], axis=-1) + np.asarray(xy_m, dtype=np.float64)[:, None, :]


def scenario_road(scenario: Scenario) -> RoadLayout | None:
    """The scenario's road map; for a built-in urban scene saved before road maps were stored,
    the built-in layout's (it does not depend on the seed); None for scenarios without one."""
    if scenario.road is not None:
        return scenario.road
    if scenario.name == SCENARIO_NAME or scenario.name.startswith(f"{SCENARIO_NAME}["):
        return road_layout(DEFAULT_LAYOUT)
    return None


class VehicleView:
    """One IV's frames in a run directory: one per fused record (a prediction tick), paired with
    the individual record of the same tick. Frames are built on demand (`frame(i)`): only the
    detector's ray casting of the frames drawn is paid for."""

    def __init__(self, run_dir: Path, vehicle_id: str | None = None, scenario: Scenario | None = None) -> None:
        run_dir = Path(run_dir)
        vehicles = run_vehicles(run_dir)
        if vehicle_id is None:
            vehicle_id = vehicles[0]
        elif vehicle_id not in vehicles:
            raise ValueError(f"{run_dir} has no vehicle {vehicle_id!r}; its vehicles: {', '.join(vehicles)}")
        self.vehicle_id = vehicle_id
        self.config = AgentConfig.load(run_dir / "configs" / f"{vehicle_id}.json")
        self.scenario = scenario if scenario is not None else Scenario.load(run_dir / "scenario.npz")
        self.road = scenario_road(self.scenario)
        outputs = load_vehicle_outputs(run_dir / "collected" / f"{vehicle_id}.rec")
        fused = outputs.forecasts.get("fusion", [])
        individual = {(r.incarnation, r.tick): r for r in outputs.forecasts.get("individual", [])}
        # Without fused records (a vehicle that never fused) the individual ones set the frames.
        self.records: list[tuple[ForecastRecord | None, ForecastRecord | None]] = (
            [(individual.get((r.incarnation, r.tick)), r) for r in fused] if fused else [(r, None) for r in individual.values()]
        )
        if not self.records:
            raise ValueError(f"{vehicle_id} has no forecast records in {run_dir / 'collected'}: nothing to draw")
        perception = self.config.perception
        self.replay = SceneReplay(self.scenario, self.config.object_id, perception.range_m, perception.n_rays)
        self._detect = make_detector(perception, self.config.replay_path, self.config.seed, vehicle_id, self.scenario, self.replay)
        self._frame_period_ns = NS_PER_S / perception.frame_rate_hz

    def __len__(self) -> int:
        return len(self.records)

    def shared_only_counts(self) -> NDArrayInt:
        """(F,) number of Category S nodes per frame (no detector run needed)."""
        counts = [0 if r is None or r.category is None else int(np.sum(r.category == CATEGORY_S)) for _, r in self.records]
        return np.array(counts, dtype=np.int64)

    def frame(self, index: int) -> ViewFrame:
        individual, fused = self.records[index]
        anchor = individual if individual is not None else fused
        assert anchor is not None  # each pair holds at least one record (__init__)
        scenario = self.scenario
        gps_ns = anchor_time_ns(scenario, anchor)
        state = scenario.state_at(gps_ns)
        ego = self.replay.ego_index
        xy, yaw = np.asarray(state.xy_m), np.asarray(state.yaw_rad)
        valid = np.asarray(state.valid)
        boxes = {
            "ground_truth": _boxes(scenario, xy, yaw, np.flatnonzero(valid & ~scenario.is_iv)),
            "ego": _boxes(scenario, xy, yaw, np.array([ego])),
            "iv": _boxes(scenario, xy, yaw, np.flatnonzero(valid & scenario.is_iv & (np.arange(scenario.n_objects) != ego))),
        }
        # The agent's frame counter is not recorded: the noisy detector (seeded by it) is
        # approximated by the frame's number on the vehicle's frame grid.
        count = int(round((gps_ns - int(scenario.timestamps_ns[0])) / self._frame_period_ns))
        detected = self._detect(SensorFrame(count=count, gps_ns=gps_ns, state=state))
        boxes["detected"] = Boxes(detected.object_id, detected.xy_m, box_corners(detected.xy_m, detected.size_m, detected.yaw_rad))
        occluded = self._occluded(self.replay.view_at(state).in_range, detected)
        boxes["occluded"] = Boxes(occluded.object_id, occluded.xy_m, box_corners(occluded.xy_m, occluded.size_m, occluded.yaw_rad))
        empty = _forecasts(None, np.zeros(0, dtype=np.bool_))
        forecasts = {"forecast": empty, "fused": empty, "shared_only": empty}
        if individual is not None:
            forecasts["forecast"] = _forecasts(individual, np.ones(individual.target_id.shape[0], dtype=np.bool_))
        if fused is not None:
            shared = np.zeros(fused.target_id.shape[0], dtype=np.bool_) if fused.category is None else fused.category == CATEGORY_S
            forecasts["fused"] = _forecasts(fused, ~shared)
            forecasts["shared_only"] = _forecasts(fused, shared)
        return ViewFrame(
            vehicle_id=self.vehicle_id,
            gps_ns=gps_ns,
            time_s=(gps_ns - int(scenario.timestamps_ns[0])) / NS_PER_S,
            range_m=self.config.perception.range_m,
            ego_xy_m=np.array(xy[ego], dtype=np.float64),
            boxes=boxes,
            forecasts=forecasts,
        )

    def _occluded(self, in_range: Detections, detected: Detections) -> Detections:
        """The in-range targets the vehicle's detector missed for occlusion: for the ray-casting
        detectors those scoring above the threshold, for the dataset's views those it did not see."""
        kind = self.config.perception.detector
        if kind is DetectorKind.GT:
            keep = np.zeros(len(in_range), dtype=np.bool_)
        elif kind is DetectorKind.DATASET:
            keep = ~np.isin(in_range.object_id, detected.object_id)
        else:
            keep = in_range.occlusion > self.config.perception.occlusion_threshold
        return Detections(*(getattr(in_range, f.name)[keep] for f in dataclasses.fields(Detections)))


def run_vehicles(run_dir: Path) -> list[str]:
    """The run's vehicles in its own order (metrics.json's, else the config files' names)."""
    metrics_path = run_dir / "metrics.json"
    if metrics_path.is_file():
        vehicles = list(json.loads(metrics_path.read_text()).get("vehicles", {}))
        if vehicles:
            return vehicles
    configs = sorted(path.stem for path in (run_dir / "configs").glob("*.json") if path.stem != "collector")
    if not configs:
        raise ValueError(f"{run_dir} is not a run directory: it has no configs/<vehicle>.json")
    return configs


def _boxes(scenario: Scenario, xy: NDArrayFloat, yaw: NDArrayFloat, rows: NDArrayInt) -> Boxes:
    return Boxes(scenario.object_ids[rows], xy[rows], box_corners(xy[rows], scenario.size_m[rows], yaw[rows]))


def _forecasts(record: ForecastRecord | None, keep: NDArrayBool) -> Forecasts:
    if record is None:
        return Forecasts(np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros((0, 0, 2)), None)
    var = None if record.var_xy_m2 is None else np.asarray(record.var_xy_m2, dtype=np.float64)[keep]
    return Forecasts(
        np.asarray(record.target_id, dtype=np.int64)[keep],
        np.asarray(record.state_xy_m, dtype=np.float64)[keep],
        np.asarray(record.mean_xy_m, dtype=np.float64)[keep],
        var,
    )
