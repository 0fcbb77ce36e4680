"""An experiment's report.md and plots, from a hand-made experiment.json."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.image
import numpy as np

from launcher.evaluation.experiment_report import (
    ADE_BY_STEP_FILE,
    BY_CLASS_FILE,
    format_estimate,
    main_table,
    render_report,
    sweep_plot_file,
    write_experiment_report,
)


def _entry(tsr: float, half: float, sweep: tuple[str, Any] | None = None) -> dict[str, Any]:
    metrics = {"ade_m": 0.3, "fde_m": 0.8, "mr": 0.1, "tsr_0_5": tsr, "in_2_sigma": None}
    summary = {
        "n_seeds": 3,
        "mean": metrics,
        "ci95": {m: ([v - half, v + half] if v is not None else [None, None]) for m, v in metrics.items()},
    }
    entry: dict[str, Any] = {
        "report": "fusion",
        "recipe": {"mode": "lockstep", "fusion": "gp", "netem": "none"},
        **summary,
        "by_class": {"car": summary, "pedestrian": {**summary, "n_seeds": 2}},
        "by_node": {"S": {"n_seeds": 3, "mean": {"ade_m": 0.5, "fde_m": 1.1, "in_2_sigma": 0.6}, "ci95": {"ade_m": [0.4, 0.6]}}},
        "ade_by_step_m": {"mean": [0.1, 0.2, 0.4], "ci95": [[0.05, 0.15], [0.15, 0.25], [0.3, 0.5]]},
        "system": {"mean": {"packet_bytes": 640.25, "delay_ms": None, "cycle_ms": 12.0}, "ci95": {"packet_bytes": [630.25, 650.25]}},
    }
    if sweep is not None:
        entry["sweep"] = {"name": sweep[0], "value": sweep[1]}
    return entry


def _results(interval: str = "t") -> dict[str, Any]:
    return {
        "source": "preset paper",
        "scenarios": ["builtin:urban"],
        "seeds": [0, 1, 2],
        "interval": interval,
        "confidence": 0.95,
        "settings": {
            "individual": _entry(0.55, 0.02),
            "fusion": _entry(0.65, 0.03),
            "delay_scale=0.5": _entry(0.64, 0.01, ("delay_scale", 0.5)),
            "delay_scale=2": _entry(0.60, 0.04, ("delay_scale", 2.0)),
        },
        "recovery_ratio": {"mean": 0.58, "ci95": [0.5, 0.66], "n_seeds": 3, "n_excluded": 0},
        "recovery_ratio_by_setting": {"fusion": {"mean": 0.58, "ci95": [0.5, 0.66], "n_seeds": 3, "n_excluded": 1}},
        "sweeps": {
            "delay_scale": {
                "setting": "fusion",
                "key": "netem.model.delay_scale",
                "values": [0.5, 2.0],
                "settings": ["delay_scale=0.5", "delay_scale=2"],
            }
        },
        "cells": {"a": {}, "b": {}},
        "incomplete": ["b"],
    }


def test_estimates_say_their_interval() -> None:
    assert format_estimate(0.6543, [0.6243, 0.6843], "t") == "0.654 ± 0.030"
    assert format_estimate(0.6543, [0.61, 0.67], "bootstrap") == "0.654 [0.610, 0.670]"
    assert format_estimate(0.6543, [None, None], "t") == "0.654"
    assert format_estimate(None, [None, None], "t") == "-"


def test_main_table_has_settings_as_rows_and_metrics_as_columns() -> None:
    table = main_table(_results())
    assert table[0] == "| setting | ADE [m] | FDE [m] | MR | TSR@0.5 | in 2σ | seeds |"
    assert table[2] == "| individual | 0.300 ± 0.020 | 0.800 ± 0.020 | 0.100 ± 0.020 | 0.550 ± 0.020 | - | 3 |"
    assert table[3].startswith("| fusion | 0.300 ± 0.030 |") and len(table) == 6


def test_report_sections_hold_the_numbers() -> None:
    report = render_report(_results())
    assert "Student's t interval" in report
    assert "| fusion | 0.580 ± 0.080 | 3 | 1 |" in report  # recovery ratio, with its excluded sample
    assert "| fusion | pedestrian | 0.300 ± 0.030 | 0.800 ± 0.030 | 0.100 ± 0.030 | 0.650 ± 0.030 | 2 |" in report
    assert "| fusion | S | 0.500 ± 0.100 | 1.100 | 0.600 | 3 |" in report
    assert "| individual | 640.2 ± 10.0 | - | 12.0 |" in report
    assert "## Sweep delay_scale: `netem.model.delay_scale` of setting fusion" in report
    assert "| 2 | 0.300 ± 0.040 | 0.800 ± 0.040 | 0.100 ± 0.040 | 0.600 ± 0.040 | 3 |" in report
    assert "incomplete (left out): b" in report
    assert "0.650 [0.620, 0.680]" in render_report(_results("bootstrap"))


def test_plots_are_drawn(tmp_path: Path) -> None:
    write_experiment_report(_results(), tmp_path)
    for name in (ADE_BY_STEP_FILE, BY_CLASS_FILE, sweep_plot_file("delay_scale")):
        image = matplotlib.image.imread(tmp_path / name)
        assert image.shape[0] > 200 and np.std(image[..., :3]) > 0.05  # a drawn figure, not a blank canvas
    assert (tmp_path / "report.md").read_text() == render_report(_results())
