"""Training of the learned predictors: recipe, reproducible loop with early stopping, checkpoint.

Reproducibility: one seed drives everything. `torch.manual_seed(seed)` before the network is
built (initial weights) and a `numpy.random.Generator(PCG64(seed))` for the train/validation
split, the per-epoch history truncation and the batch order; the loop runs on a fixed number
of CPU threads (`threads`, recorded), so the same recipe on the same data gives the same
weights bit for bit on one machine.

Each epoch re-encodes the training windows with a fresh random truncation: with probability
`truncate_probability` a window keeps only its last m positions (m uniform in 1..H-1), so the
model learns to forecast young tracks, whose padded history it will see in the agent; with
`filter_history` a cut window is filtered again from its first kept row, as the tracker's filter
of a young track starts there (see young_track_histories). The validation windows keep their
full history. Early stopping keeps the weights of the epoch with
the lowest validation NLL and stops after `patience_epochs` epochs without improvement.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from vehicle_agent.prediction.checkpoint import Checkpoint
from vehicle_agent.prediction.encoding import encode_history, rotate_xy
from vehicle_agent.prediction.learned import base_features, build_network, gaussian_steps
from vehicle_agent.prediction.losses import prediction_nll, training_loss
from vehicle_agent.prediction.model_config import ModelConfig
from vehicle_agent.prediction.recipe import TrainingRecipe
from vehicle_agent.prediction.windows import Windows, split_by_group
from vehicle_agent.typing import NDArrayBool, NDArrayFloat

MIN_SCALE_M = 1e-3  # keeps the normalisation finite on a data set of parked cars


@dataclasses.dataclass(frozen=True)
class EpochReport:
    epoch: int
    train_loss: float
    val_nll: float
    val_fde_m: float
    improved: bool


# (epoch, batches done in the epoch, batches per epoch, last finished epoch or None)
ProgressFn = Callable[[int, int, int, EpochReport | None], None]


def _silent(epoch: int, batch: int, n_batches: int, report: EpochReport | None) -> None:
    pass


def normalisation(windows: Windows, rotate: bool) -> tuple[float, float]:
    """(position_scale_m, displacement_scale_m): std of model-frame history positions and of step displacements."""
    valid = np.ones(windows.history_xy_m.shape[:2], dtype=bool)
    relative, origin, heading = encode_history(windows.history_xy_m, valid, windows.yaw_rad, rotate)
    steps = _step_targets(windows, origin, heading)
    return max(float(np.std(relative[:, :-1])), MIN_SCALE_M), max(float(np.std(steps)), MIN_SCALE_M)


def _step_targets(windows: Windows, origin: NDArrayFloat, heading: NDArrayFloat) -> NDArrayFloat:
    """(W, F, 2) true step displacements in the model frame (metres)."""
    offsets = rotate_xy(windows.future_xy_m - origin[:, None, :], -heading)
    return np.diff(offsets, axis=1, prepend=np.zeros((offsets.shape[0], 1, 2)))


def filtered_windows(windows: Windows, step_s: float) -> Windows:
    """`windows` with each history replaced by the default tracker's filtered positions over it."""
    from vehicle_agent.config import TrackerConfig
    from vehicle_agent.prediction.evaluation import filtered_tracks

    bank = filtered_tracks(windows.history_xy_m, step_s, TrackerConfig(), windows.yaw_rad, windows.object_class)
    history = bank.history_xy_m[:, -windows.history_steps :]
    return dataclasses.replace(windows, history_xy_m=np.ascontiguousarray(history))


def young_track_histories(raw: Windows, filtered_xy_m: NDArrayFloat, valid: NDArrayBool, step_s: float) -> NDArrayFloat:
    """(W, H, 2) histories as the tracker holds them when each track exists only over its valid rows.

    A track seen for m frames has a filter started at its first frame, not the last m positions
    of a filter that ran over all H (the agent pads such young tracks): the windows cut short
    are filtered again from their raw suffix; full windows keep `filtered_xy_m`."""
    from vehicle_agent.config import TrackerConfig
    from vehicle_agent.prediction.evaluation import filtered_tracks

    history = filtered_xy_m.copy()
    kept = valid.sum(axis=1)
    h = raw.history_steps
    tracker = TrackerConfig()
    for m in np.unique(kept[kept < h]).tolist():
        rows = np.flatnonzero(kept == m)
        bank = filtered_tracks(raw.history_xy_m[rows, h - m :], step_s, tracker, raw.yaw_rad[rows], raw.object_class[rows])
        history[rows, h - m :] = bank.history_xy_m[:, -m:]
    return history


WANDER_PERIOD_S = (2.0, 6.0)  # slow: a box that drifts back and forth over seconds, not per-frame noise
SYNTHETIC_PREFIX = "builtin:"


def add_wander(windows: Windows, amplitude_m: float, probability: float, step_s: float, rng: np.random.Generator) -> Windows:
    """`windows` with a slow wander added to a `probability` share of the synthetic ones (history and future alike).

    Real tracks of a standing car wander: box centres of annotations and tracker outputs drift
    by centimetres, back and forth over seconds (the AV2 forecasting scenario's standing vehicles:
    2-17 cm std, median apparent speed 0.03-0.12 m/s). The procedural scenes have none of it, so
    a model trained on them reads any slow motion as a car pulling away. The offset is
    A sin(2 pi t / T + phase) along a random direction, A ~ U(0, amplitude_m), T ~ U(WANDER_PERIOD_S),
    on every history and future step of the window, so the truth wanders with it."""
    synthetic = np.array([name.startswith(SYNTHETIC_PREFIX) for name in windows.sources], dtype=bool)
    chosen = (
        np.flatnonzero(synthetic[windows.source_index] & (rng.random(len(windows)) < probability))
        if len(windows)
        else np.zeros(0, dtype=np.int64)
    )
    if amplitude_m <= 0.0 or chosen.size == 0:
        return windows
    h, f = windows.history_steps, windows.horizon_steps
    t_s = np.arange(-(h - 1), f + 1) * step_s  # (H + F,) the current position at 0
    amplitude = rng.uniform(0.0, amplitude_m, chosen.size)
    period = rng.uniform(*WANDER_PERIOD_S, chosen.size)
    phase = rng.uniform(0.0, 2.0 * np.pi, chosen.size)
    direction = rng.uniform(0.0, 2.0 * np.pi, chosen.size)
    offset = amplitude[:, None] * np.sin(2.0 * np.pi * t_s[None, :] / period[:, None] + phase[:, None])  # (C, H + F)
    offset_xy = offset[..., None] * np.stack([np.cos(direction), np.sin(direction)], axis=-1)[:, None, :]
    history, future = windows.history_xy_m.copy(), windows.future_xy_m.copy()
    history[chosen] += offset_xy[:, :h]
    future[chosen] += offset_xy[:, h:]
    return dataclasses.replace(windows, history_xy_m=history, future_xy_m=future)


def truncated_validity(n: int, history_steps: int, probability: float, rng: np.random.Generator) -> NDArrayBool:
    """(n, H) masks: all valid, except that a `probability` share keeps only its last m rows, m ~ U{1..H-1}."""
    keep = np.full(n, history_steps)
    cut = rng.random(n) < probability
    keep[cut] = rng.integers(1, history_steps, size=int(cut.sum()))
    return np.arange(history_steps)[None, :] >= (history_steps - keep)[:, None]


def _tensors(config: ModelConfig, windows: Windows, valid: NDArrayBool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    features, origin, heading = base_features(config, windows.history_xy_m, valid, windows.yaw_rad, windows.object_class)
    targets = _step_targets(windows, origin, heading) / config.displacement_scale_m
    return torch.from_numpy(features.astype(np.float32)), torch.from_numpy(valid), torch.from_numpy(targets.astype(np.float32))


def _validate(
    network: torch.nn.Module, config: ModelConfig, data: tuple[torch.Tensor, ...], nll_target: str, batch_size: int
) -> tuple[float, float]:
    """(validation NLL, final displacement error in m) of `network` on fixed tensors."""
    features, valid, targets = data
    total_nll, total_fde, n = 0.0, 0.0, features.shape[0]
    network.eval()
    with torch.inference_mode():
        for start in range(0, n, 4 * batch_size):
            rows = slice(start, start + 4 * batch_size)
            mean, var = gaussian_steps(network, features[rows], valid[rows], config)
            count = mean.shape[0]
            total_nll += float(prediction_nll(mean, var, targets[rows], nll_target)) * count
            error = (mean - targets[rows]).sum(dim=1) * config.displacement_scale_m
            total_fde += float(torch.linalg.norm(error, dim=-1).sum())
    network.train()
    return total_nll / n, total_fde / n


def train_predictor(
    windows: Windows, recipe: TrainingRecipe, data_specs: dict[str, Any] | None = None, progress: ProgressFn = _silent
) -> Checkpoint:
    """Train one predictor on `windows` (split by object into training and validation) per `recipe`.

    Args:
        windows: windows with H = recipe.history_steps and F = recipe.horizon_steps.
        recipe: the training recipe.
        data_specs: what the windows were built from, recorded in the checkpoint.
        progress: called after every batch and, with its report, after every epoch.
    """
    if windows.history_steps != recipe.history_steps or windows.horizon_steps != recipe.horizon_steps:
        raise ValueError(
            f"windows have {windows.history_steps} history and {windows.horizon_steps} horizon steps; "
            f"the recipe needs {recipe.history_steps} and {recipe.horizon_steps}"
        )
    started = time.perf_counter()
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(recipe.threads)
    # oneDNN's LSTM kernels re-plan whenever the autograd pattern changes (the FGSM term asks
    # for input gradients on every other pass): 30-100x slower per batch here; the native
    # kernels are steady.
    previous_mkldnn = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = False  # type: ignore[assignment]  # torch types the flag as its descriptor
    try:
        raw = windows
        if recipe.filter_history:
            windows = filtered_windows(windows, recipe.step_s)
        rng = np.random.Generator(np.random.PCG64(recipe.seed))
        train_mask, val_mask = split_by_group(windows, recipe.validation_fraction, rng)
        train, val = windows.select(train_mask), windows.select(val_mask)
        raw_train = raw.select(train_mask)
        if len(train) == 0 or len(val) == 0:
            raise ValueError(f"too few windows to train and validate ({len(windows)}); add data or lower the stride")
        position_scale_m, displacement_scale_m = normalisation(train, recipe.rotate_to_heading)
        config = ModelConfig(
            kind=recipe.kind,
            history_steps=recipe.history_steps,
            horizon_steps=recipe.horizon_steps,
            step_s=recipe.step_s,
            hidden_size=recipe.hidden_size,
            num_layers=recipe.num_layers,
            num_heads=recipe.num_heads,
            feedforward_size=recipe.feedforward_size,
            dropout=recipe.dropout,
            position_scale_m=position_scale_m,
            displacement_scale_m=displacement_scale_m,
            rotate_to_heading=recipe.rotate_to_heading,
            min_step_std_m=recipe.min_step_std_m,
            kinematic_skip=recipe.kinematic_skip,
            correction_ramp=recipe.correction_ramp,
            correction_ramp_power=recipe.correction_ramp_power,
        )
        torch.manual_seed(recipe.seed)
        network = build_network(config)
        network.train()
        optimiser = torch.optim.Adam(network.parameters(), lr=recipe.learning_rate)
        # Cosine decay over the epoch budget: large steps early, fine ones when early stopping nears.
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=recipe.max_epochs, eta_min=0.05 * recipe.learning_rate)
        val_data = _tensors(config, val, np.ones((len(val), recipe.history_steps), dtype=bool))
        epsilon = recipe.epsilon_m / position_scale_m  # the FGSM step in the network's input units
        n_batches = (len(train) + recipe.batch_size - 1) // recipe.batch_size
        best_nll, best_epoch, best_state = float("inf"), 0, copy.deepcopy(network.state_dict())
        reports: list[EpochReport] = []
        for epoch in range(1, recipe.max_epochs + 1):
            valid = truncated_validity(len(train), recipe.history_steps, recipe.truncate_probability, rng)
            epoch_train, epoch_raw, filtered = train, raw_train, train.history_xy_m
            if recipe.wander_amplitude_m > 0.0:
                epoch_raw = add_wander(raw_train, recipe.wander_amplitude_m, recipe.wander_probability, recipe.step_s, rng)
                epoch_train = dataclasses.replace(train, future_xy_m=epoch_raw.future_xy_m)
                filtered = filtered_windows(epoch_raw, recipe.step_s).history_xy_m if recipe.filter_history else epoch_raw.history_xy_m
            if recipe.filter_history:
                epoch_train = dataclasses.replace(
                    epoch_train, history_xy_m=young_track_histories(epoch_raw, filtered, valid, recipe.step_s)
                )
            elif recipe.wander_amplitude_m > 0.0:
                epoch_train = dataclasses.replace(epoch_train, history_xy_m=filtered)
            features, valid_t, targets = _tensors(config, epoch_train, valid)
            order = torch.from_numpy(rng.permutation(len(train)))
            loss_sum = 0.0
            for batch in range(n_batches):
                rows = order[batch * recipe.batch_size : (batch + 1) * recipe.batch_size]
                loss, _ = training_loss(
                    network,
                    config,
                    features[rows],
                    valid_t[rows],
                    targets[rows],
                    nll_target=recipe.nll_target,
                    epsilon=epsilon,
                    adversarial_weight=recipe.adversarial_weight,
                    beta=recipe.beta_nll,
                    attack_moves_skip=recipe.attack_moves_skip,
                )
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                # The NLL's 1/variance term makes rare large gradients; clipping keeps one batch from undoing an epoch.
                torch.nn.utils.clip_grad_norm_(network.parameters(), recipe.gradient_clip_norm)
                optimiser.step()
                loss_sum += float(loss.detach()) * rows.shape[0]
                progress(epoch, batch + 1, n_batches, None)
            schedule.step()
            val_nll, val_fde_m = _validate(network, config, val_data, recipe.nll_target, recipe.batch_size)
            improved = val_nll < best_nll
            if improved:
                best_nll, best_epoch, best_state = val_nll, epoch, copy.deepcopy(network.state_dict())
            report = EpochReport(epoch, loss_sum / len(train), val_nll, val_fde_m, improved)
            reports.append(report)
            progress(epoch, n_batches, n_batches, report)
            if epoch - best_epoch >= recipe.patience_epochs:
                break
    finally:
        torch.backends.mkldnn.enabled = previous_mkldnn
        torch.set_num_threads(previous_threads)
    training = {
        "recipe": dataclasses.asdict(recipe),
        "data": data_specs or {},
        "windows": {
            "train": len(train),
            "validation": len(val),
            "train_objects": int(np.unique(train.group).size),
            "validation_objects": int(np.unique(val.group).size),
        },
        "sources": list(windows.sources),
        "epochs_run": len(reports),
        "best_epoch": best_epoch,
        "best_validation_nll": best_nll,
        "epochs": [dataclasses.asdict(r) for r in reports],
        "training_time_s": time.perf_counter() - started,
        "torch_version": str(torch.__version__),
    }
    return Checkpoint(config=config, state_dict=best_state, training=training)
