"""How a learned predictor is trained: the recipe, every field a `train-predictor` option.

Light on purpose (no torch): the CLI builds the train-predictor options from these fields
(flag and help in each field's metadata, `option`), so a new recipe field is a new option with no
second declaration.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from vehicle_agent.prediction.model_config import KINEMATIC_SKIPS, LEARNED_KINDS

NLL_TARGETS = ("integrated", "steps")  # what the Gaussian NLL is taken on (losses.training_loss)


def option(default: Any, flag: str, help_text: str, choices: tuple[str, ...] = ()) -> Any:
    """A recipe field with its command-line flag ("--name", or "--on/--off" for a switch), help and,
    for a field with a fixed set of values, those values (the CLI offers them as choices)."""
    return dataclasses.field(default=default, metadata={"flag": flag, "help": help_text, "choices": choices})


@dataclasses.dataclass(frozen=True)
class TrainingRecipe:
    """How a checkpoint is trained (all of it is saved in the checkpoint)."""

    kind: str = option("lstm", "--kind", "Model: lstm or transformer.", LEARNED_KINDS)
    history_s: float = option(1.0, "--history-s", "History fed to the model (paper '12': 1 s, '23': 2 s).")
    horizon_s: float = option(2.0, "--horizon-s", "Forecast horizon (paper '12': 2 s, '23': 3 s).")
    step_s: float = option(0.1, "--step-s", "Model time step; data is resampled onto it.")
    hidden_size: int = option(64, "--hidden-size", "LSTM hidden size / Transformer model width.")
    num_layers: int = option(1, "--layers", "LSTM or Transformer layers.")
    num_heads: int = option(4, "--heads", "Transformer attention heads.")
    feedforward_size: int = option(128, "--feedforward-size", "Transformer feed-forward width.")
    dropout: float = option(0.0, "--dropout", "Dropout probability between layers (the LSTM uses it with 2 layers or more).")
    rotate_to_heading: bool = option(
        True, "--rotate-to-heading/--world-frame", "Encode each history in its track's heading frame (or in world axes)."
    )
    # what the mean corrects (see learned.gaussian_steps); "tracker": the Kalman baseline's rollout
    kinematic_skip: str = option(
        "kf",
        "--kinematic-skip",
        "The mean corrects this continuation of the history: tracker (the tracker's CA Kalman rollout, the baseline's mean), kf "
        "(a CA filter run again over the filtered history), cv, ca (least-squares fit) or none.",
        KINEMATIC_SKIPS,
    )
    correction_ramp: bool = option(
        True, "--correction-ramp/--no-correction-ramp", "Scale the network's mean correction at step k by (k/F)^power."
    )
    correction_ramp_power: float = option(1.0, "--correction-ramp-power", "Power of the correction ramp (above 1: later onset).")
    nll_target: str = option(
        "integrated", "--nll-target", "NLL on integrated positions or on each step's displacement: integrated or steps.", NLL_TARGETS
    )
    beta_nll: float = option(0.5, "--beta-nll", "beta-NLL weighting in [0, 1] (0: the plain Gaussian NLL).")
    epsilon_m: float = option(0.01, "--epsilon-m", "FGSM step on the history positions, metres (0: no adversarial term).")
    adversarial_weight: float = option(1.0, "--adversarial-weight", "Weight of the adversarial NLL in the loss.")
    # False: the FGSM history moves the network's input only, the skip stays clean (see losses.py)
    attack_moves_skip: bool = option(
        True, "--attack-moves-skip/--attack-input-only", "The FGSM history moves the kinematic skip too, or the network's input only."
    )
    truncate_probability: float = option(0.3, "--truncate-probability", "Share of training histories cut short each epoch.")
    # Track wander (see add_wander): real tracks of standing objects drift by centimetres at
    # ~0.1 m/s while synthetic ones stand perfectly still; a `wander_probability` share of the
    # synthetic (builtin:) windows gets a slow sinusoidal offset of up to `wander_amplitude_m` each epoch.
    wander_amplitude_m: float = option(
        0.0, "--wander-amplitude-m", "Largest slow wander added to synthetic (builtin:) tracks each epoch, metres (0: none)."
    )
    wander_probability: float = option(0.5, "--wander-probability", "Share of synthetic windows that wander each epoch.")
    # variance floor of one step displacement (see ModelConfig)
    min_step_std_m: float = option(0.01, "--min-step-std-m", "Floor of one step displacement's std, metres.")
    learning_rate: float = option(1e-3, "--learning-rate", "Adam learning rate (cosine decay over --epochs).")
    gradient_clip_norm: float = option(1.0, "--gradient-clip-norm", "Gradients are clipped to this norm.")
    batch_size: int = option(256, "--batch-size", "Windows per batch.")
    max_epochs: int = option(30, "--epochs", "Most epochs to run.")
    patience_epochs: int = option(5, "--patience", "Stop after this many epochs without a better validation NLL.")
    validation_fraction: float = option(0.15, "--validation-fraction", "Share of objects held out for early stopping.")
    # anchors every this many steps (neighbouring windows are near copies)
    stride_steps: int = option(2, "--stride-steps", "Cut a window every this many steps.")
    # Feed the positions a tracker would hold (the default tracker's CA filter run over each
    # history, as in the agent and in evaluate-predictor) instead of the raw annotations.
    filter_history: bool = option(
        True,
        "--filter-history/--raw-history",
        "Train on the tracker's filtered positions (as the agent sees them) or on the raw annotations.",
    )
    seed: int = option(0, "--seed", "Training seed (weights, split, truncation, batch order).")
    threads: int = option(2, "--threads", "CPU threads for training (recorded: results are reproducible per thread count).")

    def __post_init__(self) -> None:
        if self.kind not in LEARNED_KINDS:
            raise ValueError(f"kind must be one of {', '.join(LEARNED_KINDS)}, got {self.kind!r}")
        if self.kinematic_skip not in KINEMATIC_SKIPS:
            raise ValueError(f"kinematic_skip must be one of {', '.join(KINEMATIC_SKIPS)}, got {self.kinematic_skip!r}")
        if self.nll_target not in NLL_TARGETS:
            raise ValueError(f"nll_target must be one of {', '.join(NLL_TARGETS)}, got {self.nll_target!r}")
        for name in ("history_s", "horizon_s", "step_s", "learning_rate", "gradient_clip_norm", "min_step_std_m", "correction_ramp_power"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("history_s", "horizon_s"):
            steps = getattr(self, name) / self.step_s
            if abs(steps - round(steps)) > 1e-6:
                raise ValueError(f"{name} ({getattr(self, name)} s) must be a whole number of steps of {self.step_s} s")
        if self.history_steps < 2:
            raise ValueError(f"history_s must cover at least 2 steps, got {self.history_steps}")
        for name in (
            "hidden_size",
            "num_layers",
            "num_heads",
            "feedforward_size",
            "batch_size",
            "max_epochs",
            "patience_epochs",
            "stride_steps",
            "threads",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not 0.0 <= self.beta_nll <= 1.0:
            raise ValueError(f"beta_nll must be in [0, 1], got {self.beta_nll}")
        if self.epsilon_m < 0 or self.adversarial_weight < 0:
            raise ValueError("epsilon_m and adversarial_weight must be >= 0")
        if self.wander_amplitude_m < 0 or not 0.0 <= self.wander_probability <= 1.0:
            raise ValueError(
                f"wander_amplitude_m must be >= 0 and wander_probability in [0, 1], got {self.wander_amplitude_m}, "
                f"{self.wander_probability}"
            )
        if not 0.0 <= self.truncate_probability <= 1.0:
            raise ValueError(f"truncate_probability must be in [0, 1], got {self.truncate_probability}")
        if not 0.0 < self.validation_fraction < 1.0:
            raise ValueError(f"validation_fraction must be in (0, 1), got {self.validation_fraction}")

    @property
    def history_steps(self) -> int:
        return int(round(self.history_s / self.step_s))

    @property
    def horizon_steps(self) -> int:
        return int(round(self.horizon_s / self.step_s))
