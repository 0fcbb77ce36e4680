"""An experiment's report.md and plots, from its experiment.json content (launcher/evaluation/aggregate.py).

The tables are laid out as the paper's: settings as rows, metrics as columns, each cell the mean
over seeds with its 95 % interval (`mean ± half-width` for the t interval, `mean [lo, hi]` for
the bootstrap one, which need not be symmetric). Plots (matplotlib PNGs): ADE per horizon step
(one line per setting, CI band), per-class bars with CI whiskers, and per sweep its metrics
against the swept value (delay_scale, clock error, number of IVs, ...).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: experiments write files, never open windows

import matplotlib.pyplot as plt
import numpy as np

from launcher.evaluation.aggregate import METRICS, NODE_METRICS, SYSTEM_METRICS

REPORT_FILE = "report.md"
ADE_BY_STEP_FILE = "ade_by_step.png"
BY_CLASS_FILE = "by_class.png"
HEADERS = {
    "ade_m": "ADE [m]",
    "fde_m": "FDE [m]",
    "mr": "MR",
    "tsr_0_5": "TSR@0.5",
    "in_2_sigma": "in 2σ",
    "packet_bytes": "packet [B]",
    "delay_ms": "delay [ms]",
    "cycle_ms": "cycle [ms]",
}
NODE_LEGEND = {
    "L_ego": "L nodes that received shares, their own forecast",
    "L_fused": "the same nodes, fused",
    "S": "S nodes (known from shares only), fused",
}


def sweep_plot_file(name: str) -> str:
    return f"sweep_{name}.png"


def format_estimate(mean: float | None, ci: Sequence[float | None], interval: str, digits: int = 3) -> str:
    """`0.354 ± 0.012` (t), `0.354 [0.341, 0.369]` (bootstrap), `0.354` without an interval, `-` without a mean."""
    if mean is None:
        return "-"
    lo, hi = ci
    if lo is None or hi is None:
        return f"{mean:.{digits}f}"
    if interval == "t":
        return f"{mean:.{digits}f} ± {(hi - lo) / 2:.{digits}f}"
    return f"{mean:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def _row(entry: Mapping[str, Any], names: Sequence[str], interval: str, digits: int = 3) -> list[str]:
    return [format_estimate(entry["mean"].get(m), entry["ci95"].get(m, [None, None]), interval, digits) for m in names]


def main_table(results: Mapping[str, Any]) -> list[str]:
    """The paper's table: one row per setting, ADE, FDE, MR, TSR_0.5, 2-sigma calibration and the number of seeds."""
    interval = results["interval"]
    rows = [[name, *_row(entry, METRICS, interval), str(entry["n_seeds"])] for name, entry in results["settings"].items()]
    return _table(["setting", *(HEADERS[m] for m in METRICS), "seeds"], rows)


def render_report(results: Mapping[str, Any]) -> str:
    interval = results["interval"]
    interval_text = "Student's t" if interval == "t" else "percentile bootstrap"
    settings = results["settings"]
    lines = [
        "# Experiment results",
        "",
        f"{results['source']}: scenarios {', '.join(results['scenarios'])}; seeds {', '.join(map(str, results['seeds']))}.",
        (
            f"Each cell: mean over the samples (one per scenario and seed) ± its {results['confidence']:.0%} {interval_text} interval. "
            "A sample's value is the mean over the vehicles that define the metric."
        ),
        "",
        "## Main table",
        "",
        *main_table(results),
        "",
    ]
    legend = [
        f"- {name}: reports the run's `{entry['report']}` setting; {_recipe_text(entry['recipe'])}" for name, entry in settings.items()
    ]
    lines += legend + [""]
    if "recovery_ratio" in results or results.get("recovery_ratio_by_setting"):
        lines += [
            "## Occlusion-recovery ratio",
            "",
            (
                "(TSR_setting - TSR_individual) / (TSR_no_occlusion - TSR_individual) per sample: the share of what occlusion "
                "cost that fusion wins back (samples whose denominator is zero are excluded and counted)."
            ),
            "",
        ]
        rows = [
            [name, format_estimate(r["mean"], r["ci95"], interval), str(r["n_seeds"]), str(r["n_excluded"])]
            for name, r in results.get("recovery_ratio_by_setting", {}).items()
        ]
        lines += _table(["setting", "recovery ratio", "seeds", "excluded"], rows) + [""]
    class_rows = [
        [name, cls, *_row(entry, METRICS[:4], interval), str(entry["n_seeds"])]
        for name, setting in settings.items()
        for cls, entry in setting["by_class"].items()
    ]
    if class_rows:
        lines += ["## Per object class", "", *_table(["setting", "class", *(HEADERS[m] for m in METRICS[:4]), "seeds"], class_rows), ""]
    node_rows = [
        [name, node, *_row(entry, NODE_METRICS, interval), str(entry["n_seeds"])]
        for name, setting in settings.items()
        for node, entry in setting["by_node"].items()
    ]
    if node_rows:
        lines += [
            "## Per node category (paper Table 3)",
            "",
            "Scored on the ground truth matched to those nodes only (so MR and TSR do not apply). "
            + "; ".join(f"{k}: {v}" for k, v in NODE_LEGEND.items())
            + ".",
            "",
            *_table(["setting", "nodes", *(HEADERS[m] for m in NODE_METRICS), "seeds"], node_rows),
            "",
        ]
    lines += [
        "## Packets, delays, runtimes",
        "",
        (
            "packet: the fleet's median of the vehicles' mean packet size; delay: the median channel delay of the run's delivered "
            "packets (only where a channel model ran); cycle: the fleet's median of the vehicles' median tick."
        ),
        "",
        *_table(
            ["setting", *(HEADERS[m] for m in SYSTEM_METRICS)],
            [[name, *_row(s["system"], SYSTEM_METRICS, interval, digits=1)] for name, s in settings.items()],
        ),
        "",
    ]
    for name, sweep in results.get("sweeps", {}).items():
        rows = [
            [_value(settings[s]["sweep"]["value"]), *_row(settings[s], METRICS[:4], interval), str(settings[s]["n_seeds"])]
            for s in sweep["settings"]
        ]
        lines += [
            f"## Sweep {name}: `{sweep['key']}` of setting {sweep['setting']}",
            "",
            *_table([sweep["key"].split(".")[-1], *(HEADERS[m] for m in METRICS[:4]), "seeds"], rows),
            "",
            f"![{name}]({sweep_plot_file(name)})",
            "",
        ]
    lines += [f"![ADE per horizon step]({ADE_BY_STEP_FILE})", ""]
    if class_rows:
        lines += [f"![per class]({BY_CLASS_FILE})", ""]
    incomplete = results.get("incomplete", [])
    lines += [f"Cells: {len(results.get('cells', {}))}, incomplete (left out): {', '.join(incomplete) if incomplete else 'none'}.", ""]
    return "\n".join(lines)


def _value(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _recipe_text(recipe: Mapping[str, Any]) -> str:
    parts = [f"--{key} {value}" for key, value in recipe.items() if key not in ("fleet", "netem", "scenario_options")]
    if "netem" in recipe:
        parts.append(f"--netem {recipe['netem'] if isinstance(recipe['netem'], str) else 'a profile table'}")
    if "fleet" in recipe:
        parts.append("an inline fleet table")
    if "scenario_options" in recipe:
        parts.append("scenario options " + "&".join(f"{k}={v}" for k, v in recipe["scenario_options"].items()))
    return " ".join(parts)


def _bounds(entry: Mapping[str, Any], metric: str) -> tuple[float, float, float]:
    mean = entry["mean"].get(metric)
    lo, hi = entry["ci95"].get(metric, [None, None])
    as_float = lambda v: math.nan if v is None else float(v)
    return as_float(mean), as_float(lo), as_float(hi)


def plot_ade_by_step(results: Mapping[str, Any], path: Path) -> None:
    """ADE at each horizon step, one line per setting with its CI band."""
    fig, ax = plt.subplots(figsize=(6.5, 4.0))
    for name, setting in results["settings"].items():
        by_step = setting["ade_by_step_m"]
        mean = np.array([math.nan if v is None else v for v in by_step["mean"]], dtype=np.float64)
        if not np.isfinite(mean).any():
            continue
        ci = np.array([[math.nan if v is None else v for v in pair] for pair in by_step["ci95"]], dtype=np.float64).reshape(-1, 2)
        steps = np.arange(1, mean.size + 1)
        (line,) = ax.plot(steps, mean, marker=".", label=name)
        ax.fill_between(steps, ci[:, 0], ci[:, 1], color=line.get_color(), alpha=0.2)
    ax.set_xlabel("horizon step")
    ax.set_ylabel("ADE [m]")
    ax.set_title(f"ADE per horizon step (mean, {results['confidence']:.0%} CI band)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_by_class(results: Mapping[str, Any], path: Path, metrics: Sequence[str] = ("tsr_0_5", "ade_m")) -> None:
    """Per class, one bar per setting (mean) with CI whiskers, one panel per metric."""
    settings = results["settings"]
    classes: list[str] = []
    for setting in settings.values():
        classes += [c for c in setting["by_class"] if c not in classes]
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.5 * len(metrics) + 1.0, 4.0), squeeze=False)
    width = 0.8 / max(len(settings), 1)
    for ax, metric in zip(axes[0], metrics, strict=True):
        for k, (name, setting) in enumerate(settings.items()):
            values = np.array([_bounds(setting["by_class"][c], metric) if c in setting["by_class"] else (math.nan,) * 3 for c in classes])
            values = values.reshape(-1, 3)
            x = np.arange(len(classes)) - 0.4 + width * (k + 0.5)
            errors = np.abs(values[:, 1:].T - values[:, 0])
            ax.bar(x, values[:, 0], width, yerr=np.nan_to_num(errors), capsize=3, label=name)
        ax.set_xticks(range(len(classes)), classes)
        ax.set_ylabel(HEADERS[metric])
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize="small")
    fig.suptitle(f"per object class (mean, {results['confidence']:.0%} CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_sweep(results: Mapping[str, Any], name: str, path: Path, metrics: Sequence[str] = ("tsr_0_5", "ade_m")) -> None:
    """A sweep's metrics against its values (numeric values on their own scale, others as categories), CI error bars."""
    sweep = results["sweeps"][name]
    settings = [results["settings"][s] for s in sweep["settings"]]
    values = [s["sweep"]["value"] for s in settings]
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    x = np.array(values, dtype=np.float64) if numeric else np.arange(len(values), dtype=np.float64)
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.5 * len(metrics), 3.8), squeeze=False)
    for ax, metric in zip(axes[0], metrics, strict=True):
        bounds = np.array([_bounds(s, metric) for s in settings]).reshape(-1, 3)
        errors = np.nan_to_num(np.abs(bounds[:, 1:].T - bounds[:, 0]))
        ax.errorbar(x, bounds[:, 0], yerr=errors, marker="o", capsize=4)
        if not numeric:
            ax.set_xticks(x, [str(v) for v in values])
        ax.set_xlabel(sweep["key"].split(".")[-1])
        ax.set_ylabel(HEADERS[metric])
        ax.grid(alpha=0.3)
    fig.suptitle(f"{name}: setting {sweep['setting']}, {sweep['key']} (mean, {results['confidence']:.0%} CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_experiment_report(results: Mapping[str, Any], out: Path) -> None:
    """report.md and the plots into `out`."""
    (out / REPORT_FILE).write_text(render_report(results))
    plot_ade_by_step(results, out / ADE_BY_STEP_FILE)
    if any(setting["by_class"] for setting in results["settings"].values()):
        plot_by_class(results, out / BY_CLASS_FILE)
    for name in results.get("sweeps", {}):
        plot_sweep(results, name, out / sweep_plot_file(name))
