"""Calibration of the Kalman predictor's forecast variances: one scale per horizon time, class and track age.

The Kalman rollout's position variance (the filter's propagated covariance) is far too large for
the forecasts it goes with: on the held-out AV2 log 99.9 % of the truths fall inside the 2-sigma
ellipse, where a calibrated 2-D Gaussian puts 86.5 %. Shares enter the GP fusion with their
variances as observation noise, so the scale decides how much a share counts.

The calibration multiplies the rollout's variance at horizon time t of a target of class group g
whose track has h detections by c_g(h, t). Fit (`fit_calibration`, command `launch-scenario
calibrate-kalman`): on training windows, each filtered from its last h positions for every h in
1..history_steps, at every horizon step, c is the factor that puts the share 1 - exp(-2) = 86.5 % of
the truths inside the 2-sigma ellipse: c = q_0.865(m2) / 4, m2 the squared Mahalanobis distance of
the truth under the uncalibrated forecast. The track age matters: a young track's variance is
mostly its uncertain initial velocity, which is honest, a mature one's mostly process noise,
which is far too large; one scale for both makes the young tracks overconfident (a one-detection
track of a moving car, forecast standing still, then claims 1 m at 2 s and pulls every fused
forecast it meets). A quantile, not the likelihood's c = mean(m2) / 2: forecast
errors are heavy-tailed (most targets move predictably, a few turn or brake), and the mean of m2 is
the tail's, which on the AV2 log still leaves 98 % inside 2 sigma. Class groups: vehicles (car,
van, truck, bus), cyclists, pedestrians; a group with fewer than MIN_WINDOWS training windows takes
the scale of all windows. Between the fitted times c is interpolated linearly, beyond them held; tracks with more detections
than the last fitted age take its scale.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from vehicle_agent.config import read_json_file
from vehicle_agent.scenario.model import ObjectClass
from vehicle_agent.typing import NDArrayFloat, NDArrayInt

CLASS_GROUPS = {
    "vehicle": (ObjectClass.CAR, ObjectClass.VAN, ObjectClass.TRUCK, ObjectClass.BUS),
    "cyclist": (ObjectClass.CYCLIST,),
    "pedestrian": (ObjectClass.PEDESTRIAN,),
}
ALL_CLASSES = "all"
TARGET_IN_2_SIGMA = 1.0 - math.exp(-2.0)
MIN_WINDOWS = 500
SHIPPED_PATH = Path(__file__).resolve().parent / "checkpoints" / "kalman_calibration.json"
FORMAT = "collab-late-fusion/kalman-calibration/2"


@dataclasses.dataclass(frozen=True, eq=False)
class KalmanCalibration:
    """Variance scales c_g(h, t) on the track ages hits (A,) (detections, from 1) and horizon times
    times_s (K,), per class group (and ALL_CLASSES): scales[g] is (A, K); (K,) means one age."""

    times_s: NDArrayFloat
    scales: dict[str, NDArrayFloat]  # group -> (A, K) > 0
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    hits: NDArrayInt = dataclasses.field(default_factory=lambda: np.ones(1, dtype=np.int64))
    # set by __post_init__: the per-frame constants of `scale`
    _group_of_class: NDArrayInt = dataclasses.field(init=False, repr=False)
    _all_row: int = dataclasses.field(init=False, repr=False)
    _tables: dict[bytes, NDArrayFloat] = dataclasses.field(init=False, repr=False)

    def __post_init__(self) -> None:
        times = np.asarray(self.times_s, dtype=np.float64)
        if times.ndim != 1 or times.size == 0 or not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0) or times[0] <= 0:
            raise ValueError("times_s must be a non-empty, positive, strictly increasing (K,) array")
        hits = np.asarray(self.hits)
        if hits.ndim != 1 or hits.size == 0 or not np.issubdtype(hits.dtype, np.integer) or hits[0] != 1 or np.any(np.diff(hits) <= 0):
            raise ValueError("hits must be a strictly increasing (A,) array of track ages starting at 1")
        if ALL_CLASSES not in self.scales:
            raise ValueError(f"scales must include {ALL_CLASSES!r} (the scale of classes without a group of their own)")
        scales = {}
        for group, values in self.scales.items():
            if group != ALL_CLASSES and group not in CLASS_GROUPS:
                raise ValueError(f"unknown class group {group!r}; known: {sorted(CLASS_GROUPS)} and {ALL_CLASSES!r}")
            arr = np.asarray(values, dtype=np.float64)
            if arr.ndim == 1 and hits.size == 1:
                arr = arr[None]
            if arr.shape != (hits.size, times.size) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ValueError(f"scales[{group!r}] must hold {hits.size} x {times.size} (ages x times) finite positive values")
            scales[group] = arr
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "hits", hits.astype(np.int64))
        object.__setattr__(self, "scales", scales)
        # per frame constants of `scale`: each class's row in the group tables (classes without a
        # group of their own, or whose group has no scales, take ALL_CLASSES's), and the tables
        # interpolated on each horizon grid asked for (`_tables_at`)
        groups = list(scales)
        group_of_class = np.full(max(int(c) for members in CLASS_GROUPS.values() for c in members) + 1, groups.index(ALL_CLASSES))
        for group, members in CLASS_GROUPS.items():
            if group in scales:
                group_of_class[[int(c) for c in members]] = groups.index(group)
        object.__setattr__(self, "_group_of_class", group_of_class.astype(np.int64))
        object.__setattr__(self, "_all_row", groups.index(ALL_CLASSES))
        object.__setattr__(self, "_tables", {})

    def scale(self, target_class: NDArrayInt, hits: NDArrayInt, times_s: NDArrayFloat) -> NDArrayFloat:
        """(N, H) variance factors for targets of classes (N,) whose tracks have hits (N,)
        detections, at horizon times (H,)."""
        times = np.asarray(times_s, dtype=np.float64)
        cls = np.asarray(target_class)
        # the last fitted age at or below each track's age (ages below 1 count as 1)
        age_row = np.clip(np.searchsorted(self.hits, np.asarray(hits), side="right") - 1, 0, self.hits.size - 1)
        # one gather from the (G, A, H) tables: a predictor asks on the same horizon grid every frame
        return self._tables_at(times)[self._group_rows(cls), age_row]

    def _tables_at(self, times: NDArrayFloat) -> NDArrayFloat:
        """(G, A, H) every group's scales interpolated at `times` (groups in `self.scales` order),
        computed once per horizon grid."""
        key = times.tobytes()
        tables = self._tables.get(key)
        if tables is None:
            tables = np.stack([np.stack([np.interp(times, self.times_s, row) for row in table]) for table in self.scales.values()])
            tables.setflags(write=False)
            if len(self._tables) >= 8:  # a handful of grids at most in practice: never grow without bound
                self._tables.clear()
            self._tables[key] = tables
        return tables

    def _group_rows(self, cls: np.ndarray) -> NDArrayInt:
        """(N,) row in `_tables_at`'s groups of each class (ALL_CLASSES's for any class without a group)."""
        lookup = self._group_of_class
        known = (cls >= 0) & (cls < lookup.size)
        return np.where(known, lookup[np.where(known, cls, 0)], self._all_row)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "times_s": self.times_s.tolist(),
            "hits": self.hits.tolist(),
            "scales": {g: s.tolist() for g, s in self.scales.items()},
            "meta": self.meta,
        }

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=2) + "\n")

    @classmethod
    def load(cls, path: Path | str) -> KalmanCalibration:
        """Read a calibration file; ValueError naming the file and what is wrong with it."""
        path = Path(path)
        data = read_json_file(path, "Kalman calibration file")
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ValueError(
                f"Kalman calibration file {path}: format must be {FORMAT!r}, got {data.get('format') if isinstance(data, dict) else data!r}"
            )
        try:
            return cls(
                np.asarray(data["times_s"]),
                {g: np.asarray(s) for g, s in data["scales"].items()},
                dict(data.get("meta", {})),
                np.asarray(data["hits"], dtype=np.int64),
            )
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"Kalman calibration file {path}: {error}") from None


def fit_calibration(m2: NDArrayFloat, target_class: NDArrayInt, step_s: float, meta: dict[str, Any] | None = None) -> KalmanCalibration:
    """The calibration of the module docstring from (A, W, F) squared Mahalanobis distances of the
    uncalibrated forecasts on W training windows of classes (W,) with forecast step step_s, each
    window filtered from its last 1..A positions ((W, F): one age)."""
    m2 = np.asarray(m2, dtype=np.float64)
    if m2.ndim == 2:
        m2 = m2[None]
    if m2.ndim != 3 or m2.shape[1] == 0:
        raise ValueError(f"m2 must be a non-empty (A, W, F) array, got shape {m2.shape}")
    cls = np.asarray(target_class)
    if cls.shape != (m2.shape[1],):
        raise ValueError(f"target_class must be (W,) = ({m2.shape[1]},), got shape {cls.shape}")

    def quantile_scale(rows: np.ndarray) -> NDArrayFloat:
        # floor: a step whose truths all sit exactly on the forecast would give 0
        return np.maximum(np.quantile(m2[:, rows], TARGET_IN_2_SIGMA, axis=1) / 4.0, 1e-6)

    scales = {ALL_CLASSES: quantile_scale(np.ones(cls.size, dtype=bool))}
    counts = {}
    for group, members in CLASS_GROUPS.items():
        rows = np.isin(cls, [int(c) for c in members])
        counts[group] = int(rows.sum())
        if rows.sum() >= MIN_WINDOWS:
            scales[group] = quantile_scale(rows)
    times = np.arange(1, m2.shape[2] + 1) * step_s
    return KalmanCalibration(
        times,
        scales,
        {**(meta or {}), "windows": int(cls.size), "windows_by_group": counts, "target_in_2_sigma": TARGET_IN_2_SIGMA},
        np.arange(1, m2.shape[0] + 1),
    )


def load_calibration(setting: str) -> KalmanCalibration | None:
    """The calibration an agent config names: "shipped" (the file fitted for this release), "off"
    (the raw filter variances) or a path to a calibration file."""
    if setting == "off":
        return None
    return KalmanCalibration.load(SHIPPED_PATH if setting == "shipped" else Path(setting))
