"""The configuration of a learned predictor's network (LSTM, Transformer), saved in its checkpoint.

Its own module, below the networks (lstm.py, transformer.py) and the predictor that builds and
runs them (learned.py), so that all of them can import it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from vehicle_agent.scenario.model import ObjectClass

LEARNED_KINDS = ("lstm", "transformer")
KINEMATIC_SKIPS = ("none", "cv", "ca", "kf", "tracker")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a network and read its inputs and outputs; saved in its checkpoint.

    Normalisation: model-frame history positions are divided by `position_scale_m`, step
    displacements by `displacement_scale_m` (both from the training windows). The network's
    log-variances are in those normalised units, clamped to [logvar_min, logvar_max], and every
    step variance gets a floor of min_step_std_m^2: without it the NLL rewards driving the
    variance of a parked car towards zero without bound, and those few samples dominate training.
    """

    kind: str
    history_steps: int  # positions fed in, the current one included (10 = the last 1 s of frames at 0.1 s)
    horizon_steps: int  # displacements out (20 = 2 s at 0.1 s)
    step_s: float
    hidden_size: int = 64
    num_layers: int = 1
    num_heads: int = 4  # transformer only
    feedforward_size: int = 128  # transformer only
    dropout: float = 0.0
    position_scale_m: float = 1.0
    displacement_scale_m: float = 1.0
    rotate_to_heading: bool = True
    n_classes: int = len(ObjectClass)
    logvar_min: float = -12.0
    logvar_max: float = 8.0
    min_step_std_m: float = 0.01
    kinematic_skip: str = "cv"  # one of KINEMATIC_SKIPS, see gaussian_steps
    correction_ramp: bool = False  # scale the network's mean correction at step k by (k / F)^correction_ramp_power (see gaussian_steps)
    correction_ramp_power: float = 1.0
    # Kalman skips ("kf", "tracker"): the CA filter whose gains estimate the current position,
    # velocity and acceleration from the history (the agents' default tracker settings).
    kf_measurement_std_m: float = 0.05
    kf_accel_noise_std_mps2: float = 1.0
    kf_initial_velocity_std_mps: float = 5.0
    kf_initial_accel_std_mps2: float = 2.0

    def __post_init__(self) -> None:
        if self.kind not in LEARNED_KINDS:
            raise ValueError(f"model kind must be one of {', '.join(LEARNED_KINDS)}, got {self.kind!r}")
        for name in ("history_steps", "horizon_steps", "hidden_size", "num_layers", "num_heads", "feedforward_size", "n_classes"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"model {name} must be a positive integer, got {value!r}")
        for name in ("step_s", "position_scale_m", "displacement_scale_m", "min_step_std_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"model {name} must be positive, got {getattr(self, name)!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"model dropout must be in [0, 1), got {self.dropout}")
        if self.kind == "transformer" and self.hidden_size % self.num_heads:
            raise ValueError(f"transformer hidden_size ({self.hidden_size}) must be a multiple of num_heads ({self.num_heads})")
        if self.kinematic_skip not in KINEMATIC_SKIPS:
            raise ValueError(f"model kinematic_skip must be one of {', '.join(KINEMATIC_SKIPS)}, got {self.kinematic_skip!r}")
        if not self.correction_ramp_power > 0:
            raise ValueError(f"model correction_ramp_power must be positive, got {self.correction_ramp_power!r}")
        if not self.logvar_min < self.logvar_max:
            raise ValueError("model logvar_min must be below logvar_max")

    @property
    def n_features(self) -> int:
        """Per history row the network reads: x, y, step dx, dy, fitted vx, vy, ax, ay (normalised
        model frame), valid flag, class one-hot (see expand_features)."""
        return 9 + self.n_classes

    @property
    def horizon_s(self) -> float:
        return self.horizon_steps * self.step_s

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
