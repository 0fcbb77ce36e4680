"""Checkpoints carry their config and recipe; a bad or missing file fails with its path named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from vehicle_agent.prediction.checkpoint import (
    SHIPPED_FILES,
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
    shipped_checkpoint,
)
from vehicle_agent.prediction.learned import build_network, forecast_windows
from vehicle_agent.prediction.model_config import ModelConfig


def _checkpoint(kind: str = "lstm") -> Checkpoint:
    config = ModelConfig(
        kind=kind, history_steps=10, horizon_steps=20, step_s=0.1, hidden_size=16, position_scale_m=2.5, displacement_scale_m=0.3
    )
    torch.manual_seed(0)
    network = build_network(config)
    return Checkpoint(
        config=config, state_dict=network.state_dict(), training={"recipe": {"seed": 3}, "data": {"specs": ["builtin:urban#seed=1"]}}
    )


@pytest.mark.parametrize("kind", ["lstm", "transformer"])
def test_round_trip_carries_config_training_and_weights(tmp_path: Path, kind: str) -> None:
    original = _checkpoint(kind)
    path = tmp_path / "model.pt"
    save_checkpoint(path, original)
    loaded = load_checkpoint(path, expected_kind=kind)
    assert loaded.config == original.config
    assert loaded.training == original.training
    history = np.cumsum(np.ones((2, 10, 2)), axis=1)
    args = (history, np.ones((2, 10), dtype=bool), np.zeros(2), np.zeros(2, dtype=np.int64))
    np.testing.assert_array_equal(
        forecast_windows(loaded.network(), loaded.config, *args)[0], forecast_windows(original.network(), original.config, *args)[0]
    )


def test_save_refuses_to_overwrite_unless_asked(tmp_path: Path) -> None:
    path = tmp_path / "model.pt"
    save_checkpoint(path, _checkpoint())
    with pytest.raises(FileExistsError, match="already exists"):
        save_checkpoint(path, _checkpoint())
    save_checkpoint(path, _checkpoint(), overwrite=True)
    assert not list(tmp_path.glob(".*partial"))


def test_missing_checkpoint_names_the_path(tmp_path: Path) -> None:
    path = tmp_path / "nowhere.pt"
    with pytest.raises(FileNotFoundError, match=f"predictor checkpoint {path} does not exist"):
        load_checkpoint(path)


def test_a_file_that_is_not_a_checkpoint_names_the_path(tmp_path: Path) -> None:
    path = tmp_path / "garbage.pt"
    path.write_bytes(b"not a torch file at all")
    with pytest.raises(CheckpointError, match=f"predictor checkpoint {path} is not a readable checkpoint"):
        load_checkpoint(path)


def test_a_torch_file_of_another_format_names_the_path(tmp_path: Path) -> None:
    path = tmp_path / "weights_only.pt"
    torch.save({"weight": torch.zeros(3)}, path)
    with pytest.raises(CheckpointError, match=f"{path} is not a format-1 predictor checkpoint"):
        load_checkpoint(path)


def test_wrong_kind_and_mismatched_weights_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "lstm.pt"
    save_checkpoint(path, _checkpoint("lstm"))
    with pytest.raises(CheckpointError, match="holds a 'lstm' model, but predictor 'transformer' was asked for"):
        load_checkpoint(path, expected_kind="transformer")
    broken = _checkpoint("lstm")
    bad = Checkpoint(config=ModelConfig(**{**broken.config.to_json(), "hidden_size": 32}), state_dict=broken.state_dict, training={})
    path = tmp_path / "bad.pt"
    save_checkpoint(path, bad)
    with pytest.raises(CheckpointError, match=f"{path}: its weights do not fit its model config"):
        load_checkpoint(path)


def test_invalid_model_config_in_a_file_is_refused(tmp_path: Path) -> None:
    original = _checkpoint()
    path = tmp_path / "odd.pt"
    torch.save(
        {"format": 1, "model": {**original.config.to_json(), "colour": "red"}, "training": {}, "state_dict": original.state_dict}, path
    )
    with pytest.raises(CheckpointError, match="unknown model config keys"):
        load_checkpoint(path)


@pytest.mark.parametrize("kind", sorted(SHIPPED_FILES))
def test_shipped_checkpoints_load_are_small_and_record_their_recipe(kind: str) -> None:
    path = shipped_checkpoint(kind)
    assert path.is_file(), f"shipped checkpoint {path} is missing (see checkpoints/RECIPE.md)"
    assert path.stat().st_size < 1_000_000
    checkpoint = load_checkpoint(path, expected_kind=kind)
    assert (checkpoint.config.history_steps, checkpoint.config.horizon_steps, checkpoint.config.step_s) == (10, 20, 0.1)  # paper "12"
    training = checkpoint.training
    assert training["recipe"]["kind"] == kind and training["command"].startswith("launch-scenario train-predictor")
    assert training["data"]["specs"] and training["epochs_run"] >= 1


def test_no_shipped_checkpoint_for_the_kalman_predictor() -> None:
    with pytest.raises(ValueError, match="no shipped checkpoint"):
        shipped_checkpoint("kf")
