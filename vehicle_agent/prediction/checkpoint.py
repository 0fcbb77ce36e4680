"""Predictor checkpoints: the weights plus everything needed to use and to reproduce them.

A checkpoint is one `torch.save` file holding plain data only (loaded with `weights_only=True`,
so opening one never runs code):

    format       CHECKPOINT_FORMAT
    model        ModelConfig as a mapping (kind, sizes, history/horizon steps, step_s, normalisation)
    training     the recipe, the data specs (training and validation), the seed and what came out
                 (epochs run, best validation NLL, training time, torch version)
    state_dict   the network's weights

The agent's default for each learned kind is the checkpoint shipped in `checkpoints/`
(see checkpoints/RECIPE.md for the command that produced it).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vehicle_agent.prediction.learned import build_network
from vehicle_agent.prediction.model_config import LEARNED_KINDS, ModelConfig

CHECKPOINT_FORMAT = 1
SHIPPED_DIR = Path(__file__).resolve().parent / "checkpoints"
SHIPPED_FILES = {"lstm": "lstm_12.pt", "transformer": "transformer_12.pt"}


class CheckpointError(ValueError):
    """A checkpoint file that exists but cannot be used; the message names the file."""


@dataclasses.dataclass(frozen=True, eq=False)
class Checkpoint:
    config: ModelConfig
    state_dict: dict[str, torch.Tensor]
    training: dict[str, Any]

    def network(self, path: Path | str = "<memory>") -> nn.Module:
        """The network with these weights, in eval mode."""
        network = build_network(self.config)
        try:
            network.load_state_dict(self.state_dict, strict=True)
        except RuntimeError as error:
            raise CheckpointError(f"predictor checkpoint {path}: its weights do not fit its model config: {error}") from None
        return network.eval()


def shipped_checkpoint(kind: str) -> Path:
    """The checkpoint the package ships for learned predictor `kind`."""
    if kind not in SHIPPED_FILES:
        raise ValueError(f"no shipped checkpoint for predictor {kind!r}; learned predictors: {', '.join(LEARNED_KINDS)}")
    return SHIPPED_DIR / SHIPPED_FILES[kind]


def save_checkpoint(path: Path, checkpoint: Checkpoint, overwrite: bool = False) -> None:
    """Write `checkpoint` to `path` (via a temporary file, so a crash leaves no half-written one)."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} already exists; choose another output or pass --overwrite")
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model": checkpoint.config.to_json(),
        # Through JSON: only plain data goes in, so `weights_only` loading can read it back.
        "training": json.loads(json.dumps(checkpoint.training)),
        "state_dict": {name: tensor.detach().cpu().contiguous() for name, tensor in checkpoint.state_dict.items()},
    }
    partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
    try:
        torch.save(payload, partial)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def load_checkpoint(path: Path | str, expected_kind: str | None = None) -> Checkpoint:
    """Read and check a checkpoint.

    Raises:
        FileNotFoundError: no file at `path`.
        CheckpointError: not a checkpoint, a missing or invalid part, the wrong model kind, or
            weights that do not fit the model config; the message names the path.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"predictor checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 -- torch raises many types for a corrupt or foreign file
        raise CheckpointError(f"predictor checkpoint {path} is not a readable checkpoint: {type(error).__name__}: {error}") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"predictor checkpoint {path} is not a format-{CHECKPOINT_FORMAT} predictor checkpoint (found {found!r})")
    missing = [key for key in ("model", "training", "state_dict") if not isinstance(payload.get(key), dict)]
    if missing:
        raise CheckpointError(f"predictor checkpoint {path} lacks {', '.join(missing)}")
    model = payload["model"]
    fields = {field.name for field in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(model) - fields)
    if unknown:
        raise CheckpointError(f"predictor checkpoint {path}: unknown model config keys {unknown}")
    try:
        config = ModelConfig(**model)
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"predictor checkpoint {path}: invalid model config: {error}") from None
    if expected_kind is not None and config.kind != expected_kind:
        raise CheckpointError(f"predictor checkpoint {path} holds a {config.kind!r} model, but predictor {expected_kind!r} was asked for")
    checkpoint = Checkpoint(config=config, state_dict=payload["state_dict"], training=payload["training"])
    checkpoint.network(path)  # fail here, not at the first forecast, if the weights do not fit
    return checkpoint
