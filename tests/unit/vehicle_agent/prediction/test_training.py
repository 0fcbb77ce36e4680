"""Training on a tiny data set: it runs, stops early, records its recipe and is reproducible per seed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tests.unit.vehicle_agent.prediction.test_windows import tiny_scenario
from vehicle_agent.prediction.training import EpochReport, TrainingRecipe, train_predictor, truncated_validity
from vehicle_agent.prediction.windows import Windows, build_windows, resample_scenario


def _windows(n_scenes: int = 6) -> Windows:
    return Windows.concat([build_windows(resample_scenario(tiny_scenario(n_frames=40), 0.1), 4, 3) for _ in range(n_scenes)])


def _recipe(kind: str = "lstm", **overrides: object) -> TrainingRecipe:
    base = {
        "kind": kind,
        "history_s": 0.4,
        "horizon_s": 0.3,
        "hidden_size": 8,
        "feedforward_size": 16,
        "num_heads": 2,
        "batch_size": 32,
        "max_epochs": 3,
        "patience_epochs": 2,
        "validation_fraction": 0.3,
        "stride_steps": 1,
        "threads": 1,
        "epsilon_m": 0.02,
    }
    return TrainingRecipe(**{**base, **overrides})  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", ["lstm", "transformer"])
def test_training_runs_and_records_its_recipe(kind: str) -> None:
    reports: list[EpochReport] = []
    checkpoint = train_predictor(_windows(), _recipe(kind), {"specs": ["test:tiny"]}, lambda e, b, n, r: reports.append(r) if r else None)
    assert [r.epoch for r in reports] == [1, 2, 3]
    training = checkpoint.training
    assert training["recipe"] == dataclasses.asdict(_recipe(kind)) and training["data"] == {"specs": ["test:tiny"]}
    assert training["epochs_run"] == 3 and 1 <= training["best_epoch"] <= 3
    assert training["best_validation_nll"] == min(r.val_nll for r in reports)
    assert checkpoint.config.kind == kind and checkpoint.config.history_steps == 4 and checkpoint.config.horizon_steps == 3
    assert checkpoint.config.position_scale_m > 0 and checkpoint.config.displacement_scale_m > 0
    assert torch.get_num_threads() >= 1 and torch.backends.mkldnn.enabled  # restored after training


def test_same_seed_same_weights_other_seed_other_weights() -> None:
    windows = _windows()

    def weights(seed: int) -> np.ndarray:
        state = train_predictor(windows, _recipe(seed=seed, max_epochs=2)).state_dict
        return np.concatenate([t.numpy().ravel() for t in state.values()])

    first = weights(4)
    np.testing.assert_array_equal(first, weights(4))
    assert not np.array_equal(first, weights(5))


def test_windows_must_match_the_recipe() -> None:
    with pytest.raises(ValueError, match="the recipe needs 10 and 20"):
        train_predictor(_windows(), TrainingRecipe())


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("kind", "gru", "kind"),
        ("history_s", 0.25, "whole number of steps"),
        ("nll_target", "mse", "nll_target"),
        ("beta_nll", 2.0, "beta_nll"),
        ("epsilon_m", -0.1, "epsilon_m"),
        ("validation_fraction", 0.0, "validation_fraction"),
        ("kinematic_skip", "jerk", "kinematic_skip"),
    ],
    ids=["kind", "history", "nll-target", "beta", "epsilon", "validation", "skip"],
)
def test_recipe_validation(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TrainingRecipe(**{field: value})  # type: ignore[arg-type]


def test_truncation_keeps_the_newest_rows() -> None:
    valid = truncated_validity(2000, 10, 0.3, np.random.default_rng(0))
    kept = valid.sum(axis=1)
    assert np.all(valid[:, -1]) and 0.25 < np.mean(kept < 10) < 0.35 and kept.min() == 1
    # Valid rows are a suffix: once valid, valid to the end.
    assert np.all(np.diff(valid.astype(int), axis=1) >= 0)


def test_cut_histories_are_filtered_from_their_first_kept_row_as_the_tracker_would() -> None:
    from vehicle_agent.config import TrackerConfig
    from vehicle_agent.prediction.evaluation import filtered_tracks
    from vehicle_agent.prediction.training import filtered_windows, young_track_histories

    raw = build_windows(resample_scenario(tiny_scenario(n_frames=40), 0.1), 10, 3)
    full = filtered_windows(raw, 0.1).history_xy_m
    valid = truncated_validity(len(raw), 10, 0.5, np.random.default_rng(1))
    history = young_track_histories(raw, full, valid, 0.1)
    kept = valid.sum(axis=1)
    np.testing.assert_array_equal(history[kept == 10], full[kept == 10])
    for row in np.flatnonzero(kept < 10)[:5]:
        m = int(kept[row])
        bank = filtered_tracks(
            raw.history_xy_m[row : row + 1, 10 - m :], 0.1, TrackerConfig(), raw.yaw_rad[row : row + 1], raw.object_class[row : row + 1]
        )
        np.testing.assert_allclose(history[row, 10 - m :], bank.history_xy_m[0, -m:], atol=1e-12)


def test_wander_moves_only_synthetic_windows_slowly_and_alike_in_history_and_future() -> None:
    from vehicle_agent.prediction.training import add_wander

    still = build_windows(resample_scenario(tiny_scenario(n_frames=40), 0.1), 10, 20)
    synthetic = dataclasses.replace(still, sources=("builtin:urban#seed=1",))
    real = dataclasses.replace(still, sources=("av2:log",))
    both = Windows.concat([synthetic, real])
    wandered = add_wander(both, 0.2, 1.0, 0.1, np.random.default_rng(0))
    is_synthetic = both.source_index == 0
    np.testing.assert_array_equal(wandered.history_xy_m[~is_synthetic], both.history_xy_m[~is_synthetic])
    offset = np.concatenate([wandered.history_xy_m - both.history_xy_m, wandered.future_xy_m - both.future_xy_m], axis=1)[is_synthetic]
    assert np.abs(offset).max() <= 0.2 + 1e-12 and np.abs(offset).max() > 0.05
    # Slow: at most 2 pi A / T_min = 0.63 m/s apparent speed, never per-frame noise.
    assert np.linalg.norm(np.diff(offset, axis=1), axis=-1).max() / 0.1 <= 2 * np.pi * 0.2 / 2.0 + 1e-9
    assert add_wander(both, 0.0, 1.0, 0.1, np.random.default_rng(0)) is both
