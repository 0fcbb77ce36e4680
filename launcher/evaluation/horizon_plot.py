"""`ade_by_step.png`: how a run's displacement error grows over the forecast horizon, individual
vs fusion (metrics.json's per-step ADE of every vehicle's settings; thin lines per vehicle, thick
the fleet mean over the vehicles that scored the step)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: runs write files, never open windows

import matplotlib.pyplot as plt
import numpy as np

ADE_BY_STEP_FILE = "ade_by_step.png"
HORIZON_SETTINGS = {"individual": "tab:blue", "fusion": "tab:orange"}


def ade_by_step(metrics: dict[str, Any], setting: str) -> dict[str, np.ndarray]:
    """vehicle -> (H,) mean displacement error per horizon step in `setting` (NaN: not scored)."""
    curves = {}
    for vehicle, entry in metrics.get("vehicles", {}).items():
        steps = (entry.get("settings") or {}).get(setting, {}).get("ade_by_step_m") or []
        if steps:
            curves[vehicle] = np.array([np.nan if value is None else value for value in steps], dtype=np.float64)
    return curves


def fleet_mean(curves: dict[str, np.ndarray]) -> np.ndarray:
    """(H,) mean over the vehicles of the steps each scored (curves may differ in length)."""
    if not curves:
        return np.zeros(0)
    horizon = max(curve.size for curve in curves.values())
    stacked = np.full((len(curves), horizon), np.nan)
    for row, curve in enumerate(curves.values()):
        stacked[row, : curve.size] = curve
    scored = np.isfinite(stacked)
    counts = scored.sum(axis=0)
    return np.where(counts > 0, np.where(scored, stacked, 0.0).sum(axis=0) / np.maximum(counts, 1), np.nan)


def plot_ade_by_step(metrics: dict[str, Any], path: Path, step_s: float | None) -> bool:
    """Write the plot to `path`; False (nothing written) when no setting has a per-step ADE.
    step_s: the forecasts' time step (x axis in seconds), None: in steps."""
    drawn = {setting: ade_by_step(metrics, setting) for setting in HORIZON_SETTINGS}
    if not any(drawn.values()):
        return False
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for setting, curves in drawn.items():
        color = HORIZON_SETTINGS[setting]
        for curve in curves.values():
            ax.plot(_x(curve.size, step_s), curve, color=color, lw=0.6, alpha=0.35)
        mean = fleet_mean(curves)
        if mean.size:
            ax.plot(_x(mean.size, step_s), mean, color=color, lw=2.0, marker=".", label=f"{setting} (fleet mean of {len(curves)})")
    ax.set_xlabel("forecast horizon [s]" if step_s else "forecast step")
    ax.set_ylabel("displacement error [m]")
    ax.set_title("ADE by horizon step (thin: per vehicle)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def _x(n_steps: int, step_s: float | None) -> np.ndarray:
    steps = np.arange(1, n_steps + 1, dtype=np.float64)
    return steps * step_s if step_s else steps
