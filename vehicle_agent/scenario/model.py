"""The unified scenario model every adapter converts into and every vehicle replays.

A scenario is a GPS-time timeline (integer nanoseconds, normally 10 Hz) of a fixed set of
objects. Per-frame quantities are dense (T, N, ...) arrays with an explicit validity mask, so
objects may appear and disappear; box sizes are per object. Intelligent vehicles (IVs) are
ordinary objects whose ids are listed in `iv_ids`.

Between frames the world is linear: `Scenario.state_at` gives every object's state at any GPS
time of the timeline (vehicles capture their sensor frames out of phase with the scenario's
frames), `Scenario.positions_at` the positions at many times (the evaluation's futures). Both
use the one interpolation of this module; at a frame's own timestamp they return that frame's
values exactly.

A cooperative dataset also records what each of its perceiving parties itself saw (OPV2V's
per-CAV object lists, V2V4Real's per-CAV labels, V2X-Seq's per-side tracks): `PartyViews`,
the optional `Scenario.views`, which the `dataset` detector replays instead of ray casting.
"""

from __future__ import annotations

import dataclasses
import enum
import json
from pathlib import Path
from typing import Any

import numpy as np

from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

NS_PER_S = 1_000_000_000


class ObjectClass(enum.IntEnum):
    """Object classes shared by all datasets (adapters map their labels onto these)."""

    CAR = 0
    VAN = 1
    TRUCK = 2
    BUS = 3
    CYCLIST = 4
    PEDESTRIAN = 5

    @classmethod
    def parse(cls, name: str) -> ObjectClass:
        try:
            return cls[name.upper()]
        except KeyError:
            known = ", ".join(c.name.lower() for c in cls)
            raise ValueError(f"unknown object class {name!r}; known classes: {known}") from None


@dataclasses.dataclass(frozen=True, eq=False)
class SceneState:
    """Every object's state at one GPS time of a scenario (`Scenario.state_at`).

    At a frame's timestamp the arrays are that frame's; strictly between frames f and f + 1,
    positions and velocities are linear in time, the heading turns along the shorter arc (wrapped
    into (-pi, pi]) and an object is valid only if it is valid at both frames. The arrays are
    read-only (views of the scenario's at a frame's timestamp). Values of invalid objects are
    meaningless (they may be NaN).
    """

    gps_ns: int
    frame_index: int  # the last scenario frame at or before gps_ns
    xy_m: NDArrayFloat  # (N, 2) box centres in the ground plane
    yaw_rad: NDArrayFloat  # (N,)
    velocity_mps: NDArrayFloat  # (N, 2)
    valid: NDArrayBool  # (N,)


@dataclasses.dataclass(frozen=True, eq=False)
class PartyViews:
    """What each perceiving party (an IV) of a cooperative dataset itself saw, per frame.

    Attributes:
        party_ids: (V,) object ids of the IVs these views belong to (unique, each in iv_ids).
        seen: (T, V, N) whether party v perceived object n at frame t (only where the object is
            valid; a party never lists itself).
        position_m: (T, V, N, 3) or None: the box centre as the party itself placed it (its own
            labels or tracks, in the scenario's global frame), where `seen`; None: the scenario's
            reference boxes (the party saw exactly those).
        yaw_rad: (T, V, N) or None, with position_m: the party's own heading of the box.
        source: one line saying what `seen` is in the dataset, e.g. "OPV2V: the vehicles in the
            CAV's yaml (hit by its LiDAR)"; metrics.json repeats it.
    """

    party_ids: NDArrayInt
    seen: NDArrayBool
    source: str
    position_m: NDArrayFloat | None = None
    yaw_rad: NDArrayFloat | None = None

    def party_index(self, object_id: int) -> int:
        hits = np.flatnonzero(self.party_ids == object_id)
        if hits.size == 0:
            raise KeyError(f"object {object_id} has no recorded view (parties: {self.party_ids.tolist()})")
        return int(hits[0])

    def validate(self, scenario: Scenario) -> None:
        """Check shapes, dtypes and consistency with `scenario`; ValueError naming the field."""
        name = scenario.name
        t, n = scenario.valid.shape
        v = self.party_ids.shape[0] if isinstance(self.party_ids, np.ndarray) and self.party_ids.ndim == 1 else -1
        expected: dict[str, tuple[object, tuple[int, ...], type]] = {
            "party_ids": (self.party_ids, (v,), np.int64),
            "seen": (self.seen, (t, v, n), np.bool_),
        }
        if (self.position_m is None) != (self.yaw_rad is None):
            raise ValueError(f"scenario {name!r}: views.position_m and views.yaw_rad come together (both or neither)")
        if self.position_m is not None:
            expected["position_m"] = (self.position_m, (t, v, n, 3), np.float64)
            expected["yaw_rad"] = (self.yaw_rad, (t, v, n), np.float64)
        for field, (array, shape, dtype) in expected.items():
            if not isinstance(array, np.ndarray) or array.shape != shape:
                got = getattr(array, "shape", type(array).__name__)
                raise ValueError(f"scenario {name!r}: views.{field} has shape {got}, expected {shape}")
            if array.dtype != dtype:
                raise ValueError(f"scenario {name!r}: views.{field} has dtype {array.dtype}, expected {np.dtype(dtype)}")
        if v < 1 or np.unique(self.party_ids).size != v:
            raise ValueError(f"scenario {name!r}: views.party_ids must be one or more unique object ids")
        strangers = set(self.party_ids.tolist()) - set(scenario.iv_ids)
        if strangers:
            raise ValueError(f"scenario {name!r}: views.party_ids {sorted(strangers)} are not IVs (iv_ids {list(scenario.iv_ids)})")
        if np.any(self.seen & ~scenario.valid[:, None, :]):
            raise ValueError(f"scenario {name!r}: views.seen marks objects in frames where they are not valid")
        own = np.array([scenario.index_of(int(i)) for i in self.party_ids], dtype=np.int64)
        if np.any(self.seen[:, np.arange(v), own]):
            raise ValueError(f"scenario {name!r}: views.seen has a party seeing itself")
        if self.position_m is not None and self.yaw_rad is not None:
            for field, array in (("position_m", self.position_m), ("yaw_rad", self.yaw_rad)):
                if not np.all(np.isfinite(array[self.seen])):
                    raise ValueError(f"scenario {name!r}: views.{field} is not finite for some seen object")
        if not isinstance(self.source, str) or not self.source.strip():
            raise ValueError(f"scenario {name!r}: views.source must say what the views are")


@dataclasses.dataclass(frozen=True, eq=False)
class RoadLayout:
    """A scenario's road map, for pictures only (nothing is simulated or scored on it): drivable
    and walkable areas as polygons and lane markings as polylines, each a (P, 2) array of x, y
    in the scenario's global frame (polygons implicitly closed)."""

    road_polygons_m: tuple[NDArrayFloat, ...]
    sidewalk_polygons_m: tuple[NDArrayFloat, ...] = ()
    lane_lines_m: tuple[NDArrayFloat, ...] = ()

    FIELDS = ("road_polygons_m", "sidewalk_polygons_m", "lane_lines_m")

    def validate(self, scenario_name: str) -> None:
        """Each shape a finite (P, 2) float64 array of at least two points; ValueError naming the field."""
        for field in self.FIELDS:
            for index, shape in enumerate(getattr(self, field)):
                if not isinstance(shape, np.ndarray) or shape.ndim != 2 or shape.shape[1] != 2 or shape.shape[0] < 2:
                    got = getattr(shape, "shape", type(shape).__name__)
                    raise ValueError(f"scenario {scenario_name!r}: road.{field}[{index}] has shape {got}, expected (P >= 2, 2)")
                if shape.dtype != np.float64 or not np.all(np.isfinite(shape)):
                    raise ValueError(f"scenario {scenario_name!r}: road.{field}[{index}] must be finite float64")

    def to_arrays(self) -> dict[str, NDArrayFloat | NDArrayInt]:
        """The archive's arrays: per field the points of all its shapes stacked, and each shape's point count."""
        arrays: dict[str, NDArrayFloat | NDArrayInt] = {}
        for field in self.FIELDS:
            shapes = getattr(self, field)
            arrays[f"road_{field}"] = np.concatenate([np.zeros((0, 2))] + list(shapes)).astype(np.float64)
            arrays[f"road_{field}_counts"] = np.array([shape.shape[0] for shape in shapes], dtype=np.int64)
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> RoadLayout:
        """The inverse of to_arrays (KeyError or ValueError on an incomplete or inconsistent set)."""
        fields: dict[str, tuple[NDArrayFloat, ...]] = {}
        for field in cls.FIELDS:
            points, counts = arrays[f"road_{field}"], arrays[f"road_{field}_counts"]
            if counts.ndim != 1 or np.any(counts < 0) or int(counts.sum()) != points.shape[0]:
                raise ValueError(f"road_{field}_counts does not add up to the {points.shape[0]} points of road_{field}")
            fields[field] = tuple(np.split(points.astype(np.float64), np.cumsum(counts)[:-1])) if counts.size else ()
        return cls(**fields)


def _lerp(a: NDArrayFloat, b: NDArrayFloat, weight: float | NDArrayFloat) -> NDArrayFloat:
    """(1 - w) a + w b: the one linear interpolation of scenario quantities."""
    return (1.0 - weight) * a + weight * b


def _wrap_angle(angle_rad: NDArrayFloat) -> NDArrayFloat:
    """Angles wrapped into (-pi, pi]; angles already there are returned unchanged (bit for bit)."""
    outside = (angle_rad > np.pi) | (angle_rad <= -np.pi)
    if not outside.any():
        return angle_rad
    return np.where(outside, np.pi - np.mod(np.pi - angle_rad, 2.0 * np.pi), angle_rad)


def _read_only(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.flags.writeable = False
    return view


# the frames left and right of each of R times, whether the time is left's / right's own timestamp, right's weight
_Bracket = tuple[NDArrayInt, NDArrayInt, NDArrayBool, NDArrayBool, NDArrayFloat]


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    """A replayable scene.

    Attributes:
        name: scenario name, e.g. "builtin:urban".
        timestamps_ns: (T,) strictly increasing GPS times of the frames.
        object_ids: (N,) unique non-negative object ids.
        object_class: (N,) `ObjectClass` values.
        size_m: (N, 3) box length, width, height.
        position_m: (T, N, 3) box centre x, y, z in the global frame.
        yaw_rad: (T, N) heading of the box's length axis.
        velocity_mps: (T, N, 2) ground-plane velocity vx, vy.
        valid: (T, N) whether the object exists in the frame.
        iv_ids: ids of the objects that are intelligent vehicles.
        views: what each perceiving party itself saw (cooperative datasets), or None.
        reference_noise_m: per-axis standard deviation of the noise in the reference box centres
            themselves (0: exact annotations; a dataset whose "ground truth" is a vehicle's own
            perception tracks says how noisy they are, and the trackers take it into account).
        road: the road map where the source has one (the built-in urban scene), for pictures; or None.
    """

    name: str
    timestamps_ns: NDArrayInt
    object_ids: NDArrayInt
    object_class: NDArrayInt
    size_m: NDArrayFloat
    position_m: NDArrayFloat
    yaw_rad: NDArrayFloat
    velocity_mps: NDArrayFloat
    valid: NDArrayBool
    iv_ids: tuple[int, ...]
    views: PartyViews | None = None
    reference_noise_m: float = 0.0
    road: RoadLayout | None = None

    def __post_init__(self) -> None:
        self.validate()

    @property
    def n_frames(self) -> int:
        return int(self.timestamps_ns.shape[0])

    @property
    def n_objects(self) -> int:
        return int(self.object_ids.shape[0])

    @property
    def dt_s(self) -> float:
        """Median frame period."""
        return float(np.median(np.diff(self.timestamps_ns))) / NS_PER_S

    @property
    def duration_s(self) -> float:
        return float(self.timestamps_ns[-1] - self.timestamps_ns[0]) / NS_PER_S

    @property
    def xy(self) -> NDArrayFloat:
        """(T, N, 2) ground-plane positions."""
        return self.position_m[..., :2]

    @property
    def is_iv(self) -> NDArrayBool:
        """(N,) mask of the intelligent vehicles."""
        return np.isin(self.object_ids, np.asarray(self.iv_ids, dtype=np.int64))

    def index_of(self, object_id: int) -> int:
        hits = np.flatnonzero(self.object_ids == object_id)
        if hits.size == 0:
            raise KeyError(f"object id {object_id} is not in scenario {self.name!r}")
        return int(hits[0])

    def frame_at(self, gps_time_ns: int) -> int:
        """Index of the last frame at or before `gps_time_ns` (clipped to the timeline)."""
        index = int(np.searchsorted(self.timestamps_ns, gps_time_ns, side="right")) - 1
        return min(max(index, 0), self.n_frames - 1)

    def covers(self, gps_time_ns: int) -> bool:
        """Whether `gps_time_ns` lies in the timeline [timestamps_ns[0], timestamps_ns[-1]]."""
        return bool(self.timestamps_ns[0] <= gps_time_ns <= self.timestamps_ns[-1])

    def state_at(self, gps_time_ns: int) -> SceneState:
        """Every object's state at GPS time `gps_time_ns` (see SceneState): that frame's arrays at
        a frame's timestamp, interpolated between the bracketing frames otherwise. Raises
        ValueError for a time outside the timeline."""
        gps_ns = int(gps_time_ns)
        t = self.timestamps_ns
        if not self.covers(gps_ns):
            raise ValueError(f"GPS time {gps_ns} ns is outside scenario {self.name!r}'s span [{int(t[0])}, {int(t[-1])}] ns")
        f = self.frame_at(gps_ns)
        if gps_ns == t[f]:
            # Indexed, not interpolated with weight 0: invalid objects may hold NaN, and 0 * NaN is NaN.
            return SceneState(
                gps_ns=gps_ns,
                frame_index=f,
                xy_m=_read_only(self.position_m[f, :, :2]),
                yaw_rad=_read_only(self.yaw_rad[f]),
                velocity_mps=_read_only(self.velocity_mps[f]),
                valid=_read_only(self.valid[f]),
            )
        weight = float(gps_ns - t[f]) / float(t[f + 1] - t[f])
        yaw0 = self.yaw_rad[f]
        turn = _wrap_angle(self.yaw_rad[f + 1] - yaw0)  # the shorter arc
        return SceneState(
            gps_ns=gps_ns,
            frame_index=f,
            xy_m=_read_only(_lerp(self.position_m[f, :, :2], self.position_m[f + 1, :, :2], weight)),
            yaw_rad=_read_only(_wrap_angle(yaw0 + weight * turn)),
            velocity_mps=_read_only(_lerp(self.velocity_mps[f], self.velocity_mps[f + 1], weight)),
            valid=_read_only(self.valid[f] & self.valid[f + 1]),
        )

    def _bracket(self, times: NDArrayInt) -> _Bracket:
        """The frames left / right of each time (the last pair at or beyond the timeline's end),
        whether the time is left's or right's own timestamp, and the weight of right."""
        t = self.timestamps_ns
        left = np.clip(np.searchsorted(t, times, side="right") - 1, 0, self.n_frames - 2)
        right = left + 1
        weight = (times - t[left]) / (t[right] - t[left])
        return left, right, times == t[left], times == t[right], weight

    def positions_at(self, times_ns: NDArrayInt) -> tuple[NDArrayFloat, NDArrayBool]:
        """(H, N, 2) positions of every object at (H,) GPS times and the (H, N) mask of the valid
        ones, by the interpolation of `state_at` (vectorised). Unlike `state_at`, times outside
        the timeline do not raise: every object is invalid there (its position is extrapolated
        from the first or last two frames, and meaningless)."""
        times = np.asarray(times_ns, dtype=np.int64)
        return self._positions(times, self._bracket(times))

    def _positions(self, times: NDArrayInt, bracket: _Bracket) -> tuple[NDArrayFloat, NDArrayBool]:
        """`positions_at` of `times` with their `_bracket` computed already."""
        t = self.timestamps_ns
        left, right, at_left, at_right, weight = bracket
        xy = self.xy
        positions = _lerp(xy[left], xy[right], weight[:, None, None])
        # At a frame's timestamp, that frame's values (see state_at: 0 * NaN is NaN).
        positions[at_left] = xy[left[at_left]]
        positions[at_right] = xy[right[at_right]]
        both = self.valid[left] & self.valid[right]
        valid = np.where(at_left[:, None], self.valid[left], np.where(at_right[:, None], self.valid[right], both))
        inside = (times >= t[0]) & (times <= t[-1])
        return positions, valid & inside[:, None]

    def poses_at(self, times_ns: NDArrayInt) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayBool]:
        """`state_at` at (R,) GPS times at once: (R, N, 2) positions, (R, N) headings and the (R, N)
        validity, bit for bit those of `state_at` at each time. Raises ValueError for a time
        outside the timeline (naming the first)."""
        times = np.asarray(times_ns, dtype=np.int64)
        t = self.timestamps_ns
        outside = np.flatnonzero((times < t[0]) | (times > t[-1]))
        if outside.size:
            raise ValueError(
                f"GPS time {int(times[outside[0]])} ns is outside scenario {self.name!r}'s span [{int(t[0])}, {int(t[-1])}] ns"
            )
        bracket = self._bracket(times)
        positions, valid = self._positions(times, bracket)
        left, right, at_left, at_right, weight = bracket
        yaw0 = self.yaw_rad[left]
        turn = _wrap_angle(self.yaw_rad[right] - yaw0)  # the shorter arc
        between = _wrap_angle(yaw0 + weight[:, None] * turn)
        yaw = np.where(at_left[:, None], yaw0, np.where(at_right[:, None], self.yaw_rad[right], between))
        return positions, yaw, valid

    def validate(self) -> None:
        """Check shapes, dtypes and cross-field consistency; raise ValueError naming the field."""
        t, n = self.valid.shape if self.valid.ndim == 2 else (-1, -1)
        expected = {
            "timestamps_ns": (self.timestamps_ns, (t,), np.int64),
            "object_ids": (self.object_ids, (n,), np.int64),
            "object_class": (self.object_class, (n,), np.int64),
            "size_m": (self.size_m, (n, 3), np.float64),
            "position_m": (self.position_m, (t, n, 3), np.float64),
            "yaw_rad": (self.yaw_rad, (t, n), np.float64),
            "velocity_mps": (self.velocity_mps, (t, n, 2), np.float64),
            "valid": (self.valid, (t, n), np.bool_),
        }
        if t < 2:
            raise ValueError(f"scenario {self.name!r}: valid must be (T, N) with T >= 2 frames")
        for field, (array, shape, dtype) in expected.items():
            if not isinstance(array, np.ndarray) or array.shape != shape:
                got = getattr(array, "shape", type(array).__name__)
                raise ValueError(f"scenario {self.name!r}: {field} has shape {got}, expected {shape}")
            if array.dtype != dtype:
                raise ValueError(f"scenario {self.name!r}: {field} has dtype {array.dtype}, expected {np.dtype(dtype)}")
        if np.any(np.diff(self.timestamps_ns) <= 0):
            raise ValueError(f"scenario {self.name!r}: timestamps_ns must be strictly increasing")
        if np.unique(self.object_ids).size != n:
            raise ValueError(f"scenario {self.name!r}: object_ids must be unique")
        known_classes = np.array([c.value for c in ObjectClass])
        if not np.all(np.isin(self.object_class, known_classes)):
            raise ValueError(f"scenario {self.name!r}: object_class holds values outside ObjectClass")
        if np.any(self.size_m <= 0.0):
            raise ValueError(f"scenario {self.name!r}: every box dimension in size_m must be positive")
        for name, array in (("position_m", self.position_m), ("yaw_rad", self.yaw_rad), ("velocity_mps", self.velocity_mps)):
            if not np.all(np.isfinite(array[self.valid])):
                raise ValueError(f"scenario {self.name!r}: {name} is not finite for some valid object")
        missing = set(self.iv_ids) - set(self.object_ids.tolist())
        if missing:
            raise ValueError(f"scenario {self.name!r}: iv_ids {sorted(missing)} are not object ids")
        if self.views is not None:
            self.views.validate(self)
        if not (isinstance(self.reference_noise_m, (int, float)) and np.isfinite(self.reference_noise_m) and self.reference_noise_m >= 0.0):
            raise ValueError(f"scenario {self.name!r}: reference_noise_m must be a finite number >= 0, got {self.reference_noise_m!r}")
        if self.road is not None:
            self.road.validate(self.name)

    # --- persistence -------------------------------------------------------------------------

    def save(self, path: Path) -> None:
        """Write the scenario as one compressed .npz file (metadata as a JSON string)."""
        meta: dict[str, object] = {"name": self.name, "iv_ids": list(self.iv_ids), "format": 1, "reference_noise_m": self.reference_noise_m}
        arrays: dict[str, Any] = {
            "timestamps_ns": self.timestamps_ns,
            "object_ids": self.object_ids,
            "object_class": self.object_class,
            "size_m": self.size_m,
            "position_m": self.position_m,
            "yaw_rad": self.yaw_rad,
            "velocity_mps": self.velocity_mps,
            "valid": self.valid,
        }
        if self.views is not None:
            meta["views_source"] = self.views.source
            arrays |= {"views_party_ids": self.views.party_ids, "views_seen": self.views.seen}
            if self.views.position_m is not None and self.views.yaw_rad is not None:
                arrays |= {"views_position_m": self.views.position_m, "views_yaw_rad": self.views.yaw_rad}
        if self.road is not None:
            arrays |= self.road.to_arrays()
        np.savez_compressed(path, meta=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def load(cls, path: Path) -> Scenario:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"scenario file {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                arrays = {key: data[key] for key in data.files if key != "meta"}
        except (OSError, ValueError, KeyError) as error:
            raise ValueError(f"scenario file {path} is not a valid scenario archive: {error}") from error
        view_arrays = {key.removeprefix("views_"): arrays.pop(key) for key in list(arrays) if key.startswith("views_")}
        road_arrays = {key: arrays.pop(key) for key in list(arrays) if key.startswith("road_")}
        road = None  # optional: archives written before road maps were stored have none
        if road_arrays:
            try:
                road = RoadLayout.from_arrays(road_arrays)
            except (KeyError, ValueError) as error:
                raise ValueError(f"scenario file {path} has an incomplete road map: {error}") from error
        views = None
        if view_arrays or "views_source" in meta:
            try:
                views = PartyViews(source=str(meta.get("views_source", "")), **view_arrays)
            except TypeError as error:
                raise ValueError(f"scenario file {path} has incomplete party views: {error}") from error
        return cls(
            name=meta["name"],
            iv_ids=tuple(int(i) for i in meta["iv_ids"]),
            views=views,
            reference_noise_m=float(meta.get("reference_noise_m", 0.0)),
            road=road,
            **arrays,
        )
