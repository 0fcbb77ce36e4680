"""Bird's-eye pictures of one IV's world (matplotlib, Agg): a frame (`draw_frame`), key-frame PNGs
of a run (`write_key_frames`, every run writes them) and the animation (`write_animation`, MP4
through imageio-ffmpeg's ffmpeg or GIF through Pillow; `launch-scenario view`).

Everything drawn comes from a `ViewFrame` (launcher/evaluation/scene_view.py); `draw_frame`
returns its artists by kind, so tests can check what went on the picture.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: runs write files, never open windows

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.collections import EllipseCollection, LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch

from launcher.evaluation.scene_view import VehicleView, ViewFrame
from vehicle_agent.scenario.model import RoadLayout

VIEWS_DIR = "views"  # key frames in the run directory
# One colour per kind of thing drawn; the S colour is checked on the pixels by the tests.
COLORS = {
    "road": "#d9d9d9",
    "sidewalk": "#efe9dc",
    "lane": "#ffffff",
    "ground_truth": "#7f7f7f",
    "detected": "#1f77b4",
    "occluded": "#d62728",
    "ego": "#2ca02c",
    "iv": "#9467bd",
    "forecast": "#1f77b4",
    "fused": "#ff7f0e",
    "shared_only": "#e377c2",
}
SHARED_MARKER_SIZE = 9.0  # points: the Category S marker (large enough to find on a key frame)
ELLIPSE_STEPS = 3  # 2-sigma ellipses at this many horizon steps of each fused forecast (the last included)
FIGURE_SIZE_IN = (6.4, 6.4)
KEY_FRAME_DPI = 80  # 512 x 512 pixels: cheap to write on every run
ANIMATION_DPI = 100


def new_figure(dpi: float = KEY_FRAME_DPI) -> tuple[Figure, Axes]:
    """The figure every view is drawn on (fixed axes position: pixels map to data the same way in every frame)."""
    fig = plt.figure(figsize=FIGURE_SIZE_IN, dpi=dpi)
    ax = fig.add_axes((0.1, 0.07, 0.88, 0.86))
    ax.set_aspect("equal", adjustable="box")  # square limits (draw_frame): a square box, the same in every frame
    ax.set_facecolor("#f7f7f7")
    return fig, ax


def draw_road(ax: Axes, road: RoadLayout | None) -> list[Artist]:
    """The road map under everything else (nothing for a scenario without one)."""
    if road is None:
        return []
    artists: list[Artist] = [
        ax.add_collection(PolyCollection(list(road.sidewalk_polygons_m), facecolors=COLORS["sidewalk"], edgecolors="none", zorder=0)),
        ax.add_collection(PolyCollection(list(road.road_polygons_m), facecolors=COLORS["road"], edgecolors="none", zorder=0.1)),
        ax.add_collection(LineCollection(list(road.lane_lines_m), colors=COLORS["lane"], linewidths=0.8, zorder=0.2)),
    ]
    return artists


def draw_frame(ax: Axes, frame: ViewFrame) -> dict[str, list[Artist]]:
    """Draw `frame` on `ax` (road drawn apart, draw_road); its artists by kind (BOX_KINDS,
    FORECAST_KINDS, `ellipses`, `range`, `title`). The view is centred on the ego."""
    artists: dict[str, list[Artist]] = {}
    boxes = frame.boxes

    def polygons(kind: str, face: str, edge: str, width: float, zorder: float, hatch: str | None = None) -> None:
        if len(boxes[kind]):
            collection = PolyCollection(list(boxes[kind].corners_m), facecolors=face, edgecolors=edge, linewidths=width, zorder=zorder)
            if hatch is not None:
                collection.set_hatch(hatch)
            artists[kind] = [ax.add_collection(collection)]

    polygons("ground_truth", "none", COLORS["ground_truth"], 0.8, 2)
    polygons("detected", COLORS["detected"] + "55", COLORS["detected"], 0.9, 3)
    polygons("occluded", COLORS["occluded"] + "33", COLORS["occluded"], 1.4, 3, hatch="////")
    polygons("iv", COLORS["iv"] + "88", COLORS["iv"], 1.0, 4)
    polygons("ego", COLORS["ego"], "black", 1.0, 5)
    artists["range"] = [
        ax.add_patch(Circle(tuple(frame.ego_xy_m), frame.range_m, fill=False, linestyle=":", edgecolor=COLORS["ego"], zorder=1))
    ]
    # The own forecast wider and under the fused one: where fusion kept it, it shows as a rim.
    styles = {"forecast": ("-", 2.6, 6), "fused": ("-", 1.2, 7), "shared_only": ("--", 1.4, 7)}
    for kind, (style, width, zorder) in styles.items():
        forecasts = frame.forecasts[kind]
        if not len(forecasts):
            continue
        paths = np.concatenate([forecasts.state_xy_m[:, None, :], forecasts.mean_xy_m], axis=1)
        drawn: list[Artist] = [
            ax.add_collection(LineCollection(list(paths), colors=COLORS[kind], linewidths=width, linestyles=style, zorder=zorder))
        ]
        if kind == "shared_only":  # a marker on the node itself: an S agent has no box of the ego's own
            (marker,) = ax.plot(*forecasts.state_xy_m.T, "D", color=COLORS[kind], markersize=SHARED_MARKER_SIZE, zorder=8)
            drawn.append(marker)
        artists[kind] = drawn
        if kind != "forecast" and forecasts.var_xy_m2 is not None and forecasts.mean_xy_m.shape[1]:
            horizon = forecasts.mean_xy_m.shape[1]
            steps = np.unique(np.linspace(horizon - 1, 0, ELLIPSE_STEPS, endpoint=False).round().astype(int))
            centres = forecasts.mean_xy_m[:, steps].reshape(-1, 2)
            sigma = np.sqrt(np.maximum(forecasts.var_xy_m2[:, steps], 0.0)).reshape(-1, 2)
            ellipses = EllipseCollection(
                4.0 * sigma[:, 0],  # full widths: 2 sigma either side
                4.0 * sigma[:, 1],
                np.zeros(len(centres)),
                units="xy",
                offsets=centres,
                offset_transform=ax.transData,
                facecolors="none",
                edgecolors=COLORS[kind],
                linewidths=0.6,
                alpha=0.7,
                zorder=zorder,
            )
            artists.setdefault("ellipses", []).append(ax.add_collection(ellipses))
    half = 1.15 * frame.range_m
    ax.set_xlim(frame.ego_xy_m[0] - half, frame.ego_xy_m[0] + half)
    ax.set_ylim(frame.ego_xy_m[1] - half, frame.ego_xy_m[1] + half)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    shared, occluded = len(frame.forecasts["shared_only"]), len(boxes["occluded"])
    title = f"{frame.vehicle_id}  t = {frame.time_s:5.1f} s   occluded: {occluded}   known only from shares (S): {shared}"
    artists["title"] = [ax.set_title(title, fontsize=9)]
    return artists


def draw_legend(ax: Axes) -> Artist:
    handles = [
        Patch(facecolor="none", edgecolor=COLORS["ground_truth"], label="ground truth"),
        Patch(facecolor=COLORS["detected"] + "55", edgecolor=COLORS["detected"], label="detected"),
        Patch(facecolor=COLORS["occluded"] + "33", edgecolor=COLORS["occluded"], hatch="////", label="occluded for it"),
        Patch(facecolor=COLORS["ego"], edgecolor="black", label="ego"),
        Patch(facecolor=COLORS["iv"] + "88", edgecolor=COLORS["iv"], label="other IVs"),
        Line2D([], [], color=COLORS["forecast"], lw=2.6, label="own forecast"),
        Line2D([], [], color=COLORS["fused"], lw=1.2, label="fused (L) + 2σ"),
        Line2D([], [], color=COLORS["shared_only"], lw=1.4, ls="--", marker="D", label="only from shares (S) + 2σ"),
    ]
    return ax.legend(handles=handles, loc="upper right", fontsize=6.5, framealpha=0.85)


def _clear(artists: dict[str, list[Artist]]) -> None:
    for drawn in artists.values():
        for artist in drawn:
            if artist.axes is not None and artist is not artist.axes.title:  # the title stays (set anew)
                artist.remove()


def key_frame_indices(view: VehicleView) -> dict[str, int]:
    """The frames worth a still: the one with the most Category S nodes, the first, the middle."""
    counts = view.shared_only_counts()
    return {"most_shared": int(np.argmax(counts)), "start": 0, "middle": len(view) // 2}


def write_key_frames(view: VehicleView, out_dir: Path) -> list[Path]:
    """PNG stills of the key frames into `out_dir` (`<vehicle>_<which>.png`); their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    fig, ax = new_figure(KEY_FRAME_DPI)
    paths = []
    try:
        draw_road(ax, view.road)
        draw_legend(ax)
        for which, index in key_frame_indices(view).items():
            artists = draw_frame(ax, view.frame(index))
            path = out_dir / f"{view.vehicle_id}_{which}.png"
            fig.savefig(path)
            paths.append(path)
            _clear(artists)
    finally:
        plt.close(fig)
    return paths


def parse_frames(spec: str | None, n_frames: int) -> range:
    """Frame indices of `A:B` (Python slice bounds, either may be empty or negative) out of n_frames."""
    if spec is None:
        return range(n_frames)
    parts = spec.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        bounds = [int(part) if part.strip() else None for part in parts]
    except ValueError:
        raise ValueError(f"--frames must be A:B (frame indices, e.g. 0:50 or 10:), got {spec!r}") from None
    frames = range(n_frames)[slice(*bounds)]
    if not frames:
        raise ValueError(f"--frames {spec} selects none of the {n_frames} frames")
    return frames


def write_animation(view: VehicleView, path: Path, frames: Sequence[int], fps: int, progress: Callable[[int], None] | None = None) -> Path:
    """The frames `frames` of `view` as an MP4 (.mp4, H.264 through imageio-ffmpeg's ffmpeg) or a
    GIF (.gif, Pillow); `progress(done)` after each frame."""
    from matplotlib.animation import AbstractMovieWriter, FFMpegWriter, PillowWriter

    suffix = path.suffix.lower()
    writer: AbstractMovieWriter
    if suffix == ".mp4":
        import imageio_ffmpeg

        plt.rcParams["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
        writer = FFMpegWriter(fps=fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"])
    elif suffix == ".gif":
        writer = PillowWriter(fps=fps)
    else:
        raise ValueError(f"--out must end in .mp4 or .gif, got {path.name!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = new_figure(ANIMATION_DPI)
    try:
        draw_road(ax, view.road)
        draw_legend(ax)
        with writer.saving(fig, str(path), dpi=ANIMATION_DPI):
            for done, index in enumerate(frames, start=1):
                artists = draw_frame(ax, view.frame(index))
                writer.grab_frame()
                _clear(artists)
                if progress is not None:
                    progress(done)
    finally:
        plt.close(fig)
    return path
