"""Training loss of the learned predictors (paper section 4.2): Gaussian NLL plus a gradient-sign
(FGSM) adversarial term on the history input.

NLL (per sample, the paper's form without the constant log 2 pi):
    L = 1/F sum_k [ (d_x,k - mu_x,k)^2 / (2 s_x,k^2) + (d_y,k - mu_y,k)^2 / (2 s_y,k^2)
                    + (log s_x,k^2 + log s_y,k^2) / 2 ]
averaged over the batch. Its target is chosen by `nll_target`:
    "integrated"  d_k = s(t+k) - s(t), mu_k and s_k^2 the cumulative sums of the predicted step
                  displacements and variances: the network still outputs per-step Gaussian
                  displacements, but it is scored on the positions it will be used for, so the
                  summed variances (independence assumption) are what gets calibrated;
    "steps"       d_k = s(t+k) - s(t+k-1) against each step's own mean and variance.

Adversarial term: x_adv = x + epsilon * sign(dL/dx) on the valid history positions (normalised
model frame; the derived channels follow the moved positions, the mask and class channels are
not perturbed), and the total loss is L(x) + adversarial_weight * L(x_adv).
"""

from __future__ import annotations

import torch
from torch import nn

from vehicle_agent.prediction.learned import gaussian_steps
from vehicle_agent.prediction.model_config import ModelConfig
from vehicle_agent.prediction.recipe import NLL_TARGETS


def gaussian_nll(target: torch.Tensor, mean: torch.Tensor, log_var: torch.Tensor, beta: float = 0.0) -> torch.Tensor:
    """Mean over the batch of the per-sample NLL above, for (B, F, 2) tensors.

    beta > 0 weights every term by its variance^beta, held constant in the gradient (beta-NLL,
    Seitzer et al., ICLR 2022): the plain NLL (beta = 0) scales a sample's pull on its mean by
    1 / variance, so a few near-certain samples (parked cars) steer the means while the moving
    traffic that carries the error barely trains them; the weighting leaves the optimum of the
    variances where it is and restores the mean's gradient (beta = 1: that of squared error)."""
    per_axis = 0.5 * (target - mean) ** 2 * torch.exp(-log_var) + 0.5 * log_var
    if beta > 0.0:
        per_axis = per_axis * torch.exp(beta * log_var).detach()
    return per_axis.sum(dim=-1).mean(dim=-1).mean()


def prediction_nll(
    mean_step: torch.Tensor, var_step: torch.Tensor, target_step: torch.Tensor, nll_target: str, beta: float = 0.0
) -> torch.Tensor:
    """NLL of (B, F, 2) step-displacement means and variances against (B, F, 2) true step displacements."""
    if nll_target == "steps":
        return gaussian_nll(target_step, mean_step, torch.log(var_step), beta)
    if nll_target == "integrated":
        return gaussian_nll(
            torch.cumsum(target_step, dim=1), torch.cumsum(mean_step, dim=1), torch.log(torch.cumsum(var_step, dim=1)), beta
        )
    raise ValueError(f"nll_target must be one of {', '.join(NLL_TARGETS)}, got {nll_target!r}")


def fgsm_perturbation(features: torch.Tensor, valid: torch.Tensor, gradient: torch.Tensor, epsilon: float) -> torch.Tensor:
    """(B, H, C) features with the valid rows' position channels moved by epsilon * sign(gradient)."""
    step = epsilon * torch.sign(gradient[..., :2]) * valid[..., None].to(features.dtype)
    perturbed = features.clone()
    perturbed[..., :2] = features[..., :2] + step
    return perturbed


def training_loss(
    network: nn.Module,
    config: ModelConfig,
    features: torch.Tensor,
    valid: torch.Tensor,
    target_step: torch.Tensor,
    *,
    nll_target: str,
    epsilon: float,
    adversarial_weight: float,
    beta: float = 0.0,
    attack_moves_skip: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(total loss to minimise, clean NLL) of one batch of base features (learned.base_features);
    `epsilon` in normalised position units (0: no adversarial term).

    The attack moves the history positions; every derived channel (step displacements, fitted
    kinematics, the skip) is recomputed from the moved positions (learned.expand_features), so
    the perturbed input is a consistent history and the gradient sign is that of the loss with
    respect to the positions themselves. With `attack_moves_skip` off the skip stays that of the
    clean history: the attack then trains the network's correction to be robust, instead of
    teaching it to undo shifts of the Kalman rollout that no real tracker state would make."""

    def nll(inputs: torch.Tensor, skip_base: torch.Tensor | None = None) -> torch.Tensor:
        mean, var = gaussian_steps(network, inputs, valid, config, skip_base)
        return prediction_nll(mean, var, target_step, nll_target, beta)

    if epsilon <= 0.0 or adversarial_weight <= 0.0:
        clean = nll(features)
        return clean, clean
    inputs = features.detach().requires_grad_(True)
    clean = nll(inputs)
    (gradient,) = torch.autograd.grad(clean, inputs, retain_graph=True)
    adversarial = nll(fgsm_perturbation(features, valid, gradient.detach(), epsilon), None if attack_moves_skip else features.detach())
    return clean + adversarial_weight * adversarial, clean
