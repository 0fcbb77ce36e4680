"""Run results as `metrics.json`, a markdown table and a rich console table."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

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
)


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def table_rows(metrics: dict[str, Any]) -> list[list[str]]:
    rows = []
    for vehicle_id, vehicle in metrics["vehicles"].items():
        packets = vehicle["packets"]
        runtime = vehicle["runtime_ms"]
        for setting, values in vehicle["settings"].items():
            rows.append(
                [vehicle_id]
                + [setting]
                + [_fmt(values[key]) for key, _ in _COLUMNS[1:]]
                + [f"{packets['sent']}/{packets['received']}", f"{packets['bytes_mean']:.0f}", f"{runtime['individual_p50']:.2f}/{runtime.get('collaborative_p50', 0.0):.2f}"]
            )
    return rows


HEADERS = ["Vehicle"] + [title for _, title in _COLUMNS] + ["pkts sent/recv", "bytes/pkt", "p50 ind/collab [ms]"]


def write_reports(metrics: dict[str, Any], run_dir: Path) -> None:
    (run_dir / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + "\n")
    lines = [
        f"# {metrics['scenario']} - seed {metrics['seed']} - {metrics['mode']}",
        "",
        "| " + " | ".join(HEADERS) + " |",
        "|" + "---|" * len(HEADERS),
    ]
    lines += ["| " + " | ".join(row) + " |" for row in table_rows(metrics)]
    timing = metrics["timing"]
    lines += ["", f"wall {timing['wall_s']:.2f} s, simulated {timing['sim_s']:.2f} s, start-up {timing['startup_s']:.2f} s"]
    (run_dir / MARKDOWN_FILE).write_text("\n".join(lines) + "\n")


def print_table(metrics: dict[str, Any], console: Console) -> None:
    table = Table(title=f"{metrics['scenario']}  seed {metrics['seed']}  {metrics['mode']}")
    for header in HEADERS:
        table.add_column(header, justify="left" if header in ("Vehicle", "Setting") else "right")
    for row in table_rows(metrics):
        table.add_row(*row)
    console.print(table)
    timing = metrics["timing"]
    speed = timing["sim_s"] / max(timing["wall_s"] - timing["startup_s"], 1e-9)
    console.print(f"wall {timing['wall_s']:.2f} s | simulated {timing['sim_s']:.2f} s | start-up {timing['startup_s']:.2f} s | {speed:.1f}x real time")
