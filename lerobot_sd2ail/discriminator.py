"""Discriminators D(s, a) in (0, 1): diffusion-based (SD2AIL/DiffAIL) or a GAIL-style MLP; losses and reward."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_sd2ail.cpu_linear import Linear
from lerobot_sd2ail.diffusion import GaussianDiffusion


class DiffusionDiscriminator(nn.Module):
    """D(s,a) from the denoising error of a diffusion model over x = (s, a)."""

    def __init__(self, obs_dim: int, action_dim: int, **diffusion_kwargs):
        super().__init__()
        self.diffusion = GaussianDiffusion(
            obs_dim + action_dim, slice(obs_dim, obs_dim + action_dim), **diffusion_kwargs
        )

    def train_confidence(self, x: Tensor) -> Tensor:
        """D used in the discriminator loss (one random t per sample; differentiable)."""
        return self.diffusion.train_confidence(x)

    def confidence(self, x: Tensor) -> Tensor:
        """D averaged over all T steps; used for reward, the pseudo-expert filter and tau."""
        return self.diffusion.confidence(x)


class MLPDiscriminator(nn.Module):
    """GAIL-style D(s,a) = sigmoid(f(s, a)) (the ablation without diffusion)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden_dim: int = 256, num_layers: int = 2):
        super().__init__()
        layers: list[nn.Module] = []
        in_dim = obs_dim + action_dim
        for _ in range(num_layers):
            layers += [Linear(in_dim, hidden_dim), nn.Tanh()]
            in_dim = hidden_dim
        layers.append(Linear(in_dim, 1))
        self.net = nn.Sequential(*layers)

    def train_confidence(self, x: Tensor) -> Tensor:
        return torch.sigmoid(self.net(x).squeeze(-1))

    def confidence(self, x: Tensor) -> Tensor:
        return self.train_confidence(x)


def bce(d: Tensor, target: float, eps: float) -> Tensor:
    """Per-sample binary cross-entropy of confidences d against a constant label."""
    d = d.clamp(eps, 1.0 - eps)
    return -(target * d.log() + (1.0 - target) * (1.0 - d).log())


def discriminator_loss(
    d_expert: Tensor,
    w_expert: Tensor,
    d_agent: Tensor,
    d_pseudo: Tensor | None,
    w_pseudo: Tensor | None,
    eps: float,
) -> tuple[Tensor, dict[str, Tensor]]:
    """L_D = mean(w_E BCE(D_E, 1)) + mean(BCE(D_agent, 0)) + mean(w_P BCE(D_P, 1)) (each term its own mean)."""
    terms = {
        "loss_d_expert": (w_expert * bce(d_expert, 1.0, eps)).mean(),
        "loss_d_agent": bce(d_agent, 0.0, eps).mean(),
    }
    if d_pseudo is not None and w_pseudo is not None and d_pseudo.numel() > 0:
        terms["loss_d_pseudo"] = (w_pseudo * bce(d_pseudo, 1.0, eps)).mean()
    return sum(terms.values()), terms


def gradient_penalty(disc: nn.Module, x_expert: Tensor, x_agent: Tensor) -> Tensor:
    """WGAN-GP style E[(||grad_x D(x_hat)|| - 1)^2] on random interpolates of expert and agent samples.

    With fewer agent than expert rows, the expert rows are taken evenly spaced through the batch (it is laid out
    trajectory by trajectory, so each trajectory keeps its share)."""
    n = min(x_expert.shape[0], x_agent.shape[0])
    spread = torch.arange(n, device=x_expert.device) * x_expert.shape[0] // n
    mix = torch.rand(n, 1, device=x_expert.device)
    x_hat = (mix * x_expert[spread] + (1.0 - mix) * x_agent[:n]).requires_grad_(True)
    d = disc.train_confidence(x_hat)
    (grad,) = torch.autograd.grad(d.sum(), x_hat, create_graph=True)
    return (grad.norm(dim=-1) - 1.0).pow(2).mean()


def surrogate_reward(d: Tensor, eps: float, form: str = "softplus") -> Tensor:
    """R(s,a) = -log(1 - D(s,a)) ("softplus" of D's logit, the paper's), or log D - log(1 - D) ("logit", AIRL's
    form: negative where D < 1/2); D clamped into [eps, 1 - eps] so it stays finite."""
    d = d.clamp(eps, 1.0 - eps)
    if form == "logit":
        return torch.log(d) - torch.log1p(-d)
    return -torch.log1p(-d)


def make_discriminator(kind: str, obs_dim: int, action_dim: int, **kwargs) -> nn.Module:
    """'diffusion' or 'mlp' discriminator over (s, a)."""
    if kind == "diffusion":
        return DiffusionDiscriminator(obs_dim, action_dim, **kwargs)
    return MLPDiscriminator(obs_dim, action_dim, hidden_dim=kwargs.get("hidden_dim", 256))
