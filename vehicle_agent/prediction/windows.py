"""Training and evaluation windows cut from scenarios: H history positions and F future positions
of one object on the model's time step.

Every scenario is first resampled onto a uniform grid of `step_s` by linear interpolation of
each object's positions inside its contiguous annotated stretches (a gap longer than
`max_gap_factor` native frame periods ends a stretch; nothing is extrapolated). That makes a
2.5 Hz ETH/UCY file usable by a 10 Hz model (interpolated pedestrian paths: piecewise
straight between annotations) and removes the timestamp jitter of real logs (AV2 sweeps are
~0.1002 s apart). A 10 Hz scenario on an exact grid passes through unchanged.

A window at anchor t needs the object on every grid step t-H+1 .. t+F.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vehicle_agent.scenario.model import NS_PER_S, Scenario
from vehicle_agent.typing import NDArrayBool, NDArrayFloat, NDArrayInt

DEFAULT_MAX_GAP_FACTOR = 1.5


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectories:
    """A scenario's objects on a uniform time grid.

    Attributes:
        source: the scenario's name (or spec).
        step_s: grid step.
        xy_m: (T, N, 2) positions; yaw_rad: (T, N) box yaw; valid: (T, N).
        object_class: (N,) ObjectClass values; object_ids: (N,).
    """

    source: str
    step_s: float
    xy_m: NDArrayFloat
    yaw_rad: NDArrayFloat
    valid: NDArrayBool
    object_class: NDArrayInt
    object_ids: NDArrayInt


def resample_scenario(
    scenario: Scenario, step_s: float, max_gap_factor: float = DEFAULT_MAX_GAP_FACTOR, source: str | None = None
) -> Trajectories:
    """`scenario`'s object positions and yaws on a `step_s` grid from its first to its last frame."""
    if not step_s > 0:
        raise ValueError(f"step_s must be positive, got {step_s}")
    times_s = (scenario.timestamps_ns - scenario.timestamps_ns[0]) / NS_PER_S
    grid_s = np.arange(0.0, times_s[-1] + 1e-9, step_s)
    max_gap_s = max_gap_factor * scenario.dt_s
    n = scenario.n_objects
    xy = np.zeros((grid_s.size, n, 2))
    yaw = np.zeros((grid_s.size, n))
    valid = np.zeros((grid_s.size, n), dtype=bool)
    for obj in range(n):  # offline, once per object: a Python loop is fine here
        frames = np.flatnonzero(scenario.valid[:, obj])
        if frames.size == 0:
            continue
        t = times_s[frames]
        # Stretches of consecutive annotations; a grid time is covered if it lies inside one.
        breaks = np.flatnonzero(np.diff(t) > max_gap_s + 1e-9)
        starts = np.concatenate([[0], breaks + 1])
        ends = np.concatenate([breaks, [frames.size - 1]])
        covered = np.zeros(grid_s.size, dtype=bool)
        for start, end in zip(starts, ends, strict=True):
            covered |= (grid_s >= t[start] - 1e-6) & (grid_s <= t[end] + 1e-6)
        if not covered.any():
            continue
        points = scenario.xy[frames, obj]
        unwrapped = np.unwrap(scenario.yaw_rad[frames, obj])
        at = grid_s[covered]
        xy[covered, obj, 0] = np.interp(at, t, points[:, 0])
        xy[covered, obj, 1] = np.interp(at, t, points[:, 1])
        yaw[covered, obj] = np.interp(at, t, unwrapped)
        valid[covered, obj] = True
    return Trajectories(
        source=source or scenario.name,
        step_s=step_s,
        xy_m=xy,
        yaw_rad=yaw,
        valid=valid,
        object_class=scenario.object_class.copy(),
        object_ids=scenario.object_ids.copy(),
    )


@dataclasses.dataclass(frozen=True, eq=False)
class Windows:
    """W windows of H history and F future positions (absolute, model step).

    Attributes:
        history_xy_m: (W, H, 2), oldest first, the current position last.
        future_xy_m: (W, F, 2), one step after the current position first.
        yaw_rad: (W,) box yaw at the current position.
        object_class: (W,) ObjectClass values.
        group: (W,) one id per (source, object): windows of one object share it (for splits).
        source_index: (W,) index into `sources`.
        sources: names of the scenarios the windows come from.
    """

    history_xy_m: NDArrayFloat
    future_xy_m: NDArrayFloat
    yaw_rad: NDArrayFloat
    object_class: NDArrayInt
    group: NDArrayInt
    source_index: NDArrayInt
    sources: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.history_xy_m.shape[0])

    @property
    def history_steps(self) -> int:
        return int(self.history_xy_m.shape[1])

    @property
    def horizon_steps(self) -> int:
        return int(self.future_xy_m.shape[1])

    def select(self, rows: NDArrayInt | NDArrayBool) -> Windows:
        return Windows(
            self.history_xy_m[rows],
            self.future_xy_m[rows],
            self.yaw_rad[rows],
            self.object_class[rows],
            self.group[rows],
            self.source_index[rows],
            self.sources,
        )

    def last_history(self, n_steps: int) -> Windows:
        """The same windows with only their last n_steps history positions (a younger track)."""
        if not 1 <= n_steps <= self.history_steps:
            raise ValueError(f"history of 1..{self.history_steps} steps, got {n_steps}")
        return dataclasses.replace(self, history_xy_m=self.history_xy_m[:, self.history_steps - n_steps :])

    def current_speed_mps(self, step_s: float) -> NDArrayFloat:
        """(W,) speed over the last history step."""
        return (
            np.linalg.norm(self.history_xy_m[:, -1] - self.history_xy_m[:, -2], axis=-1) / step_s
            if self.history_steps > 1
            else np.zeros(len(self))
        )

    @staticmethod
    def concat(parts: list[Windows]) -> Windows:
        """One set of windows from several (groups and source indices are renumbered to stay unique)."""
        if not parts:
            raise ValueError("no windows to concatenate")
        sources: list[str] = []
        groups, source_index = [], []
        group_offset = 0
        for part in parts:
            groups.append(part.group + group_offset)
            group_offset += int(part.group.max()) + 1 if len(part) else 0
            source_index.append(part.source_index + len(sources))
            sources.extend(part.sources)
        return Windows(
            np.concatenate([p.history_xy_m for p in parts]),
            np.concatenate([p.future_xy_m for p in parts]),
            np.concatenate([p.yaw_rad for p in parts]),
            np.concatenate([p.object_class for p in parts]),
            np.concatenate(groups),
            np.concatenate(source_index),
            tuple(sources),
        )


def build_windows(trajectories: Trajectories, history_steps: int, horizon_steps: int, stride_steps: int = 1) -> Windows:
    """Every window of `trajectories` whose H + F grid steps are all valid, at anchors t with t % stride == 0."""
    if history_steps < 1 or horizon_steps < 1 or stride_steps < 1:
        raise ValueError("history_steps, horizon_steps and stride_steps must be at least 1")
    valid = trajectories.valid
    span = history_steps + horizon_steps
    t_count, n = valid.shape
    # run[t, n]: consecutive valid steps ending at t.
    run = np.zeros((t_count, n), dtype=np.int64)
    current = np.zeros(n, dtype=np.int64)
    for t in range(t_count):
        current = np.where(valid[t], current + 1, 0)
        run[t] = current
    anchors = np.arange(history_steps - 1, t_count - horizon_steps)
    anchors = anchors[anchors % stride_steps == 0]
    ends = anchors + horizon_steps
    ok = run[ends] >= span if anchors.size else np.zeros((0, n), dtype=bool)
    anchor_rows, objects = np.nonzero(ok)
    anchor = anchors[anchor_rows]
    offsets = np.arange(-history_steps + 1, horizon_steps + 1)
    frames = anchor[:, None] + offsets[None, :]  # (W, H + F)
    xy = trajectories.xy_m[frames, objects[:, None]]
    return Windows(
        history_xy_m=xy[:, :history_steps],
        future_xy_m=xy[:, history_steps:],
        yaw_rad=trajectories.yaw_rad[anchor, objects],
        object_class=trajectories.object_class[objects],
        group=objects.astype(np.int64),
        source_index=np.zeros(anchor.size, dtype=np.int64),
        sources=(trajectories.source,),
    )


def windows_from_scenarios(
    scenarios: list[tuple[str, Scenario]], step_s: float, history_steps: int, horizon_steps: int, stride_steps: int = 1
) -> Windows:
    """Windows of several (label, scenario) pairs, resampled onto `step_s`."""
    parts = [
        build_windows(resample_scenario(s, step_s, source=label), history_steps, horizon_steps, stride_steps) for label, s in scenarios
    ]
    return Windows.concat(parts)


def split_by_group(windows: Windows, fraction: float, rng: np.random.Generator) -> tuple[NDArrayBool, NDArrayBool]:
    """(train, held-out) masks: about `fraction` of the objects (groups) go to the held-out side
    whole, so no object is on both sides (adjacent windows of one object are near copies)."""
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"the validation fraction must be in (0, 1), got {fraction}")
    groups = np.unique(windows.group)
    held = rng.permutation(groups)[: max(1, int(round(fraction * groups.size)))]
    held_mask = np.isin(windows.group, held)
    return ~held_mask, held_mask
