"""Per-vehicle configuration: one frozen dataclass, written by the launcher as one JSON file per agent."""

from __future__ import annotations

import dataclasses
import enum
import json
from pathlib import Path
from typing import Any


class RunMode(str, enum.Enum):
    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class DetectorKind(str, enum.Enum):
    GT = "gt"
    GT_OCC = "gt_occ"


class PredictorKind(str, enum.Enum):
    KALMAN = "kf"


@dataclasses.dataclass(frozen=True)
class ClockConfig:
    """The vehicle's local clock: local = gps + offset_s + drift_ppm * 1e-6 * (gps - epoch).

    offset_known: the vehicle knows its clock error (e.g. from its GPS receiver) and states it
    in its packets so receivers can align in GPS time; otherwise it states 0.
    """

    offset_s: float = 0.0
    drift_ppm: float = 0.0
    offset_known: bool = True


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Ground-truth-ID tracker with a constant-acceleration Kalman filter per track."""

    lifetime_frames: int = 5  # a track survives this many consecutive frames without detection
    measurement_std_m: float = 0.05
    accel_noise_std_mps2: float = 1.0  # white-jerk process noise strength
    initial_velocity_std_mps: float = 5.0
    initial_accel_std_mps2: float = 2.0
    size_ema_alpha: float = 0.3
    cov_trace_history: int = 50  # frames of covariance traces kept for the running median

    def __post_init__(self) -> None:
        if self.lifetime_frames < 0:
            raise ValueError(f"tracker.lifetime_frames must be >= 0, got {self.lifetime_frames}")
        for name in ("measurement_std_m", "accel_noise_std_mps2", "initial_velocity_std_mps", "initial_accel_std_mps2"):
            if getattr(self, name) <= 0:
                raise ValueError(f"tracker.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 < self.size_ema_alpha <= 1.0:
            raise ValueError(f"tracker.size_ema_alpha must be in (0, 1], got {self.size_ema_alpha}")
        if self.cov_trace_history < 1:
            raise ValueError(f"tracker.cov_trace_history must be >= 1, got {self.cov_trace_history}")


FUSION_METHODS = ("gp", "gp-exact", "ivw", "none")


@dataclasses.dataclass(frozen=True)
class AssociationGate:
    euclidean_m: float = 3.0
    mahalanobis_sq: float | None = 13.8  # chi-square(2) at 0.999; None disables the gate
    variance_floor_m2: float = 0.1  # per axis, absorbs alignment jitter on near-certain states

    def __post_init__(self) -> None:
        if self.euclidean_m <= 0:
            raise ValueError(f"association euclidean_m must be positive, got {self.euclidean_m}")
        if self.mahalanobis_sq is not None and self.mahalanobis_sq <= 0:
            raise ValueError(f"association mahalanobis_sq must be positive or None, got {self.mahalanobis_sq}")
        if self.variance_floor_m2 < 0:
            raise ValueError(f"association variance_floor_m2 must be >= 0, got {self.variance_floor_m2}")


@dataclasses.dataclass(frozen=True)
class MapConfig:
    match_threshold_m: float = 2.0  # Algorithm 1: promote the nearest S node within this distance
    relevance_radius_m: float = 50.0  # Algorithm 2: create S nodes for shares this close to the ego
    s_expiry_cycles: int = 3  # Algorithm 1: remove S nodes unmatched for more cycles than this
    gate: AssociationGate = AssociationGate()

    def __post_init__(self) -> None:
        if self.match_threshold_m <= 0 or self.relevance_radius_m <= 0:
            raise ValueError("match_threshold_m and relevance_radius_m must be positive")
        if self.s_expiry_cycles < 0:
            raise ValueError(f"s_expiry_cycles must be >= 0, got {self.s_expiry_cycles}")


@dataclasses.dataclass(frozen=True)
class FusionConfig:
    """Aggregating mode: whether to fuse, with which fuser, and the KF-gate thresholds.

    Off by default until the fast GP path meets its runtime budget (see README); enable it per
    fleet with `fusion = { enabled = true }`.
    """

    enabled: bool = False
    method: str = "gp"  # one of FUSION_METHODS
    min_streak: int = 1  # lambda_min_streak: open the gate after this many predict-only frames
    cov_ratio: float = 1.5  # lambda_cov_ratio: or when trace(P) / running median reaches this
    map: MapConfig = MapConfig()

    def __post_init__(self) -> None:
        if self.method not in FUSION_METHODS:
            raise ValueError(f"fusion.method must be one of {', '.join(FUSION_METHODS)}, got {self.method!r}")
        if self.min_streak < 1 or self.cov_ratio <= 0:
            raise ValueError("fusion.min_streak must be >= 1 and fusion.cov_ratio positive")


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Everything one `vehicle-agent` process needs; the launcher resolves it from the fleet file."""

    run_id: str
    vehicle_id: str
    object_id: int  # the IV's object id in the scenario
    scenario_path: str  # unified scenario archive (.npz) written by the launcher
    router_endpoint: str  # e.g. "tcp/127.0.0.1:7447"
    peers: tuple[str, ...]  # vehicle ids of the other IVs of the run
    mode: RunMode = RunMode.LOCKSTEP
    seed: int = 0
    frame_rate_hz: float = 10.0
    prediction_rate_hz: float = 10.0
    prediction_horizon_s: float = 2.0
    prediction_step_s: float = 0.1
    broadcast_rate_hz: float = 10.0
    perception_range_m: float = 50.0
    eval_range_m: float | None = None  # ground truth scored for this vehicle; None: perception range
    detector: DetectorKind = DetectorKind.GT_OCC
    occlusion_threshold: float = 0.75
    n_rays: int = 16
    predictor: PredictorKind = PredictorKind.KALMAN
    position_quantum_m: float = 0.01
    channel_profile: str = "none"  # netem profile applied to packets this vehicle receives
    clock: ClockConfig = ClockConfig()
    tracker: TrackerConfig = TrackerConfig()
    fusion: FusionConfig = FusionConfig()
    # Lockstep: how long to wait for peers' packets announced by the tick before failing.
    peer_wait_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if not self.vehicle_id or "/" in self.vehicle_id or "*" in self.vehicle_id:
            raise ValueError(f"vehicle_id must be a non-empty name without '/' or '*', got {self.vehicle_id!r}")
        for name in ("frame_rate_hz", "prediction_rate_hz", "broadcast_rate_hz", "prediction_horizon_s", "prediction_step_s", "perception_range_m", "position_quantum_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.prediction_step_s > self.prediction_horizon_s:
            raise ValueError(f"prediction_step_s ({self.prediction_step_s}) exceeds prediction_horizon_s ({self.prediction_horizon_s})")
        if not 0.0 <= self.occlusion_threshold <= 1.0:
            raise ValueError(f"occlusion_threshold must be in [0, 1], got {self.occlusion_threshold}")
        if self.n_rays < 1:
            raise ValueError(f"n_rays must be >= 1, got {self.n_rays}")
        if self.vehicle_id in self.peers:
            raise ValueError(f"vehicle {self.vehicle_id!r} lists itself among its peers")

    @property
    def evaluation_range_m(self) -> float:
        return self.perception_range_m if self.eval_range_m is None else self.eval_range_m

    @property
    def horizon_steps(self) -> int:
        return int(round(self.prediction_horizon_s / self.prediction_step_s))

    def to_json(self) -> dict[str, Any]:
        return _jsonable(dataclasses.asdict(self))

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=2) + "\n")

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> AgentConfig:
        return from_mapping(cls, data, "agent config")

    @classmethod
    def load(cls, path: Path) -> AgentConfig:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"agent config {path} does not exist") from None
        except json.JSONDecodeError as error:
            raise ValueError(f"agent config {path} is not valid JSON: {error}") from error
        return cls.from_json(data)


def _jsonable(value: Any) -> Any:
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, dict):
        return {key: _jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(item) for item in value]
    return value


def from_mapping(cls: Any, data: dict[str, Any], where: str) -> Any:
    """Build dataclass `cls` from a JSON mapping, converting nested dataclasses, enums and tuples.

    Unknown keys are an error (a typo in a fleet file must not be silently ignored).
    """
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a mapping, got {type(data).__name__}")
    fields = {field.name: field for field in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; known keys: {sorted(fields)}")
    kwargs: dict[str, Any] = {}
    hints = _resolved_types(cls)
    for name, value in data.items():
        kind = hints[name]
        try:
            if dataclasses.is_dataclass(kind):
                kwargs[name] = from_mapping(kind, value, f"{where}.{name}")
            elif isinstance(kind, type) and issubclass(kind, enum.Enum):
                kwargs[name] = kind(value)
            elif name == "peers":
                kwargs[name] = tuple(str(peer) for peer in value)
            else:
                kwargs[name] = value
        except ValueError as error:
            raise ValueError(f"{where}.{name}: {error}") from error
    try:
        return cls(**kwargs)
    except TypeError as error:
        raise ValueError(f"{where}: {error}") from error


def _resolved_types(cls: Any) -> dict[str, Any]:
    import typing

    return typing.get_type_hints(cls)
