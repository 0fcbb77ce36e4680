"""PNG figures of a run (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: runs write files, never open windows

import matplotlib.pyplot as plt
import numpy as np

RUNTIME_BOXPLOT_FILE = "runtime_boxplot.png"


def plot_runtime_boxplot(samples_ms: dict[str, dict[str, np.ndarray]], path: Path) -> None:
    """Per-tick runtime of the individual and the collaborative cycle per vehicle (paper Fig. 3).

    samples_ms: vehicle -> {"individual": (T,), "collaborative": (T,)} milliseconds.
    """
    vehicles = sorted(samples_ms)
    fig, ax = plt.subplots(figsize=(max(4.0, 1.8 * len(vehicles) + 1.5), 4.0))
    data, positions, colors = [], [], []
    for k, vehicle in enumerate(vehicles):
        for offset, (kind, color) in zip((-0.2, 0.2), (("individual", "tab:blue"), ("collaborative", "tab:orange"))):
            values = np.asarray(samples_ms[vehicle].get(kind, np.zeros(0)), dtype=np.float64)
            data.append(values if values.size else np.array([np.nan]))
            positions.append(k + offset)
            colors.append(color)
    boxes = ax.boxplot(data, positions=positions, widths=0.35, patch_artist=True, showmeans=True, showfliers=False)
    for patch, color in zip(boxes["boxes"], colors):
        patch.set_facecolor(color)
        patch.set_alpha(0.6)
    ax.set_xticks(range(len(vehicles)), vehicles)
    ax.set_ylabel("per-tick runtime [ms]")
    ax.set_title("individual vs collaborative cycle")
    ax.legend([boxes["boxes"][0], boxes["boxes"][1]] if len(boxes["boxes"]) > 1 else [], ["individual", "collaborative"], loc="upper left")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
