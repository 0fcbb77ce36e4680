"""Training loss: the paper's Gaussian NLL (hand-computed) and the FGSM adversarial term."""

from __future__ import annotations

import math

import pytest
import torch

from vehicle_agent.prediction.learned import build_network
from vehicle_agent.prediction.losses import fgsm_perturbation, gaussian_nll, prediction_nll, training_loss
from vehicle_agent.prediction.model_config import ModelConfig


def test_nll_against_a_hand_computed_value() -> None:
    # One sample, two steps: per step (dx^2 / 2 sx^2 + dy^2 / 2 sy^2 + (log sx^2 + log sy^2) / 2), averaged over steps.
    target = torch.tensor([[[1.0, 2.0], [0.0, -1.0]]])
    mean = torch.tensor([[[0.0, 2.0], [0.5, 0.0]]])
    var = torch.tensor([[[2.0, 1.0], [0.5, 4.0]]])
    step1 = 1.0 / (2 * 2.0) + 0.0 + (math.log(2.0) + math.log(1.0)) / 2
    step2 = 0.25 / (2 * 0.5) + 1.0 / (2 * 4.0) + (math.log(0.5) + math.log(4.0)) / 2
    assert float(gaussian_nll(target, mean, torch.log(var))) == pytest.approx((step1 + step2) / 2, rel=1e-6)
    assert float(prediction_nll(mean, var, target, "steps")) == pytest.approx((step1 + step2) / 2, rel=1e-6)


def test_integrated_nll_scores_cumulative_positions_with_summed_variances() -> None:
    target_step = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])
    mean_step = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    var_step = torch.tensor([[[1.0, 1.0], [3.0, 1.0]]])
    # Positions: truth (1, 0), (2, 0); mean (1, 0), (1, 0); variances (1, 1), (4, 2).
    step1 = 0.0 + 0.0 + 0.0
    step2 = 1.0 / (2 * 4.0) + 0.0 + (math.log(4.0) + math.log(2.0)) / 2
    assert float(prediction_nll(mean_step, var_step, target_step, "integrated")) == pytest.approx((step1 + step2) / 2, rel=1e-6)


def test_beta_nll_weights_terms_by_variance_but_keeps_a_perfect_fit_at_its_value() -> None:
    target = torch.zeros(1, 1, 2)
    log_var = torch.log(torch.tensor([[[4.0, 4.0]]]))
    plain = float(gaussian_nll(target, target, log_var))
    assert float(gaussian_nll(target, target, log_var, beta=0.5)) == pytest.approx(plain * 2.0)  # var^0.5 = 2


def test_unknown_nll_target_is_rejected() -> None:
    with pytest.raises(ValueError, match="nll_target"):
        prediction_nll(torch.zeros(1, 1, 2), torch.ones(1, 1, 2), torch.zeros(1, 1, 2), "mse")


def test_fgsm_moves_valid_positions_by_epsilon_times_the_gradient_sign() -> None:
    features = torch.zeros(1, 3, 5)
    gradient = torch.tensor([[[0.3, -2.0, 9.0, 9.0, 9.0], [-1e-3, 0.0, 9.0, 9.0, 9.0], [5.0, 5.0, 9.0, 9.0, 9.0]]])
    valid = torch.tensor([[True, True, False]])
    perturbed = fgsm_perturbation(features, valid, gradient, 0.1)
    expected = torch.tensor([[[0.1, -0.1], [-0.1, 0.0], [0.0, 0.0]]])
    torch.testing.assert_close(perturbed[..., :2], expected)
    torch.testing.assert_close(perturbed[..., 2:], features[..., 2:])  # mask and class channels untouched


def _batch() -> tuple[ModelConfig, torch.nn.Module, torch.Tensor, torch.Tensor, torch.Tensor]:
    config = ModelConfig(kind="lstm", history_steps=4, horizon_steps=3, step_s=0.1, hidden_size=8)
    torch.manual_seed(0)
    network = build_network(config)
    generator = torch.Generator().manual_seed(1)
    base = torch.zeros(6, 4, 3 + config.n_classes)
    base[..., :2] = torch.cumsum(torch.rand(6, 4, 2, generator=generator), dim=1) - 2.0
    base[..., 2] = 1.0
    base[..., 3] = 1.0
    valid = torch.ones(6, 4, dtype=torch.bool)
    target = torch.rand(6, 3, 2, generator=generator)
    return config, network, base, valid, target


def test_adversarial_term_adds_the_loss_of_the_sign_gradient_perturbed_input() -> None:
    from vehicle_agent.prediction.learned import gaussian_steps

    config, network, base, valid, target = _batch()
    clean_total, clean = (
        t.detach()
        for t in training_loss(network, config, base, valid, target, nll_target="integrated", epsilon=0.0, adversarial_weight=1.0)
    )
    total, clean_again = (
        t.detach()
        for t in training_loss(network, config, base, valid, target, nll_target="integrated", epsilon=0.05, adversarial_weight=0.5)
    )
    assert float(clean_total) == pytest.approx(float(clean)) and float(clean_again) == pytest.approx(float(clean))
    assert float(total) != pytest.approx(float(clean))

    # The same total by hand: sign of dL/dx on the positions, one step of epsilon, weighted sum.
    inputs = base.clone().requires_grad_(True)
    mean, var = gaussian_steps(network, inputs, valid, config)
    loss = prediction_nll(mean, var, target, "integrated")
    (gradient,) = torch.autograd.grad(loss, inputs)
    moved = base.clone()
    moved[..., :2] += 0.05 * torch.sign(gradient[..., :2])
    mean_adv, var_adv = gaussian_steps(network, moved, valid, config)
    adversarial = prediction_nll(mean_adv, var_adv, target, "integrated").detach()
    assert float(total) == pytest.approx(float(loss.detach() + 0.5 * adversarial), rel=1e-6)
    # The worst-case step raises the loss (to first order it must).
    assert float(adversarial) > float(loss.detach())


def test_adversarial_loss_backpropagates_to_the_weights() -> None:
    config, network, base, valid, target = _batch()
    total, _ = training_loss(network, config, base, valid, target, nll_target="steps", epsilon=0.05, adversarial_weight=1.0)
    total.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in network.parameters())


def test_attack_can_leave_the_kinematic_skip_on_the_clean_history() -> None:
    config, network, base, valid, target = _batch()
    config = ModelConfig(**{**config.to_json(), "kinematic_skip": "tracker"})
    with torch.no_grad():  # a network whose output ignores its input: only the skip can react to the attack
        for parameter in network.parameters():
            parameter.zero_()
    kwargs = {"nll_target": "integrated", "epsilon": 0.05, "adversarial_weight": 1.0}
    kept_total, kept_clean = training_loss(network, config, base, valid, target, attack_moves_skip=False, **kwargs)  # type: ignore[arg-type]
    moved_total, moved_clean = training_loss(network, config, base, valid, target, attack_moves_skip=True, **kwargs)  # type: ignore[arg-type]
    assert kept_total.item() == pytest.approx(2.0 * kept_clean.item(), rel=1e-6)  # the attack cannot hurt a clean skip
    assert moved_total.item() > 2.0 * moved_clean.item()  # the moved skip does
