"""Run results as `metrics.json`, a markdown report and a rich console table.

The default table fits 80 columns: one row per vehicle with its individual and fused forecasts
side by side (ADE, FDE, MR, TSR@0.5), a fleet-mean row and a one-line legend per setting. The
wide table (`--wide`, and metrics.md) has one row per vehicle and setting with every column,
the node breakdown, packets and cycle runtimes included.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from rich import box
from rich.console import Console
from rich.table import Table
from rich.text import Text

from launcher.evaluation.evaluate import BREAKDOWN_SETTINGS, attach_tracking
from launcher.lifecycle import VEHICLE_FINISHED, VEHICLE_LEFT

METRICS_FILE = "metrics.json"
MARKDOWN_FILE = "metrics.md"
_COLUMNS = (
    ("setting", "Setting"),
    ("ade_m", "ADE [m]"),
    ("fde_m", "FDE [m]"),
    ("mr", "MR"),
    ("tsr_0_5", "TSR@0.5"),
    ("n_gt", "GT"),
    ("n_matched", "matched"),
    ("in_2_sigma", "in 2σ"),
)
BREAKDOWN_MARK = "*"  # rows of the node breakdown in the tables
# One line per setting a run can report (the legend of the tables).
SETTING_LEGEND = {
    "individual": "each vehicle's own forecasts of what it perceives (its detect -> track -> predict stack alone)",
    "fusion": "the fused prediction map: local nodes (fused where their KF gate opened) and shared-only nodes, scored like individual",
    "fusion_delay": "fusion under the paper's channel delay and range (netem profile paper-delay)",
    "fusion_delay_drop": "fusion under the paper's delay, range and loss (netem profile paper-delay-drop)",
    **{f"{name}{BREAKDOWN_MARK}": text for name, text in BREAKDOWN_SETTINGS.items()},
}
LEGEND_FOOTNOTES = (
    (
        f"{BREAKDOWN_MARK} node breakdown (paper Table 3): ADE, FDE and the matched count on the ground truth matched to those "
        "nodes; MR and TSR do not apply (-)."
    ),
    (
        "in 2σ: share of the matched forecasts' steps whose truth lies inside the forecast's 2-sigma ellipse (86.5 % for calibrated "
        "variances)."
    ),
)


def _setting_label(setting: str) -> str:
    return setting + BREAKDOWN_MARK if setting in BREAKDOWN_SETTINGS else setting


def legend_lines(metrics: dict[str, Any]) -> list[str]:
    """One line per setting of the run's tables (in their order), then the footnotes."""
    seen: list[str] = []
    for vehicle in metrics["vehicles"].values():
        for setting in vehicle["settings"]:
            label = _setting_label(setting)
            if label not in seen:
                seen.append(label)
    lines = [f"{label}: {SETTING_LEGEND.get(label, 'fusion under the channel profile of the same name')}" for label in seen]
    return lines + list(LEGEND_FOOTNOTES)


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def _vehicle_label(vehicle_id: str, vehicle: dict[str, Any]) -> str:
    status = vehicle.get("status", VEHICLE_FINISHED)
    label = vehicle_id if status == VEHICLE_FINISHED else f"{vehicle_id} ({status.replace('_', ' ')})"
    if vehicle.get("join_s", 0.0) > 0.0 or status == VEHICLE_LEFT:  # lived for part of the run: its lifetime
        label += f" [{vehicle['join_s']:.1f}-{vehicle['leave_s']:.1f} s]"
    return label


# The default table: these metrics, each as individual | fused (the run's "fusion" setting).
SUMMARY_METRICS = (("ade_m", "ADE[m]"), ("fde_m", "FDE[m]"), ("mr", "MR"), ("tsr_0_5", "TSR@0.5"))
SUMMARY_SETTINGS = (("individual", "ind"), ("fusion", "fus"))
SUMMARY_HEADERS = (
    ["Vehicle"]
    + [f"{title}\n{short}" if k == 0 else f"\n{short}" for _, title in SUMMARY_METRICS for k, (_, short) in enumerate(SUMMARY_SETTINGS)]
    + ["GT"]
)
FLEET_MEAN_LABEL = "fleet mean"
VEHICLE_COLUMN_MAX = 12  # characters; a longer label (a partial lifetime) folds onto a second line
SUMMARY_LEGEND = {
    "individual": "ind = individual: each vehicle's own forecasts (its detect-track-predict alone)",
    "fusion": "fus = fusion: the fused map (local nodes, KF-gated fusion of shares; S nodes)",
}
SUMMARY_FOOTNOTES = (
    "MR: share of the ground truth without a matched forecast",
    "TSR@0.5: share with a final displacement within 0.5 m; GT: ground truth scored",
)


def _mean_defined(values: list[Any]) -> float | None:
    defined = [float(v) for v in values if v is not None]
    return sum(defined) / len(defined) if defined else None


def summary_rows(metrics: dict[str, Any]) -> list[list[str]]:
    """One row per vehicle, then the fleet mean (of the vehicles where a metric is defined; GT is
    their sum): each metric individual then fused ("-" where the run has no such setting)."""
    rows, columns = [], []
    for vehicle_id, vehicle in metrics["vehicles"].items():
        settings = vehicle["settings"]
        values = [settings.get(setting, {}).get(key) for key, _ in SUMMARY_METRICS for setting, _ in SUMMARY_SETTINGS]
        gt = settings.get("individual", {}).get("n_gt")
        columns.append(values + [gt])
        rows.append([_vehicle_label(vehicle_id, vehicle)] + [_short(v) for v in values] + [_count(gt)])
    if len(rows) > 1:
        means = [_mean_defined(list(column)) for column in zip(*(c[:-1] for c in columns), strict=True)]
        total_gt = sum(c[-1] for c in columns if c[-1] is not None)
        rows.append([FLEET_MEAN_LABEL] + [_short(v) for v in means] + [_count(total_gt)])
    return rows


def _short(value: float | None) -> str:
    """A metric in 5 characters: 3 decimals below 10, fewer above (metrics.json has them all)."""
    if value is None:
        return "-"
    digits = 3 if abs(value) < 10 else 2 if abs(value) < 100 else 1 if abs(value) < 1000 else 0
    return f"{value:.{digits}f}"


def _count(n: int | None) -> str:
    """A count in at most 5 characters (thousands as k from 100 000 on: a large fleet's total)."""
    if n is None:
        return "-"
    return str(n) if n < 100_000 else f"{n / 1000:.0f}k"


def summary_legend_lines(metrics: dict[str, Any]) -> list[str]:
    """One line per column group of the default table (and the channel the fused map met)."""
    lines = list(SUMMARY_LEGEND.values())
    profiles = [str(profile) for profile in (metrics.get("channel") or {}).get("profiles", [])]
    if any(profile != "none" for profile in profiles):
        lines.append(f"fus under the channel profile {', '.join(profiles)}")
    return lines + list(SUMMARY_FOOTNOTES)


def table_rows(metrics: dict[str, Any]) -> list[list[str]]:
    """The wide table: one row per vehicle and setting, every column."""
    rows = []
    for vehicle_id, vehicle in metrics["vehicles"].items():
        packets = vehicle.get("packets")
        runtime = vehicle.get("runtime_ms")
        label = _vehicle_label(vehicle_id, vehicle)
        # a vehicle without a final record (it died) has forecasts but no packet or runtime figures
        link = [f"{packets['sent']}/{packets['received']}", f"{packets['bytes_mean']:.0f}"] if packets else ["-", "-"]
        timing = [f"{runtime['individual_p50']:.2f}/{runtime.get('collaborative_p50', 0.0):.2f}"] if runtime else ["-"]
        for k, (setting, values) in enumerate(vehicle["settings"].items()):
            # the vehicle's packets and runtimes once, on its first row
            per_vehicle = link + timing if k == 0 else [""] * (len(link) + len(timing))
            rows.append([label, _setting_label(setting)] + [_fmt(values.get(key)) for key, _ in _COLUMNS[1:]] + per_vehicle)
    return rows


HEADERS = ["Vehicle"] + [title for _, title in _COLUMNS] + ["pkts sent/recv", "bytes/pkt", "p50 ind/collab [ms]"]


def tracking_lines(metrics: dict[str, Any]) -> list[str]:
    """One line per vehicle with its tracker's CLEAR MOT scores (empty if none were reported)."""
    lines = []
    for vehicle_id, vehicle in metrics["vehicles"].items():
        tracking = vehicle.get("tracking")
        if tracking:
            lines.append(
                f"{vehicle_id}: {tracking['detector']} + {tracking['tracker']}: MOTA {_fmt(tracking['mota'])}, "
                f"ID switches {tracking['id_switches']}, FN {tracking['false_negatives']}, FP {tracking['false_positives']}, "
                f"GT {tracking['gt_count']}, MOTP {_fmt(tracking['motp_m'])} m"
            )
    return lines


def timeline_lines(metrics: dict[str, Any]) -> list[str]:
    """One line per vehicle: its phase and compute latency, its deadlines, its clock's sync error,
    and how old the shares it used were (vehicle_agent/schedule.py)."""
    lines = []
    for vehicle_id, vehicle in metrics["vehicles"].items():
        cycle, deadlines, clock = vehicle.get("cycle"), vehicle.get("deadlines"), vehicle.get("clock")
        if not cycle or not deadlines:
            continue  # a run of an earlier version
        phase = cycle["phase_s"]
        phase_text = "aligned" if phase == "aligned" else f"phase {float(phase) * 1e3:.1f} ms"
        packets = vehicle.get("packets") or {}
        line = (
            f"{vehicle_id}: {phase_text}, latency median {cycle['latency_median_ms']:g} ms (sigma {cycle['latency_sigma']:g}); "
            f"{deadlines['frames']} frames, {deadlines['missed']} missed, start lag p95 {deadlines['lag_ms_p95']:.1f} ms; "
            f"shares used at age p50/p95 {packets.get('age_at_use_ms_p50', 0.0):.0f}/{packets.get('age_at_use_ms_p95', 0.0):.0f} ms"
        )
        if clock:
            line += f"; clock sync {clock['sync']}, error mean {clock['sync_error_ms_mean']:.3g} ms"
        lines.append(line)
    return lines


def channel_lines(metrics: dict[str, Any]) -> list[str]:
    """One line per vehicle with its packet budget and channel figures, and the model check per size class."""
    lines = []
    for vehicle_id, vehicle in metrics["vehicles"].items():
        packets = vehicle.get("packets")
        if not packets:
            continue  # no final record
        rejected = {reason: n for reason, n in packets.get("rejected", {}).items() if n}
        targets = packets.get("targets_mean", 0.0)
        per_target = packets["bytes_mean"] / targets if targets else 0.0
        lines.append(
            f"{vehicle_id}: {packets['bytes_mean']:.0f} B/packet (max {packets.get('bytes_max', 0)}), {per_target:.1f} B/target, "
            f"left out {packets.get('left_out_targets', 0)} targets; received {packets.get('received', 0)}, "
            f"dropped {packets.get('dropped', 0)}, out of range {packets.get('out_of_range', 0)}, "
            f"delay p50/p95 {packets.get('delay_ms_p50', 0.0):.1f}/{packets.get('delay_ms_p95', 0.0):.1f} ms, "
            f"rejected {rejected or 0}"
        )
    channels = metrics.get("channel") or {}
    # A comparison run holds one channel report per profile; a single run holds one report.
    reports = channels.items() if channels and "profiles" not in channels else [(", ".join(channels.get("profiles", [])), channels)]
    for name, report in reports:
        check = (report or {}).get("model_check") or {}
        for size_class, entry in check.get("classes", {}).items():
            if not entry.get("n"):
                continue
            lines.append(
                f"channel {name} {size_class} B: n {entry['n']}, delay p50 {_fmt(entry['measured_p50_ms'])} (model "
                f"{_fmt(entry['model_p50_ms'])}), "
                f"p95 {_fmt(entry['measured_p95_ms'])} (model {_fmt(entry['model_p95_ms'])}) ms, "
                f"drop rate {_fmt(entry['measured_drop_rate'])} (model {_fmt(entry['model_drop_rate'])}); "
                f"within the model: p50 {entry['p50_pass']}, p95 {entry['p95_pass']}, drops {entry['drop_pass']}"
            )
    return lines


def write_reports(metrics: dict[str, Any], run_dir: Path) -> None:
    attach_tracking(metrics, run_dir)
    # whole or not at all: a reader (an experiment resuming, a rescore) never sees half a file, and a
    # rescore interrupted while writing keeps the previous one
    partial = run_dir / f".{METRICS_FILE}.{os.getpid()}.partial"
    partial.write_text(json.dumps(metrics, indent=2) + "\n")
    os.replace(partial, run_dir / METRICS_FILE)
    summary_headers = [header.replace("\n", " ").strip() for header in SUMMARY_HEADERS]
    lines = [
        f"# {metrics['scenario']} - seed {metrics['seed']} - {metrics['mode']}",
        "",
        "| " + " | ".join(summary_headers) + " |",
        "|" + "---|" * len(summary_headers),
    ]
    lines += ["| " + " | ".join(row) + " |" for row in summary_rows(metrics)]
    lines += [""] + [f"- {line}" for line in summary_legend_lines(metrics)]
    lines += [
        "",
        "## Every setting",
        "",
        "| " + " | ".join(HEADERS) + " |",
        "|" + "---|" * len(HEADERS),
    ]
    lines += ["| " + " | ".join(row) + " |" for row in table_rows(metrics)]
    lines += ["", "Settings:", ""] + [f"- {line}" for line in legend_lines(metrics)]
    tracking = tracking_lines(metrics)
    if tracking:
        lines += ["", "Tracking (CLEAR MOT vs the ground truth in perception range):", ""] + [f"- {line}" for line in tracking]
    timeline = timeline_lines(metrics)
    if timeline:
        lines += ["", "Timelines (phase, compute latency, deadlines, clock):", ""] + [f"- {line}" for line in timeline]
    channel = channel_lines(metrics)
    if channel:
        lines += ["", "Packets and channel:", ""] + [f"- {line}" for line in channel]
    for warning in metrics.get("warnings", []):
        lines += ["", f"**Warning:** {warning}"]
    timing = metrics["timing"]
    lines += ["", f"wall {timing['wall_s']:.2f} s, simulated {timing['sim_s']:.2f} s, start-up {timing['startup_s']:.2f} s"]
    (run_dir / MARKDOWN_FILE).write_text("\n".join(lines) + "\n")


def print_table(metrics: dict[str, Any], console: Console, wide: bool = False) -> None:
    """The run's results on the console: the 80-column summary, or with `wide` every setting and column."""
    title = f"{metrics['scenario']}  seed {metrics['seed']}  {metrics['mode']}"
    if wide:
        table = Table(title=title)
        for header in HEADERS:
            table.add_column(Text(header), justify="left" if header in ("Vehicle", "Setting") else "right")
        for row in table_rows(metrics):
            table.add_row(*row)
        legend = legend_lines(metrics)
    else:
        rows = summary_rows(metrics)
        table = Table(title=title, box=box.SIMPLE_HEAD, padding=0, pad_edge=False)
        for column, header in enumerate(SUMMARY_HEADERS):
            # every cell's width stated, the gap to the left included: at 80 columns nothing is cut
            # (a long vehicle label folds); an individual column starts a pair, a wider gap
            widest = max([len(line) for line in header.split("\n")] + [len(row[column]) for row in rows])
            if column == 0:
                table.add_column(Text(header), justify="left", overflow="fold", width=min(widest, VEHICLE_COLUMN_MAX))
            else:  # Text: "[m]" is no markup
                gap = 1 if column % 2 == 1 else 0  # beside the box's own one-space divider
                table.add_column(Text(header), justify="right", no_wrap=True, width=widest + gap)
        for k, row in enumerate(rows):
            table.add_row(*row, end_section=len(rows) > 1 and k == len(rows) - 2)
        legend = summary_legend_lines(metrics)
    console.print(table)
    for line in legend:
        console.print(line, markup=False, highlight=False)
    if wide:
        for line in tracking_lines(metrics):
            console.print(f"tracking {line}")
        for line in timeline_lines(metrics):
            console.print(line, markup=False, highlight=False)
        for line in channel_lines(metrics):
            console.print(line, markup=False, highlight=False)
    else:
        console.print("(every setting, packets and runtimes: launch-scenario score RUN_DIR --wide)", highlight=False)
    timing = metrics["timing"]
    speed = timing["sim_s"] / max(timing["wall_s"] - timing["startup_s"], 1e-9)
    console.print(
        f"wall {timing['wall_s']:.2f} s | simulated {timing['sim_s']:.2f} s | start-up {timing['startup_s']:.2f} s | {speed:.1f}x real time"
    )
