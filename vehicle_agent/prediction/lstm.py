"""LSTM encoder over the history, MLP head emitting every horizon step's Gaussian displacement at once."""

from __future__ import annotations

import torch
from torch import nn

from vehicle_agent.prediction.model_config import ModelConfig


class LstmNet(nn.Module):
    """(B, H, C) history features -> (B, F, 4) [mean dx, mean dy, log var x, log var y] per step
    (normalised units, model frame)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.horizon_steps = config.horizon_steps
        self.embed = nn.Sequential(nn.Linear(config.n_features, config.hidden_size), nn.ReLU())
        self.encoder = nn.LSTM(
            config.hidden_size,
            config.hidden_size,
            num_layers=config.num_layers,
            batch_first=True,
            dropout=config.dropout if config.num_layers > 1 else 0.0,
        )
        self.head = nn.Sequential(
            nn.Linear(config.hidden_size, 2 * config.hidden_size), nn.ReLU(), nn.Linear(2 * config.hidden_size, 4 * config.horizon_steps)
        )

    def forward(self, features: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        # Padded rows sit at the front with zero positions and mask 0 (a feature): the recurrence
        # reads them as "no track yet", so the final state still summarises the valid part.
        _, (hidden, _) = self.encoder(self.embed(features))
        return self.head(hidden[-1]).view(features.shape[0], self.horizon_steps, 4)
