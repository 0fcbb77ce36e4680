"""ETH/UCY pedestrian trajectories -> unified scenario (`ethucy:<file>`), for predictor training and evaluation.

Each file is whitespace (tab) separated `frame_id ped_id x y` without a header: metres on the
scene's world plane, frame ids counting video frames at 25 fps (they step by 10: 0.4 s, 2.5 Hz,
in all eight benchmark files). The timeline is the regular grid of frame ids from the first to
the last annotated one, stepped by the greatest common step found in the file, so frames in
which nobody is annotated are kept (all invalid) and time stays uniform. Timestamps are
frame_id * frame_period_s; the files carry no absolute time.

Known quirk kept as the benchmark has it: biwi_eth.txt was re-numbered from annotations
every 6 video frames of a sped-up video to a step of 10, so its walkers move about twice as
fast (median ~2.4 m/s) as in the other files; every published split still uses 0.4 s.

The result is an ordinary `Scenario` with pedestrians only and NO intelligent vehicles
(iv_ids == ()): it replays and scores like any other, but `launch-scenario run` refuses it
since there is no vehicle to run. Boxes get a typical pedestrian size; headings follow the
direction of motion (held while standing); velocities are central finite differences.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from vehicle_agent.scenario.conversion import ProgressFn, RawDataError, require_file, silent
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, Scenario
from vehicle_agent.scenario.tracks import RowIndex, finite_difference_velocity, heading_from_velocity

# Frame ids count 25 fps video frames (Trajectron++ and Social-GAN: a step of 10 ids = 0.4 s).
DEFAULT_FRAME_PERIOD_S = 0.04
# Shoulder width, body depth and height of a typical adult (the files carry no boxes).
PEDESTRIAN_SIZE_M = (0.5, 0.5, 1.75)
# Below this speed a finite-difference direction is annotation noise; the heading is held.
HEADING_MIN_SPEED_MPS = 0.2
COLUMNS = ("frame_id", "ped_id", "x", "y")


def load_eth_ucy(path: Path, frame_period_s: float = DEFAULT_FRAME_PERIOD_S, progress: ProgressFn = silent) -> Scenario:
    """Convert one ETH/UCY text file into a pedestrians-only `Scenario` named "ethucy:<file stem>".

    Args:
        path: the `frame_id ped_id x y` text file.
        frame_period_s: seconds per frame id (0.04 s for the standard files).
        progress: called with each stage and the fraction done.

    Raises:
        FileNotFoundError: the file is missing.
        RawDataError: a data row does not have four numbers, ids are not non-negative integers, or
            fewer than two frames are annotated.
    """
    if not frame_period_s > 0.0:
        raise ValueError(f"frame_period_s must be positive, got {frame_period_s}")
    path = require_file(Path(path), "ETH/UCY trajectory file")
    progress(f"reading {path.name}", 0.0)
    rows = _read_rows(path)
    frame_id = rows[:, 0]
    ped_id = rows[:, 1]
    for column, values in (("frame_id", frame_id), ("ped_id", ped_id)):
        if np.any(values != np.round(values)) or np.any(values < 0):
            bad = int(np.flatnonzero((values != np.round(values)) | (values < 0))[0])
            raise RawDataError(f"{path}: column {column} must hold non-negative integers; data row {bad + 1} has {values[bad]!r}")
    frame_id = frame_id.astype(np.int64)
    ped_id = ped_id.astype(np.int64)

    progress("laying out the timeline", 0.3)
    frames = np.unique(frame_id)
    if frames.size < 2:
        raise RawDataError(f"{path}: column frame_id has {frames.size} distinct frame(s); a scenario needs at least 2")
    step = int(np.gcd.reduce(np.diff(frames)))
    grid = np.arange(frames[0], frames[-1] + step, step, dtype=np.int64)
    peds, ped_of_row = np.unique(ped_id, return_inverse=True)  # ids sorted, so stable object order
    index = RowIndex(frame=(frame_id - frames[0]) // step, obj=ped_of_row, n_frames=grid.size, n_objects=peds.size)
    duplicates = index.duplicates()
    if duplicates.size:
        row = int(duplicates[0]) + 1
        raise RawDataError(f"{path}: ped_id {ped_id[duplicates[0]]} appears twice in frame_id {frame_id[duplicates[0]]} (data row {row})")

    progress("deriving velocities and headings", 0.6)
    timestamps_ns = np.round(grid * (frame_period_s * NS_PER_S)).astype(np.int64)
    valid = index.valid()
    xy_m = index.scatter(rows[:, 2:4])
    velocity_mps = finite_difference_velocity(xy_m, valid, timestamps_ns)
    yaw_rad = heading_from_velocity(velocity_mps, valid, HEADING_MIN_SPEED_MPS)
    z_m = np.where(valid, 0.5 * PEDESTRIAN_SIZE_M[2], 0.0)
    progress("checking the scenario", 0.9)
    return Scenario(
        name=f"ethucy:{path.stem}",
        timestamps_ns=timestamps_ns,
        object_ids=peds.astype(np.int64),
        object_class=np.full(peds.size, int(ObjectClass.PEDESTRIAN), dtype=np.int64),
        size_m=np.tile(np.asarray(PEDESTRIAN_SIZE_M, dtype=np.float64), (peds.size, 1)),
        position_m=np.concatenate([xy_m, z_m[..., None]], axis=2),
        yaw_rad=yaw_rad,
        velocity_mps=velocity_mps,
        valid=valid,
        iv_ids=(),
    )


def _read_rows(path: Path) -> np.ndarray:
    """(R, 4) float rows of the file; RawDataError naming the line for anything else."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", UserWarning)  # numpy warns (not raises) on an empty file
            rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except UserWarning:
        raise RawDataError(f"{path} has no rows; expected lines of {' '.join(COLUMNS)}") from None
    except ValueError as error:
        raise RawDataError(f"{path} is not a whitespace-separated '{' '.join(COLUMNS)}' file: {error}") from error
    if rows.shape[0] == 0:
        raise RawDataError(f"{path} has no rows; expected lines of {' '.join(COLUMNS)}")
    if rows.shape[1] != len(COLUMNS):
        raise RawDataError(f"{path} has {rows.shape[1]} columns per line; expected {len(COLUMNS)} ({' '.join(COLUMNS)})")
    finite = np.isfinite(rows).all(axis=1)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0]) + 1
        raise RawDataError(f"{path}: data row {row} has a non-finite value (expected {' '.join(COLUMNS)})")
    return rows
