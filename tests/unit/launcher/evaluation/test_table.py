"""The run's results table: the default fits 80 columns, individual and fused side by side with a
fleet-mean row; --wide has every setting and column, each vehicle's packets and runtimes once."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console

from launcher.evaluation.report import FLEET_MEAN_LABEL, print_table, summary_rows, table_rows, write_reports


def _setting(ade: float, fde: float, mr: float | None, tsr: float | None, n_gt: int) -> dict[str, Any]:
    return {"ade_m": ade, "fde_m": fde, "mr": mr, "tsr_0_5": tsr, "n_gt": n_gt, "n_matched": n_gt // 2, "in_2_sigma": 0.86}


def _metrics(n_vehicles: int = 4, fusion: bool = True) -> dict[str, Any]:
    vehicles = {}
    for k in range(n_vehicles):
        settings = {"individual": _setting(0.3 + k, 1.25 + k, 0.5, 0.4, 100 + k)}
        if fusion:
            settings |= {
                "fusion": _setting(0.25 + k, 1.0 + k, 0.125, 0.5, 100 + k),
                "fusion_L_ego": _setting(0.1, 0.2, None, None, 20),
                "fusion_S": _setting(0.9, 1.8, None, None, 30),
            }
        vehicles[f"iv_{k}"] = {
            "status": "left" if k == 3 else "finished",
            "join_s": 0.0,
            "leave_s": 22.5,
            "settings": settings,
            "packets": {"sent": 250, "received": 740, "bytes_mean": 431.0},
            "runtime_ms": {"individual_p50": 2.31, "collaborative_p50": 4.56},
        }
    return {
        "scenario": "builtin:urban",
        "seed": 7,
        "mode": "lockstep",
        "timing": {"wall_s": 40.0, "sim_s": 25.0, "startup_s": 3.0},
        "channel": {"profiles": ["paper-delay"] if fusion else ["none"]},
        "vehicles": vehicles,
    }


def _rendered(metrics: dict[str, Any], wide: bool = False, width: int = 80) -> str:
    console = Console(width=width, file=io.StringIO(), record=True)
    print_table(metrics, console, wide)
    return console.export_text()


@pytest.mark.parametrize("fusion", [True, False], ids=["fusion", "individual-only"])
def test_the_default_table_fits_80_columns_and_cuts_nothing(fusion: bool) -> None:
    text = _rendered(_metrics(fusion=fusion))
    assert max(len(line.rstrip()) for line in text.splitlines()) <= 80
    assert "…" not in text
    for header in ("ADE[m]", "FDE[m]", "MR", "TSR@0.5", "ind", "fus", "GT"):
        assert header in text
    lines = text.splitlines()
    iv_0 = next(line for line in lines if line.lstrip().startswith("iv_0"))
    expected = ["0.300", "0.250", "1.250", "1.000", "0.500", "0.125", "0.400", "0.500", "100"] if fusion else None
    if expected:
        assert iv_0.split()[1:] == expected
    else:
        assert iv_0.split()[1:] == ["0.300", "-", "1.250", "-", "0.500", "-", "0.400", "-", "100"]
    assert "iv_3 (left)" in text and "[0.0-22.5 s]" in text  # a partial lifetime folds, whole
    assert "fusion_L_ego" not in text and "431" not in text  # the breakdown and packets: --wide
    assert ("paper-delay" in text) == fusion


def test_the_fleet_mean_row_averages_the_vehicles_and_sums_their_ground_truth() -> None:
    rows = summary_rows(_metrics())
    mean = rows[-1]
    assert mean[0] == FLEET_MEAN_LABEL
    assert mean[1] == "1.800" and mean[2] == "1.750" and mean[-1] == str(100 + 101 + 102 + 103)
    assert len(summary_rows(_metrics(n_vehicles=1))) == 1  # one vehicle: no mean row


def test_a_large_fleet_still_fits_80_columns() -> None:
    metrics = _metrics(n_vehicles=32)
    for vehicle in metrics["vehicles"].values():
        vehicle["settings"]["individual"]["n_gt"] = 99_999
    text = _rendered(metrics)
    assert max(len(line.rstrip()) for line in text.splitlines()) <= 80 and "…" not in text
    assert summary_rows(metrics)[-1][-1] == "3200k"


def test_the_wide_table_has_every_setting_with_each_vehicles_packets_once() -> None:
    rows = table_rows(_metrics())
    iv_0 = [row for row in rows if row[0] == "iv_0"]
    assert [row[1] for row in iv_0] == ["individual", "fusion", "fusion_L_ego*", "fusion_S*"]
    assert iv_0[0][-3:] == ["250/740", "431", "2.31/4.56"] and all(row[-3:] == ["", "", ""] for row in iv_0[1:])
    text = _rendered(_metrics(), wide=True, width=200)
    assert "fusion_S*" in text and "ADE [m]" in text


def test_metrics_md_has_the_summary_and_every_setting(tmp_path: Path) -> None:
    write_reports(_metrics(), tmp_path)
    markdown = (tmp_path / "metrics.md").read_text()
    assert "| Vehicle | ADE[m] ind | fus |" in markdown and f"| {FLEET_MEAN_LABEL} |" in markdown
    assert "## Every setting" in markdown and "fusion_S*" in markdown


def test_every_legend_line_fits_80_columns() -> None:
    from launcher.evaluation.report import summary_legend_lines

    assert all(len(line) <= 80 for line in summary_legend_lines(_metrics()))
