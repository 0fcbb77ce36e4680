"""PNG figures of a run (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: runs write files, never open windows

import matplotlib.pyplot as plt
import numpy as np

RUNTIME_BOXPLOT_FILE = "runtime_boxplot.png"


# A cycle that waited longer than this for the compiled kernels to load is a warm-up cycle: it is
# left out of the runtime box plot (and counted in its title), which would otherwise show loading.
KERNEL_WAIT_THRESHOLD_MS = 1.0


def plot_runtime_boxplot(samples_ms: dict[str, dict[str, np.ndarray]], path: Path) -> int:
    """Per-tick runtime of the individual and the collaborative cycle per vehicle (paper Fig. 3).

    samples_ms: vehicle -> {"individual": (T,), "collaborative": (C,), and optionally
    "collaborative_kernel_wait": (C,)} milliseconds. Collaborative cycles that waited for the
    compiled kernels to load are left out (the title says how many). Returns that number.
    """
    vehicles = sorted(samples_ms)
    fig, ax = plt.subplots(figsize=(max(4.0, 1.8 * len(vehicles) + 1.5), 4.0))
    data, positions, colors = [], [], []
    warm_up_cycles = 0
    for k, vehicle in enumerate(vehicles):
        samples = samples_ms[vehicle]
        for offset, (kind, color) in zip((-0.2, 0.2), (("individual", "tab:blue"), ("collaborative", "tab:orange"))):
            values = np.asarray(samples.get(kind, np.zeros(0)), dtype=np.float64)
            wait = np.asarray(samples.get(f"{kind}_kernel_wait", np.zeros(0)), dtype=np.float64)
            if wait.shape == values.shape:
                loading = wait > KERNEL_WAIT_THRESHOLD_MS
                warm_up_cycles += int(loading.sum())
                values = values[~loading]
            data.append(values if values.size else np.array([np.nan]))
            positions.append(k + offset)
            colors.append(color)
    boxes = ax.boxplot(data, positions=positions, widths=0.35, patch_artist=True, showmeans=True, showfliers=False)
    for patch, color in zip(boxes["boxes"], colors):
        patch.set_facecolor(color)
        patch.set_alpha(0.6)
    ax.set_xticks(range(len(vehicles)), vehicles)
    ax.set_ylabel("per-tick runtime [ms]")
    title = "individual vs collaborative cycle"
    if warm_up_cycles:
        title += f"\n({warm_up_cycles} cycle(s) waiting for the compiled kernels to load left out)"
    ax.set_title(title)
    ax.legend([boxes["boxes"][0], boxes["boxes"][1]] if len(boxes["boxes"]) > 1 else [], ["individual", "collaborative"], loc="upper left")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return warm_up_cycles
