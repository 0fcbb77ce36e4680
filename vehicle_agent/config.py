"""Per-vehicle configuration: one frozen dataclass, written by the launcher as one JSON file per agent."""

from __future__ import annotations

import dataclasses
import enum
import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any


class RunMode(str, enum.Enum):
    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class DetectorKind(str, enum.Enum):
    GT = "gt"  # every box in range (paper: no occlusion)
    GT_OCC = "gt_occ"  # boxes whose occlusion score is at most occlusion_threshold (paper 4.1.1)
    REPLAY = "replay"  # detections read from a file (vehicle_agent/perception/replay_detections.py)
    NOISY = "noisy"  # gt_occ degraded by distance- and occlusion-dependent noise and misses
    DATASET = "dataset"  # what a cooperative dataset says the vehicle saw (vehicle_agent/perception/dataset_views.py)

    @property
    def provides_ids(self) -> bool:
        """Whether detections carry ground-truth object ids (the ground-truth detectors and the dataset's views do)."""
        return self in (DetectorKind.GT, DetectorKind.GT_OCC, DetectorKind.DATASET)

    @property
    def captures_at_frame_times(self) -> bool:
        """Whether the detector perceives at the recorded frame times only (its data exists only there)."""
        return self in (DetectorKind.REPLAY, DetectorKind.DATASET)


class TrackerKind(str, enum.Enum):
    GT_ID = "gt_id"  # association by ground-truth id (paper 4.1.1)
    MOT = "mot"  # detection-based multi-object tracker (paper 4.1.2)


class PredictorKind(str, enum.Enum):
    KALMAN = "kf"  # the track's CA Kalman filter rolled forward (vehicle_agent/prediction/kalman_predictor.py)
    LSTM = "lstm"  # learned, from a checkpoint (vehicle_agent/prediction/learned.py)
    TRANSFORMER = "transformer"

    @property
    def learned(self) -> bool:
        """Whether the predictor runs a trained network (and so reads a checkpoint)."""
        return self is not PredictorKind.KALMAN


def read_structured_file(path: Path | str, what: str, loads: Callable[[str], Any], decode_error: type[Exception], format_name: str) -> Any:
    """The value `loads` parses from the text in `path`; FileNotFoundError / ValueError naming `what`,
    the file and (for a parse error, `decode_error`) the format."""
    path = Path(path)
    try:
        return loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} {path} does not exist") from None
    except decode_error as error:
        raise ValueError(f"{what} {path} is not valid {format_name}: {error}") from None


def read_json_file(path: Path | str, what: str) -> Any:
    """The JSON value in `path` (`read_structured_file`)."""
    return read_structured_file(path, what, json.loads, json.JSONDecodeError, "JSON")


class SyncModel(str, enum.Enum):
    """How a vehicle learns its clock offset from GPS time (figures and sources: vehicle_agent/clock.py)."""

    GNSS = "gnss"  # system clock disciplined by the GNSS receiver's PPS
    PTP = "ptp"  # IEEE 1588 / 802.1AS (gPTP) from a grandmaster
    NTP = "ntp"  # NTP over the vehicle's network connection
    NONE = "none"  # no synchronisation: the vehicle states an offset of 0
    CUSTOM = "custom"  # error_std_ms given by the user


# Published defaults per model, (error_std_ms, correlation_s, update_interval_s); the figures and
# their sources are in the docstring of vehicle_agent/clock.py. `none` never draws an error.
SYNC_MODEL_DEFAULTS: dict[SyncModel, tuple[float | None, float, float]] = {
    SyncModel.GNSS: (0.001, 10.0, 1.0),
    SyncModel.PTP: (0.001, 1.0, 0.125),
    SyncModel.NTP: (10.0, 1024.0, 64.0),
    SyncModel.NONE: (0.0, 0.0, 1.0),
    SyncModel.CUSTOM: (None, 0.0, 1.0),  # error_std_ms required
}


@dataclasses.dataclass(frozen=True)
class ClockSyncConfig:
    """The vehicle's estimate of its own clock offset (fleet table `clock.sync`).

    At sync updates n = 0, 1, ... every `update_interval_s` of local time the estimate becomes the
    true offset plus e_n = bias_ms + an AR(1) (discretised Gauss-Markov) sequence of stationary
    std `error_std_ms` and correlation time `correlation_s` (0: independent updates, inf: one
    error for the whole run); between updates it holds, so the drift accrues as error.
    None takes the model's default (SYNC_MODEL_DEFAULTS); model "custom" needs error_std_ms.
    """

    model: SyncModel = SyncModel.GNSS
    error_std_ms: float | None = None
    bias_ms: float = 0.0
    correlation_s: float | None = None
    update_interval_s: float | None = None

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "model", SyncModel(self.model))
        except ValueError:
            choices = ", ".join(repr(model.value) for model in SyncModel)
            raise ValueError(f"clock.sync.model must be one of {choices}, got {self.model!r}") from None
        if self.error_std_ms is not None and not (self._finite(self.error_std_ms) and self.error_std_ms >= 0):
            raise ValueError(f"clock.sync.error_std_ms must be a non-negative number of milliseconds or unset, got {self.error_std_ms!r}")
        if not self._finite(self.bias_ms):
            raise ValueError(f"clock.sync.bias_ms must be a finite number of milliseconds, got {self.bias_ms!r}")
        if self.correlation_s is not None and not (self._number(self.correlation_s) and self.correlation_s >= 0):
            raise ValueError(
                f"clock.sync.correlation_s must be a number of seconds >= 0 (inf: a constant error) or unset, got {self.correlation_s!r}"
            )
        if self.update_interval_s is not None and not (self._finite(self.update_interval_s) and self.update_interval_s > 0):
            raise ValueError(f"clock.sync.update_interval_s must be a positive number of seconds or unset, got {self.update_interval_s!r}")
        if self.model is SyncModel.CUSTOM and self.error_std_ms is None:
            raise ValueError("clock.sync.error_std_ms is required when clock.sync.model is 'custom'")

    @staticmethod
    def _number(value: Any) -> bool:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and abs(value) <= float("inf")  # not NaN

    @classmethod
    def _finite(cls, value: Any) -> bool:
        return cls._number(value) and abs(value) < float("inf")

    @property
    def effective_error_std_ms(self) -> float:
        """error_std_ms, or the model's default."""
        std = self.error_std_ms if self.error_std_ms is not None else SYNC_MODEL_DEFAULTS[self.model][0]
        return float(std or 0.0)

    @property
    def effective_correlation_s(self) -> float:
        """correlation_s, or the model's default."""
        return float(self.correlation_s if self.correlation_s is not None else SYNC_MODEL_DEFAULTS[self.model][1])

    @property
    def effective_update_interval_s(self) -> float:
        """update_interval_s, or the model's default."""
        return float(self.update_interval_s if self.update_interval_s is not None else SYNC_MODEL_DEFAULTS[self.model][2])


@dataclasses.dataclass(frozen=True)
class ClockConfig:
    """The vehicle's local clock (fleet table `clock`).

    The true clock error: local = gps + offset_s + drift_ppm * 1e-6 * (gps - epoch). What the vehicle
    knows of it, and states in its packets so receivers can align in GPS time, comes from its
    synchronisation method `sync` (vehicle_agent/clock.py). offset_known = false (kept for older
    fleet files): the vehicle states 0, as with sync.model = "none".
    """

    offset_s: float = 0.0
    drift_ppm: float = 0.0
    offset_known: bool = True
    sync: ClockSyncConfig = ClockSyncConfig()

    def __post_init__(self) -> None:
        if not ClockSyncConfig._finite(self.offset_s):
            raise ValueError(f"clock.offset_s must be a finite number of seconds, got {self.offset_s!r}")
        if not (ClockSyncConfig._finite(self.drift_ppm) and self.drift_ppm > -1e6):
            raise ValueError(f"clock.drift_ppm must be a finite number above -1e6 (the clock must run forward), got {self.drift_ppm!r}")
        if not isinstance(self.offset_known, bool):
            raise ValueError(f"clock.offset_known must be true or false, got {self.offset_known!r}")
        if not isinstance(self.sync, ClockSyncConfig):
            raise ValueError(f"clock.sync must be a ClockSyncConfig (a table in a fleet file), got {type(self.sync).__name__}")

    @property
    def states_offset(self) -> bool:
        """Whether the vehicle states an offset estimate at all (not for sync model none or offset_known false)."""
        return self.offset_known and self.sync.model is not SyncModel.NONE


@dataclasses.dataclass(frozen=True)
class ReplayDetectorConfig:
    """`perception.detector = "replay"`: per-frame detections from a file (format in replay_detections.py)."""

    path: str | None = None  # .csv or .npz; "{vehicle_id}" and "{object_id}" are filled in per vehicle
    min_score: float = 0.5  # drop detections less confident than this (paper 4.1.2: 0.5)

    def __post_init__(self) -> None:
        if self.path is not None and not str(self.path).strip():
            raise ValueError("perception.replay.path must be a file path or unset, got an empty string")
        if not 0.0 <= self.min_score <= 1.0:
            raise ValueError(f"perception.replay.min_score must be in [0, 1], got {self.min_score}")


@dataclasses.dataclass(frozen=True)
class NoisyDetectorConfig:
    """`perception.detector = "noisy"`: the gt_occ boxes seen through a simple detector model.

    For a box at distance d (m) from the sensor with occlusion score o:
        position noise per axis  sigma_m = sigma_base_m + sigma_per_m * d
        miss probability         p_miss  = clip(p_miss_base + p_miss_occlusion * o
                                                + p_miss_range * d / range_m, 0, 1)
    Boxes above the occlusion threshold are never detected (as with gt_occ); clutter adds a
    Poisson number of false boxes per frame, uniform over the perception disc.
    """

    sigma_base_m: float = 0.05
    sigma_per_m: float = 0.003  # 0.2 m per axis at 50 m
    yaw_std_rad: float = 0.02
    p_miss_base: float = 0.02
    p_miss_occlusion: float = 0.5  # a half-hidden box is missed ~27% of the time
    p_miss_range: float = 0.1
    false_positives_per_frame: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "sigma_base_m",
            "sigma_per_m",
            "yaw_std_rad",
            "p_miss_base",
            "p_miss_occlusion",
            "p_miss_range",
            "false_positives_per_frame",
        ):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not value >= 0.0:
                raise ValueError(f"perception.noisy.{name} must be a non-negative number, got {value!r}")


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """What one vehicle perceives (fleet table `perception`): the detector, the settings of the
    detectors that have any (only the chosen one's are used), the range and the occlusion rays."""

    detector: DetectorKind = DetectorKind.GT_OCC
    frame_rate_hz: float = 10.0  # frames perceived per second (of the vehicle's own clock)
    range_m: float = 50.0  # targets farther from the sensor are not perceived
    occlusion_threshold: float = 0.75  # gt_occ and noisy: boxes scoring above this are not detected
    n_rays: int = 16  # rays cast per target by the occlusion test (paper Algorithm 3)
    replay: ReplayDetectorConfig = ReplayDetectorConfig()
    noisy: NoisyDetectorConfig = NoisyDetectorConfig()

    def __post_init__(self) -> None:
        object.__setattr__(self, "detector", DetectorKind(self.detector))
        for name in ("frame_rate_hz", "range_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"perception.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 <= self.occlusion_threshold <= 1.0:
            raise ValueError(f"perception.occlusion_threshold must be in [0, 1], got {self.occlusion_threshold}")
        if self.n_rays < 1:
            raise ValueError(f"perception.n_rays must be >= 1, got {self.n_rays}")
        if self.detector is DetectorKind.REPLAY and self.replay.path is None:
            raise ValueError("perception.detector 'replay' needs perception.replay.path (the detection file)")


# Measurement noise the filter assumes when `measurement_std_m` is not given: the ground-truth
# detectors give exact boxes, the detection-based tracker usually runs on noisy detections.
DEFAULT_MEASUREMENT_STD_M = {"gt_id": 0.05, "mot": 0.2}


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Constant-acceleration Kalman filter per track, with ground-truth-ID or detection-based
    association (`kind`). The fields after `cov_trace_history` apply to `kind = "mot"` only."""

    kind: TrackerKind = TrackerKind.GT_ID
    lifetime_frames: int = 5  # a (confirmed) track survives this many consecutive frames without detection
    measurement_std_m: float | None = None  # None: DEFAULT_MEASUREMENT_STD_M of the kind
    accel_noise_std_mps2: float = 1.0  # white-jerk process noise strength
    initial_velocity_std_mps: float = 5.0
    initial_accel_std_mps2: float = 2.0
    size_ema_alpha: float = 0.3
    cov_trace_history: int = 50  # frames of covariance traces kept for the running median
    # Detection-based tracker (paper 4.1.2).
    min_hits: int = 3  # a tentative track is confirmed (and output) at this many detections
    tentative_lifetime_frames: int = 0  # a tentative track survives this many misses (0: dies at its first)
    gate_vehicle_tentative_m: float = 3.0  # Euclidean gates by class group and track state
    gate_vehicle_confirmed_m: float = 4.0
    gate_vru_tentative_m: float = 1.5  # vulnerable road users: cyclists, pedestrians
    gate_vru_confirmed_m: float = 2.0
    nis_gate: float = 13.8  # NIS (squared Mahalanobis) threshold: chi-square(2) at 0.999
    bootstrap_velocity: bool = True  # initial velocity from the nearest same-class detection of the previous frame
    bootstrap_max_speed_mps: float = 30.0  # ... if it implies at most this speed

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", TrackerKind(self.kind))
        if self.measurement_std_m is None:
            object.__setattr__(self, "measurement_std_m", DEFAULT_MEASUREMENT_STD_M[self.kind.value])
        if self.lifetime_frames < 0:
            raise ValueError(f"tracker.lifetime_frames must be >= 0, got {self.lifetime_frames}")
        for name in ("measurement_std_m", "accel_noise_std_mps2", "initial_velocity_std_mps", "initial_accel_std_mps2"):
            if getattr(self, name) <= 0:
                raise ValueError(f"tracker.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 < self.size_ema_alpha <= 1.0:
            raise ValueError(f"tracker.size_ema_alpha must be in (0, 1], got {self.size_ema_alpha}")
        if self.cov_trace_history < 1:
            raise ValueError(f"tracker.cov_trace_history must be >= 1, got {self.cov_trace_history}")
        if self.min_hits < 1:
            raise ValueError(f"tracker.min_hits must be >= 1, got {self.min_hits}")
        if self.tentative_lifetime_frames < 0:
            raise ValueError(f"tracker.tentative_lifetime_frames must be >= 0, got {self.tentative_lifetime_frames}")
        for name in (
            "gate_vehicle_tentative_m",
            "gate_vehicle_confirmed_m",
            "gate_vru_tentative_m",
            "gate_vru_confirmed_m",
            "nis_gate",
            "bootstrap_max_speed_mps",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"tracker.{name} must be positive, got {getattr(self, name)}")
        if not isinstance(self.bootstrap_velocity, bool):
            raise ValueError(f"tracker.bootstrap_velocity must be true or false, got {self.bootstrap_velocity!r}")

    @property
    def measurement_std(self) -> float:
        """The resolved measurement noise (never None after construction)."""
        if self.measurement_std_m is None:
            raise ValueError("tracker.measurement_std_m is unresolved (the config was built without its __post_init__)")
        return float(self.measurement_std_m)


class FusionMethod(enum.StrEnum):
    """The fusers of collaboration.fusion.make_fuser (the CLI's --fusion offers them, and off)."""

    GP = "gp"  # GP fusion, hyperparameters searched for new nodes and every 5th cycle
    GP_EXACT = "gp-exact"  # GP fusion, searched at every cycle (the paper's)
    IVW = "ivw"  # inverse-variance weighting (baseline)
    NONE = "none"  # the local forecast where there is one (baseline)


FUSION_METHODS = tuple(method.value for method in FusionMethod)
MAX_PACKET_BYTES = 1500  # the V2V packet budget (5G NR-V2X message size, paper section 5), signature included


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

    On by default with the fast `gp` fuser; a fleet turns it off per vehicle with
    `fusion = { enabled = false }` (that vehicle then only shares and scores its own forecasts).
    """

    enabled: bool = True
    method: FusionMethod = FusionMethod.GP
    min_streak: int = 1  # lambda_min_streak: open the gate after this many predict-only frames
    cov_ratio: float = 1.5  # lambda_cov_ratio: or when trace(P) / running median reaches this
    map: MapConfig = MapConfig()
    # the clock error assumed for a sender that states no offset (no synchronisation): its shares'
    # variances grow by what that error moves them (collaboration/alignment.py)
    unsynchronised_clock_std_ms: float = 100.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.unsynchronised_clock_std_ms < float("inf"):
            raise ValueError(f"fusion.unsynchronised_clock_std_ms must be a finite number >= 0, got {self.unsynchronised_clock_std_ms}")
        if self.method not in FUSION_METHODS:
            raise ValueError(f"fusion.method must be one of {', '.join(FUSION_METHODS)}, got {self.method!r}")
        object.__setattr__(self, "method", FusionMethod(self.method))  # a plain string from code reads as its member
        if self.min_streak < 1 or self.cov_ratio <= 0:
            raise ValueError("fusion.min_streak must be >= 1 and fusion.cov_ratio positive")


@dataclasses.dataclass(frozen=True)
class LinkConfig:
    """The V2V link as one vehicle sees it (fleet table `link`): how often and how finely it
    broadcasts, the packet budget, the channel model of what it receives, signing keys and
    freshness limits.

    Keys are Ed25519, hex-encoded: `signing_key_hex` is the 32-byte private seed of this vehicle
    (from the fleet file, or derived by the launcher from the run seed and the vehicle id when
    the fleet file names none). The launcher, the run's authority, sets `certificate_hex` (this
    vehicle's certificate of that key, vehicle_agent/codec/certificates.py) and
    `authority_public_key_hex`; peers' certificates are fetched at run time and checked against
    it. `revoked_vehicles` (every certificate of those vehicles) and `revoked_certificates`
    (digests, 16 hex digits) are refused (the fleet file's [revocation], or --revoke).
    """

    broadcast_rate_hz: float = 10.0
    position_quantum_m: float = 0.08  # forecast offsets on the wire: max reconstruction error = quantum / 2 = 0.04 m
    max_packet_bytes: int = MAX_PACKET_BYTES  # every broadcast, signature included
    channel_profile: str = "none"  # netem profile applied to packets this vehicle receives (netem.channel.make_channel)
    signing_key_hex: str | None = None
    certificate_hex: str | None = None
    authority_public_key_hex: str | None = None
    revoked_vehicles: list[str] = dataclasses.field(default_factory=list)
    revoked_certificates: list[str] = dataclasses.field(default_factory=list)
    max_packet_age_s: float = 1.0  # older than this (GPS time) when usable: rejected as stale
    future_tolerance_s: float = 0.2  # dated further ahead than this: rejected as future

    def __post_init__(self) -> None:
        for name in ("broadcast_rate_hz", "position_quantum_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"link.{name} must be positive, got {getattr(self, name)}")
        if not isinstance(self.channel_profile, str) or not self.channel_profile.strip():
            raise ValueError(f"link.channel_profile must be a profile name or file, got {self.channel_profile!r}")
        if self.max_packet_bytes < 256:
            raise ValueError(f"link.max_packet_bytes must be at least 256 (header and signature), got {self.max_packet_bytes}")
        if self.max_packet_age_s <= 0 or self.future_tolerance_s < 0:
            raise ValueError("link.max_packet_age_s must be positive and link.future_tolerance_s >= 0")
        if self.signing_key_hex is not None:
            _check_key_hex(self.signing_key_hex, "link.signing_key_hex")
        if self.authority_public_key_hex is not None:
            _check_key_hex(self.authority_public_key_hex, "link.authority_public_key_hex")
        if self.certificate_hex is not None:
            _check_certificate_hex(self.certificate_hex)
        _check_revocation(self.revoked_vehicles, self.revoked_certificates)


def _check_certificate_hex(value: object) -> None:
    """Hex digits only here; the runtime parses and checks the certificate itself
    (vehicle_agent/codec/certificates.py, a layer above this one)."""
    try:
        ok = isinstance(value, str) and len(bytes.fromhex(value)) > 0
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"link.certificate_hex is not a certificate: expected hex digits, got {value!r}")


DIGEST_HEX_DIGITS = 16  # a certificate digest: the first 8 bytes of its SHA-256 (vehicle_agent/codec/certificates.py)


def _check_revocation(vehicles: object, digests: object) -> None:
    """Revocation lists: vehicle ids, and certificate digests of 16 hex digits."""
    if not isinstance(vehicles, list) or not all(isinstance(v, str) and v for v in vehicles):
        raise ValueError(f"link.revoked_vehicles must be a list of vehicle ids, got {vehicles!r}")
    if not isinstance(digests, list):
        raise ValueError(f"link.revoked_certificates must be a list of certificate digests (16 hex digits), got {digests!r}")
    for digest in digests:
        text = str(digest).strip().lower()
        if len(text) != DIGEST_HEX_DIGITS or any(ch not in "0123456789abcdef" for ch in text):
            raise ValueError(f"link.revoked_certificates: a certificate digest is {DIGEST_HEX_DIGITS} hex digits, got {digest!r}")


def _check_key_hex(value: object, name: str) -> None:
    """An Ed25519 key (private seed or public key) is 32 bytes: 64 hex digits."""
    try:
        ok = isinstance(value, str) and len(bytes.fromhex(value)) == 32
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"{name} must be 64 hex digits (a 32-byte Ed25519 key)")


@dataclasses.dataclass(frozen=True)
class PredictionConfig:
    """How one vehicle forecasts (fleet table `prediction`): the predictor, what it reads, how often
    and how far ahead."""

    kind: PredictorKind = PredictorKind.KALMAN
    # Learned predictors: the checkpoint file (.pt, relative paths from the working directory);
    # None: the checkpoint shipped for the kind (vehicle_agent/prediction/checkpoints/).
    checkpoint: str | None = None
    # Kalman predictor: its forecast variances' calibration, "shipped" (fitted for this release,
    # vehicle_agent/prediction/checkpoints/kalman_calibration.json), "off" (the filter's raw
    # variances) or a calibration file written by `launch-scenario calibrate-kalman`.
    kalman_calibration: str = "shipped"
    rate_hz: float = 10.0  # forecasts per second
    horizon_s: float = 2.0
    step_s: float = 0.1  # between forecast samples

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", PredictorKind(self.kind))
        for name in ("rate_hz", "horizon_s", "step_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"prediction.{name} must be positive, got {getattr(self, name)}")
        if self.step_s > self.horizon_s:
            raise ValueError(f"prediction.step_s ({self.step_s}) exceeds prediction.horizon_s ({self.horizon_s})")
        if self.checkpoint is not None:
            if not isinstance(self.checkpoint, str) or not self.checkpoint.strip():
                raise ValueError(f"prediction.checkpoint must be a file path or unset, got {self.checkpoint!r}")
            if not self.kind.learned:
                learned = " or ".join(repr(kind.value) for kind in PredictorKind if kind.learned)
                raise ValueError(
                    f"prediction.checkpoint is set ({self.checkpoint!r}) but prediction.kind {self.kind.value!r} reads no checkpoint; "
                    f"choose kind {learned}, or remove the checkpoint"
                )
        if not isinstance(self.kalman_calibration, str) or not self.kalman_calibration.strip():
            raise ValueError(
                f"prediction.kalman_calibration must be 'shipped', 'off' or a calibration file path, got {self.kalman_calibration!r}"
            )
        if self.kalman_calibration != "shipped" and self.kind is not PredictorKind.KALMAN:
            raise ValueError(
                f"prediction.kalman_calibration is set ({self.kalman_calibration!r}) but prediction.kind {self.kind.value!r} is not "
                "the Kalman predictor; remove kalman_calibration or use kind 'kf'"
            )

    @property
    def horizon_steps(self) -> int:
        return int(round(self.horizon_s / self.step_s))


PHASE_RANDOM = "random"  # CycleConfig.phase_s: drawn from the run seed in [0, cycle period)
PHASE_ALIGNED = "aligned"  # CycleConfig.phase_s: the old synchronous world (scenario frame times, no latency)
DEFAULT_LATENCY_MEDIAN_MS = 10.0  # vehicle_agent/schedule.py says where these come from
DEFAULT_LATENCY_SIGMA = 0.6


@dataclasses.dataclass(frozen=True)
class CycleConfig:
    """When the vehicle's cycles run and how long each takes (fleet table `cycle`; the emulation's
    model, vehicle_agent/schedule.py).

    phase_s: cycle k is due when the local clock reads (its reading at the scenario start) +
    phase_s + k / rate, rate the highest of the frame, prediction and broadcast rates. A number
    of seconds in [0, 1 / rate); "random" (the default): drawn from the run seed and the vehicle
    id; "aligned": every cycle at a scenario frame time and taking no time, as in versions before
    event-time lockstep (for comparison only; no latency setting may be given then).
    latency_median_ms, latency_sigma: each cycle's compute latency (frame time to broadcast) is
    log-normal with this median and shape, drawn per cycle from the run seed; sigma 0 is a fixed
    latency, median 0 none. None: the defaults (DEFAULT_LATENCY_MEDIAN_MS, DEFAULT_LATENCY_SIGMA).
    """

    phase_s: float | str = PHASE_RANDOM
    latency_median_ms: float | None = None
    latency_sigma: float | None = None

    def __post_init__(self) -> None:
        phase = self.phase_s
        if isinstance(phase, str):
            if phase not in (PHASE_RANDOM, PHASE_ALIGNED):
                raise ValueError(f"cycle.phase_s must be a number of seconds, {PHASE_RANDOM!r} or {PHASE_ALIGNED!r}, got {phase!r}")
        elif isinstance(phase, bool) or not isinstance(phase, (int, float)) or not 0.0 <= phase < float("inf"):
            raise ValueError(
                f"cycle.phase_s must be a number of seconds >= 0 (below the cycle period), 'random' or 'aligned', got {phase!r}"
            )
        for name in ("latency_median_ms", "latency_sigma"):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value < float("inf"):
                raise ValueError(f"cycle.{name} must be a finite number >= 0, got {value!r}")
            if phase == PHASE_ALIGNED:
                raise ValueError(
                    f"cycle.{name} is set but cycle.phase_s is 'aligned' (cycles at the scenario's frame times that take no time); "
                    "remove the latency or give a phase"
                )

    @property
    def aligned(self) -> bool:
        return self.phase_s == PHASE_ALIGNED

    @property
    def latency_ms(self) -> tuple[float, float]:
        """(median, sigma) of the log-normal latency in force ((0, 0) when aligned)."""
        if self.aligned:
            return 0.0, 0.0
        median = DEFAULT_LATENCY_MEDIAN_MS if self.latency_median_ms is None else float(self.latency_median_ms)
        sigma = DEFAULT_LATENCY_SIGMA if self.latency_sigma is None else float(self.latency_sigma)
        return median, sigma


# Settings that moved into a subsystem's table: a fleet file or agent config of an earlier version
# gets an error that names the new place (`moved_key_message`).
MOVED_KEYS = {
    "detector": "perception.detector",
    "frame_rate_hz": "perception.frame_rate_hz",
    "perception_range_m": "perception.range_m",
    "occlusion_threshold": "perception.occlusion_threshold",
    "n_rays": "perception.n_rays",
    "detectors": "perception.replay and perception.noisy",
    "predictor": "prediction.kind",
    "predictor_checkpoint": "prediction.checkpoint",
    "kalman_calibration": "prediction.kalman_calibration",
    "prediction_rate_hz": "prediction.rate_hz",
    "prediction_horizon_s": "prediction.horizon_s",
    "prediction_step_s": "prediction.step_s",
    "broadcast_rate_hz": "link.broadcast_rate_hz",
    "position_quantum_m": "link.position_quantum_m",
    "channel_profile": "link.channel_profile",
}


def moved_key_message(keys: Iterable[str]) -> str | None:
    """'x is now y' for the first of `keys` (top-level settings of a vehicle) that moved; None if none did."""
    for key in sorted(keys):
        if key in MOVED_KEYS:
            table = MOVED_KEYS[key].split(".")[0]
            return f"{key!r} is now {MOVED_KEYS[key]} (a table of its subsystem, e.g. [defaults.{table}] in a fleet file)"
    return None


SEQUENCE_INCARNATION_SHIFT = 24  # a restart's packets start at incarnation << 24 (16.7 M packets a life: 19 days at 10 Hz)
MAX_INCARNATIONS = 256  # the wire's sequence number is 32 bits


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
    eval_range_m: float | None = None  # ground truth scored for this vehicle; None: perception.range_m
    perception: PerceptionConfig = PerceptionConfig()
    prediction: PredictionConfig = PredictionConfig()
    link: LinkConfig = LinkConfig()
    clock: ClockConfig = ClockConfig()
    tracker: TrackerConfig = TrackerConfig()
    fusion: FusionConfig = FusionConfig()
    cycle: CycleConfig = CycleConfig()
    # Lockstep: how long to wait for peers' packets announced by the tick before failing.
    peer_wait_timeout_s: float = 10.0
    # 0: the vehicle's first process; k: its k-th restart (launch-scenario --restart), which
    # numbers its packets from k << SEQUENCE_INCARNATION_SHIFT, so its peers' replay check takes them
    incarnation: int = 0
    # when the vehicle joins the run, in scenario time (launcher/lifetimes.py; set by the launcher):
    # it takes no packet sent more than link.max_packet_age_s before, which no cycle of it could use
    join_s: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.incarnation < MAX_INCARNATIONS:
            raise ValueError(f"incarnation must be in [0, {MAX_INCARNATIONS}), got {self.incarnation}")
        if not self.vehicle_id or "/" in self.vehicle_id or "*" in self.vehicle_id:
            raise ValueError(f"vehicle_id must be a non-empty name without '/' or '*', got {self.vehicle_id!r}")
        if self.vehicle_id in self.peers:
            raise ValueError(f"vehicle {self.vehicle_id!r} lists itself among its peers")
        if self.tracker.kind is TrackerKind.GT_ID and not self.perception.detector.provides_ids:
            raise ValueError(
                f"tracker.kind 'gt_id' associates by ground-truth id, which perception.detector {self.perception.detector.value!r} "
                "does not provide; use tracker.kind = 'mot'"
            )
        period_s = 1.0 / self.cycle_rate_hz
        if isinstance(self.cycle.phase_s, (int, float)) and not self.cycle.phase_s < period_s:
            raise ValueError(
                f"vehicle {self.vehicle_id!r}: cycle.phase_s {self.cycle.phase_s} is not below the cycle period {period_s:g} s "
                "(1 / the highest of perception.frame_rate_hz, prediction.rate_hz and link.broadcast_rate_hz)"
            )

    @property
    def cycle_rate_hz(self) -> float:
        """Cycles per second: the highest of the frame, prediction and broadcast rates (each task
        then runs at the cycles its RateGate finds due)."""
        return max(self.perception.frame_rate_hz, self.prediction.rate_hz, self.link.broadcast_rate_hz)

    @property
    def replay_path(self) -> Path | None:
        """The replay detector's file for this vehicle, placeholders filled in."""
        path = self.perception.replay.path
        if path is None:
            return None
        return Path(str(path).replace("{vehicle_id}", self.vehicle_id).replace("{object_id}", str(self.object_id)))

    @property
    def evaluation_range_m(self) -> float:
        return self.perception.range_m if self.eval_range_m is None else self.eval_range_m

    def to_json(self) -> dict[str, Any]:
        return _jsonable(dataclasses.asdict(self))

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=2) + "\n")

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> AgentConfig:
        return from_mapping(cls, data, "agent config")

    @classmethod
    def load(cls, path: Path) -> AgentConfig:
        return cls.from_json(read_json_file(path, "agent config"))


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
    moved = moved_key_message(unknown) if cls is AgentConfig else None
    if moved:
        raise ValueError(f"{where}: {moved}")
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; known keys: {sorted(fields)}")
    kwargs: dict[str, Any] = {}
    hints = _resolved_types(cls)
    for name, value in data.items():
        kind = hints[name]
        if dataclasses.is_dataclass(kind):
            kwargs[name] = from_mapping(kind, value, f"{where}.{name}")  # its errors name their own place
            continue
        try:
            if isinstance(kind, type) and issubclass(kind, enum.Enum):
                kwargs[name] = _enum_value(kind, value)
            elif name == "peers":
                kwargs[name] = tuple(str(peer) for peer in value)
            else:
                kwargs[name] = value
        except ValueError as error:
            raise ValueError(f"{where}.{name}: {error}") from error
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as error:  # a missing field, or a value its __post_init__ refuses
        raise ValueError(f"{where}: {error}") from error


def _enum_value(kind: type[enum.Enum], value: Any) -> enum.Enum:
    try:
        return kind(value)
    except ValueError:
        choices = ", ".join(repr(member.value) for member in kind)
        raise ValueError(f"{value!r} is not one of {choices}") from None


def _resolved_types(cls: Any) -> dict[str, Any]:
    import typing

    return typing.get_type_hints(cls)
