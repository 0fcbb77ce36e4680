"""Transformer encoder over the history (padded rows masked out of attention), MLP head on the
current step's token emitting every horizon step's Gaussian displacement at once."""

from __future__ import annotations

import torch
from torch import nn

from vehicle_agent.prediction.model_config import ModelConfig


class TransformerNet(nn.Module):
    """(B, H, C) history features -> (B, F, 4) [mean dx, mean dy, log var x, log var y] per step
    (normalised units, model frame)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.hidden_size
        self.horizon_steps = config.horizon_steps
        self.embed = nn.Linear(config.n_features, d)
        self.position = nn.Parameter(torch.zeros(config.history_steps, d))  # learned: which row is how old
        nn.init.normal_(self.position, std=0.02)
        layer = nn.TransformerEncoderLayer(
            d, config.num_heads, dim_feedforward=config.feedforward_size, dropout=config.dropout, batch_first=True, norm_first=True
        )
        # No nested-tensor fast path: it changes numerics with the padding pattern, and the
        # batches are tiny anyway.
        self.encoder = nn.TransformerEncoder(layer, config.num_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.head = nn.Sequential(nn.Linear(d, 2 * d), nn.ReLU(), nn.Linear(2 * d, 4 * config.horizon_steps))

    def forward(self, features: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        tokens = self.embed(features) + self.position[None]
        encoded = self.encoder(tokens, src_key_padding_mask=~valid)  # the current row is always valid
        return self.head(self.norm(encoded[:, -1])).view(features.shape[0], self.horizon_steps, 4)
