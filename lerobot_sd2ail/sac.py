"""SAC: tanh-Gaussian actor, fused twin critics with Polyak targets, automatic temperature, and the SAC losses."""

from __future__ import annotations

import copy
import math
from typing import Protocol

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_sd2ail.cpu_linear import Linear, ensemble_linear


def mlp(in_dim: int, hidden: list[int], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [Linear(in_dim, h), nn.ReLU()]
        in_dim = h
    layers.append(Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class TanhGaussianActor(nn.Module):
    """pi(a|s): a = tanh(u), u ~ N(mu(s), sigma(s)); actions in [-1, 1]."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], log_std_min: float, log_std_max: float):
        super().__init__()
        self.trunk = mlp(obs_dim, hidden[:-1], hidden[-1])
        self.head = Linear(hidden[-1], 2 * action_dim)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def distribution(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        mean, log_std = self.head(F.relu(self.trunk(obs))).chunk(2, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Reparameterised a ~ pi(.|s) and log pi(a|s) with the tanh change of variables."""
        return self.sample_with_distribution(obs)[:2]

    def sample_with_distribution(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(a, log pi(a|s), pre-tanh mean, clamped log std) for one reparameterised sample."""
        mean, log_std = self.distribution(obs)
        u = mean + log_std.exp() * torch.randn_like(mean)
        return torch.tanh(u), tanh_gaussian_log_prob(u, mean, log_std), mean, log_std

    def deterministic(self, obs: Tensor) -> Tensor:
        return torch.tanh(self.distribution(obs)[0])

    def log_prob(self, obs: Tensor, action: Tensor) -> Tensor:
        """log pi(a|s) of given actions in (-1, 1) (behaviour cloning)."""
        mean, log_std = self.distribution(obs)
        u = torch.atanh(action.clamp(-1.0 + 1e-6, 1.0 - 1e-6))
        return tanh_gaussian_log_prob(u, mean, log_std)

    def bc_loss(self, obs: Tensor, action: Tensor, kind: str) -> Tensor:
        """Behaviour cloning of actions in (-1, 1): "nll" = -log pi(a|s); "mse" = ||tanh(mu(s)) - a||^2 summed over
        action dims (sigma untouched), each a batch mean."""
        if kind == "nll":
            return -self.log_prob(obs, action).mean()
        return (self.deterministic(obs) - action).pow(2).sum(-1).mean()


def tanh_gaussian_log_prob(u: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """log N(u; mean, std) - sum log(1 - tanh(u)^2), the latter as 2 (log 2 - u - softplus(-2u))."""
    gauss = -0.5 * ((u - mean) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    correction = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return (gauss - correction).sum(dim=-1)


class EnsembleLinear(nn.Module):
    """E independent Linear layers evaluated with one batched matmul (one oneDNN linear each on that backend)."""

    linear_backend: str = "aten"  # cpu_linear.set_backend

    def __init__(self, ensemble: int, in_dim: int, out_dim: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)
        self.weight = nn.Parameter(torch.empty(ensemble, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(ensemble, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: Tensor, detach_params: bool = False) -> Tensor:
        w, b = (self.weight.detach(), self.bias.detach()) if detach_params else (self.weight, self.bias)
        return ensemble_linear(x, w, b, self.linear_backend)


class TwinCritic(nn.Module):
    """Q_1, Q_2 fused into one ensemble MLP: (s, a) -> (2, B); `layer_norm` normalises every hidden layer's
    pre-activations (no affine parameters), which bounds how far Q extrapolates off the replay's (s, a)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], ensemble: int = 2, layer_norm: bool = False):
        super().__init__()
        dims = [obs_dim + action_dim, *hidden, 1]
        self.ensemble = ensemble
        self.layer_norm = layer_norm
        self.layers = nn.ModuleList(EnsembleLinear(ensemble, i, o) for i, o in zip(dims[:-1], dims[1:], strict=True))

    def forward(self, obs: Tensor, action: Tensor, detach_params: bool = False) -> Tensor:
        """Q-values; `detach_params` blocks gradients into the critic (used by the actor loss)."""
        x = torch.cat([obs, action], dim=-1).expand(self.ensemble, -1, -1)
        for i, layer in enumerate(self.layers):
            x = layer(x, detach_params)
            if i < len(self.layers) - 1:
                x = F.relu(F.layer_norm(x, x.shape[-1:]) if self.layer_norm else x)
        return x.squeeze(-1)


class SACSettings(Protocol):
    """The SAC fields of a config (SD2AILConfig has them all)."""

    actor_hidden_dims: list[int]
    critic_hidden_dims: list[int]
    critic_layer_norm: bool
    log_std_min: float
    log_std_max: float
    init_temperature: float
    target_entropy_scale: float
    discount: float
    entropy_backup: bool
    polyak_tau: float
    actor_ema_tau: float
    actor_mean_reg: float
    actor_log_std_reg: float


class SAC(nn.Module):
    """Actor, twin critics (+ Polyak target), log-temperature; losses read like Haarnoja et al. (2018)."""

    def __init__(self, obs_dim: int, action_dim: int, config: SACSettings):
        super().__init__()
        self.actor = TanhGaussianActor(
            obs_dim, action_dim, config.actor_hidden_dims, config.log_std_min, config.log_std_max
        )
        self.critic = TwinCritic(obs_dim, action_dim, config.critic_hidden_dims, layer_norm=config.critic_layer_norm)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_ema_tau = config.actor_ema_tau
        self.actor_ema = copy.deepcopy(self.actor).requires_grad_(False) if config.actor_ema_tau > 0 else None
        self.log_alpha = nn.Parameter(torch.tensor(math.log(config.init_temperature)))
        self.target_entropy = -config.target_entropy_scale * action_dim
        self.discount = config.discount
        self.entropy_backup = config.entropy_backup
        self.polyak_tau = config.polyak_tau
        self.mean_reg, self.log_std_reg = config.actor_mean_reg, config.actor_log_std_reg

    @property
    def alpha(self) -> Tensor:
        return self.log_alpha.exp().detach()

    def critic_loss(self, obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor, done: Tensor) -> Tensor:
        """sum_i E[(Q_i(s,a) - y)^2], y = r + gamma (1 - d) (min_i Q'_i(s', a') - alpha log pi(a'|s')); without
        `entropy_backup` the target drops the entropy term: y = r + gamma (1 - d) min_i Q'_i(s', a')."""
        with torch.no_grad():
            next_action, next_log_pi = self.actor.sample(next_obs)
            v_next = self.critic_target(next_obs, next_action).min(dim=0).values
            if self.entropy_backup:
                v_next = v_next - self.alpha * next_log_pi
            y = reward + self.discount * (1.0 - done) * v_next
        return (self.critic(obs, action) - y).pow(2).mean(dim=1).sum()

    def actor_and_temperature_loss(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """L_pi = E[alpha log pi(a|s) - min_i Q_i(s,a)] through frozen critics, plus the reference's small penalties
        w_mu E[mu^2] + w_sigma E[log sigma^2]; L_alpha = -E[log alpha (log pi + H)]."""
        action, log_pi, mean, log_std = self.actor.sample_with_distribution(obs)
        q = self.critic(obs, action, detach_params=True).min(dim=0).values
        penalty = self.mean_reg * mean.pow(2).mean() + self.log_std_reg * log_std.pow(2).mean()
        actor_loss = (self.alpha * log_pi - q).mean() + penalty
        temperature_loss = -(self.log_alpha * (log_pi.detach() + self.target_entropy)).mean()
        return actor_loss, temperature_loss, log_pi.detach()

    @torch.no_grad()
    def update_target(self) -> None:
        """theta' <- tau theta + (1 - tau) theta' (critic targets), and the actor average theta_bar likewise."""
        torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), self.polyak_tau)
        if self.actor_ema is not None:
            torch._foreach_lerp_(list(self.actor_ema.parameters()), list(self.actor.parameters()), self.actor_ema_tau)

    def acting_actor(self, deterministic: bool, eval_actor: str) -> TanhGaussianActor:
        """The actor that acts: the weight average for deterministic actions when there is one and `eval_actor` is
        "ema", else the online actor."""
        use_ema = deterministic and self.actor_ema is not None and eval_actor == "ema"
        return self.actor_ema if use_ema else self.actor
