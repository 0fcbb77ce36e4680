"""Experiment statistics: t and bootstrap intervals, fleet means, the occlusion-recovery ratio."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from launcher.evaluation.aggregate import (
    fleet_mean,
    mean_ci,
    recovery_ratios,
    sample_values,
    summarize_recovery,
    summarize_setting,
)


def test_t_interval_matches_scipy_on_known_numbers() -> None:
    values = [0.61, 0.64, 0.58, 0.70, 0.66]
    mean, lo, hi, n = mean_ci(values, "t")
    expected = stats.t.interval(0.95, len(values) - 1, loc=np.mean(values), scale=stats.sem(values))
    assert n == 5 and mean == pytest.approx(0.638)
    assert (lo, hi) == pytest.approx(expected)
    # by hand: t_{0.975, 4} = 2.776445, s = 0.0460435
    assert hi - mean == pytest.approx(2.776445 * 0.0460435 / math.sqrt(5), rel=1e-5)


def test_interval_skips_undefined_values_and_needs_two() -> None:
    mean, lo, hi, n = mean_ci([1.0, float("nan"), 3.0], "t")
    assert (mean, n) == (2.0, 2) and lo < 2.0 < hi
    mean, lo, hi, n = mean_ci([0.5], "t")
    assert mean == 0.5 and n == 1 and math.isnan(lo) and math.isnan(hi)
    assert math.isnan(mean_ci([], "t")[0])
    with pytest.raises(ValueError, match="interval must be one of t, bootstrap"):
        mean_ci([1.0, 2.0], "normal")


def test_bootstrap_interval_is_reproducible_and_inside_the_range() -> None:
    values = [1.0, 2.0, 4.0, 8.0, 16.0]
    first, second = mean_ci(values, "bootstrap"), mean_ci(values, "bootstrap")
    assert first == second
    mean, lo, hi, n = first
    assert n == 5
    assert mean == pytest.approx(6.2) and 1.0 < lo < mean < hi < 16.0


def test_recovery_ratio_per_seed_and_its_zero_denominator() -> None:
    ratios = recovery_ratios([0.7, 0.6, 0.5], [0.5, 0.4, 0.5], [0.9, 0.8, 0.5])
    assert ratios[:2] == pytest.approx([0.5, 0.5]) and math.isnan(ratios[2])
    summary = summarize_recovery([0.7, 0.6, 0.5, 0.8], [0.5, 0.4, 0.5, 0.4], [0.9, 0.8, 0.5, 0.8], "t")
    assert summary["per_seed"][:2] == [0.5, 0.5] and summary["per_seed"][2] is None
    assert (summary["n_seeds"], summary["n_excluded"]) == (3, 1)
    assert summary["mean"] == pytest.approx(2 / 3)
    lo, hi = stats.t.interval(0.95, 2, loc=2 / 3, scale=stats.sem([0.5, 0.5, 1.0]))
    assert summary["ci95"] == pytest.approx([lo, hi], abs=1e-6)


def test_fleet_mean_over_the_vehicles_that_define_the_metric() -> None:
    assert fleet_mean([0.2, None, 0.4]) == pytest.approx(0.3)
    assert math.isnan(fleet_mean([None, None]))


def _vehicle(ade: float | None, tsr: float, classes: dict[str, float], bytes_mean: float, tick_ms: float) -> dict[str, object]:
    setting = {
        "ade_m": ade,
        "fde_m": None if ade is None else 2 * ade,
        "mr": 0.1,
        "tsr_0_5": tsr,
        "in_2_sigma": None,
        "ade_by_step_m": [None if ade is None else ade / 2, ade],
        "by_class": {name: {"ade_m": ade, "tsr_0_5": value, "mr": 0.0, "fde_m": None} for name, value in classes.items()},
    }
    return {
        "settings": {"individual": setting, "fusion": setting, "fusion_S": {"ade_m": 1.0, "fde_m": 2.0, "mr": None, "tsr_0_5": None}},
        "packets": {"sent": 10, "bytes_mean": bytes_mean},
        "runtime_ms": {"tick_p50": tick_ms},
    }


def test_sample_values_of_a_run() -> None:
    metrics = {
        "status": "complete",
        "vehicles": {
            "iv_0": _vehicle(0.4, 0.6, {"car": 0.5}, 600.0, 10.0),
            "iv_1": _vehicle(None, 0.8, {"car": 0.7, "pedestrian": 0.2}, 700.0, 20.0),
            "iv_2": _vehicle(0.2, 0.4, {}, 800.0, 90.0),
        },
        "channel": {"model_check": {"all": {"measured_p50_ms": 33.0}}},
    }
    sample = sample_values(metrics, "fusion")
    assert sample["metrics"]["ade_m"] == pytest.approx(0.3)  # iv_1 has no ADE: left out
    assert sample["metrics"]["tsr_0_5"] == pytest.approx(0.6)
    assert sample["by_class"]["car"]["tsr_0_5"] == pytest.approx(0.6) and sample["by_class"]["pedestrian"]["tsr_0_5"] == 0.2
    assert sample["by_node"] == {"S": {"ade_m": 1.0, "fde_m": 2.0, "in_2_sigma": pytest.approx(float("nan"), nan_ok=True)}}
    assert sample["ade_by_step_m"] == pytest.approx([0.15, 0.3])
    assert sample["system"] == {"packet_bytes": 700.0, "delay_ms": 33.0, "cycle_ms": 20.0}
    assert sample_values(metrics, "individual")["by_node"] == {}


def test_summarize_setting_over_seeds() -> None:
    samples = []
    for tsr in (0.5, 0.7):
        metrics = {"vehicles": {"iv_0": _vehicle(tsr, tsr, {"car": tsr}, 600.0, 10.0)}, "channel": {}}
        samples.append(sample_values(metrics, "fusion"))
    entry = summarize_setting(samples, "t")
    assert entry["n_seeds"] == 2 and entry["mean"]["tsr_0_5"] == pytest.approx(0.6)
    half = stats.t.ppf(0.975, 1) * np.std([0.5, 0.7], ddof=1) / math.sqrt(2)
    assert entry["ci95"]["tsr_0_5"] == pytest.approx([0.6 - half, 0.6 + half])
    assert entry["per_seed"]["tsr_0_5"] == [0.5, 0.7]
    assert entry["by_class"]["car"]["mean"]["tsr_0_5"] == pytest.approx(0.6)
    assert entry["by_node"]["S"]["n_seeds"] == 2
    assert entry["ade_by_step_m"]["mean"] == pytest.approx([0.3, 0.6])
    assert entry["system"]["mean"]["delay_ms"] is None and entry["system"]["mean"]["packet_bytes"] == 600.0
