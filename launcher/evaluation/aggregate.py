"""Statistics of an experiment (launcher/experiment.py): per setting, means and 95 % CIs over seeds.

A sample is one (scenario, seed): the cell that setting reported from. Its fleet value of a
metric is the mean over the vehicles that define it (a vehicle without a matched target has no
ADE, one without ground truth no TSR; they are left out, not counted as zero). Over the samples
each metric gets its mean and a 95 % interval: Student's t by default (mean +- t_{0.975, n-1}
s / sqrt(n), scipy.stats.t; none for a single sample) or a percentile bootstrap (10 000
resamples, a fixed seed, so a rerun gives the same interval). `experiment.json` says which
(`"interval"`).

Beside ADE, FDE, MR, TSR_0.5 (and the 2-sigma calibration): the same per object class
(`settings.<setting>.by_class`, from the runs' per-class metrics), per node category of a
fused setting (`by_node`: the run's fusion_L_ego / fusion_L_fused / fusion_S breakdown), ADE per
horizon step, and the system numbers of the run: packet size (the fleet's median of the
vehicles' mean packet), channel delay (the median delay of the run's delivered packets) and
cycle runtime (the fleet's median of the vehicles' median tick). The occlusion-recovery ratio
per sample is (TSR_fusion - TSR_individual) / (TSR_no_occlusion - TSR_individual): how much of
what occlusion cost fusion wins back; a sample whose denominator is zero (occlusion cost
nothing) or undefined has none and is counted in `n_excluded`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy import stats

METRICS = ("ade_m", "fde_m", "mr", "tsr_0_5", "in_2_sigma")
NODE_METRICS = ("ade_m", "fde_m", "in_2_sigma")  # the breakdown's MR and TSR are null by construction
NODE_SETTINGS = {"L_ego": "fusion_L_ego", "L_fused": "fusion_L_fused", "S": "fusion_S"}
SYSTEM_METRICS = ("packet_bytes", "delay_ms", "cycle_ms")
INTERVALS = ("t", "bootstrap")
CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
_DECIMALS = 6


def mean_ci(values: Sequence[float], interval: str = "t", confidence: float = CONFIDENCE) -> tuple[float, float, float, int]:
    """(mean, lower, upper, n) of the finite `values`: NaN mean without any, NaN bounds with fewer than two."""
    if interval not in INTERVALS:
        raise ValueError(f"interval must be one of {', '.join(INTERVALS)}, got {interval!r}")
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    n = int(x.size)
    if n == 0:
        return math.nan, math.nan, math.nan, 0
    mean = float(x.mean())
    if n < 2:
        return mean, math.nan, math.nan, n
    if interval == "t":
        half = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
        return mean, mean - half, mean + half, n
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    means = x[rng.integers(0, n, size=(BOOTSTRAP_RESAMPLES, n))].mean(axis=1)
    lo, hi = np.quantile(means, [0.5 - confidence / 2, 0.5 + confidence / 2])
    return mean, float(lo), float(hi), n


def recovery_ratios(tsr_fusion: Sequence[float], tsr_individual: Sequence[float], tsr_no_occlusion: Sequence[float]) -> np.ndarray:
    """Per sample (TSR_fusion - TSR_individual) / (TSR_no_occlusion - TSR_individual); NaN where a TSR
    is undefined or the denominator is zero."""
    fused, alone, seen = (np.asarray(v, dtype=np.float64) for v in (tsr_fusion, tsr_individual, tsr_no_occlusion))
    denominator = seen - alone
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(np.abs(denominator) > 1e-12, (fused - alone) / denominator, math.nan)


def _number(value: Any) -> float:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) and value is not None else math.nan


def fleet_mean(values: Sequence[Any]) -> float:
    """The mean of the defined (non-null, finite) per-vehicle values; NaN if none."""
    x = np.array([_number(v) for v in values], dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def _fleet_median(values: Sequence[Any]) -> float:
    x = np.array([_number(v) for v in values], dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else math.nan


def sample_values(metrics: Mapping[str, Any], report: str) -> dict[str, Any]:
    """One sample of a setting: the fleet values of run `metrics`' metric setting `report`:
    {"metrics": {m: f}, "by_class": {cls: {m: f}}, "by_node": {node: {m: f}}, "ade_by_step_m": [f], "system": {m: f}}."""
    vehicles = list(metrics.get("vehicles", {}).values())
    entries = [v.get("settings", {}).get(report) for v in vehicles]
    entries = [e for e in entries if isinstance(e, Mapping)]
    out: dict[str, Any] = {"metrics": {m: fleet_mean([e.get(m) for e in entries]) for m in METRICS}}
    classes: list[str] = []
    for entry in entries:
        classes += [c for c in entry.get("by_class", {}) if c not in classes]
    out["by_class"] = {c: {m: fleet_mean([e.get("by_class", {}).get(c, {}).get(m) for e in entries]) for m in METRICS} for c in classes}
    out["by_node"] = {}
    if report == "fusion":
        for node, setting in NODE_SETTINGS.items():
            nodes = [v.get("settings", {}).get(setting) for v in vehicles]
            nodes = [e for e in nodes if isinstance(e, Mapping)]
            if nodes:
                out["by_node"][node] = {m: fleet_mean([e.get(m) for e in nodes]) for m in NODE_METRICS}
    n_steps = max((len(e.get("ade_by_step_m") or []) for e in entries), default=0)
    steps = [
        [(e.get("ade_by_step_m") or [])[k] if k < len(e.get("ade_by_step_m") or []) else None for e in entries] for k in range(n_steps)
    ]
    out["ade_by_step_m"] = [fleet_mean(column) for column in steps]
    channel = metrics.get("channel") or {}
    delay = ((channel.get("model_check") or {}).get("all") or {}).get("measured_p50_ms")
    out["system"] = {
        "packet_bytes": _fleet_median(
            [(v.get("packets") or {}).get("bytes_mean") for v in vehicles if (v.get("packets") or {}).get("sent")]
        ),
        "delay_ms": _number(delay),
        "cycle_ms": _fleet_median([(v.get("runtime_ms") or {}).get("tick_p50") for v in vehicles]),
    }
    return out


def _json(value: float) -> float | None:
    return None if not math.isfinite(value) else round(value, _DECIMALS)


def summarize(samples: Sequence[Mapping[str, float]], names: Sequence[str], interval: str) -> dict[str, Any]:
    """{"n_seeds", "mean": {m}, "ci95": {m: [lo, hi]}, "n": {m: samples defining it}, "per_seed": {m: [..]}} of `samples`."""
    out: dict[str, Any] = {"n_seeds": len(samples), "mean": {}, "ci95": {}, "n": {}, "per_seed": {}}
    for name in names:
        values = [s.get(name, math.nan) for s in samples]
        mean, lo, hi, n = mean_ci(values, interval)
        out["mean"][name], out["ci95"][name], out["n"][name] = _json(mean), [_json(lo), _json(hi)], n
        out["per_seed"][name] = [_json(v) for v in values]
    return out


def _keys(dicts: Sequence[Mapping[str, Any]]) -> list[str]:
    keys: list[str] = []
    for d in dicts:
        keys += [k for k in d if k not in keys]
    return keys


def summarize_setting(samples: Sequence[Mapping[str, Any]], interval: str) -> dict[str, Any]:
    """A setting's entry of experiment.json from its samples (`sample_values`, in seed order)."""
    out = summarize([s["metrics"] for s in samples], METRICS, interval)
    classes = _keys([s["by_class"] for s in samples])
    out["by_class"] = {c: summarize([s["by_class"][c] for s in samples if c in s["by_class"]], METRICS, interval) for c in classes}
    nodes = _keys([s["by_node"] for s in samples])
    out["by_node"] = {
        node: summarize([s["by_node"][node] for s in samples if node in s["by_node"]], NODE_METRICS, interval) for node in nodes
    }
    n_steps = max((len(s["ade_by_step_m"]) for s in samples), default=0)
    by_step = [
        mean_ci([s["ade_by_step_m"][k] if k < len(s["ade_by_step_m"]) else math.nan for s in samples], interval) for k in range(n_steps)
    ]
    out["ade_by_step_m"] = {"mean": [_json(b[0]) for b in by_step], "ci95": [[_json(b[1]), _json(b[2])] for b in by_step]}
    out["system"] = summarize([s["system"] for s in samples], SYSTEM_METRICS, interval)
    del out["system"]["n_seeds"]
    return out


def summarize_recovery(fused: Sequence[float], individual: Sequence[float], no_occlusion: Sequence[float], interval: str) -> dict[str, Any]:
    """The recovery ratio's entry: mean, ci95, n_seeds (samples with a ratio), n_excluded (zero or undefined denominators), per_seed."""
    ratios = recovery_ratios(fused, individual, no_occlusion)
    mean, lo, hi, n = mean_ci(ratios.tolist(), interval)
    return {
        "mean": _json(mean),
        "ci95": [_json(lo), _json(hi)],
        "n_seeds": n,
        "n_excluded": int(ratios.size - n),
        "per_seed": [_json(float(r)) for r in ratios],
    }
