"""SD2AILModel: the policy's networks and spaces, without lerobot-train: acting, scoring, checked loading.

The SAC actor-critic, the discriminator, the expert observation statistics and the env's action bounds, with the maps
between the env's space and the model space (normalised observation, action in [-1, 1]) that the actor, the
discriminator and every buffer share. `modeling_sd2ail.SD2AILPolicy` adds lerobot-train's hooks on top; the training
layer (`learner.py`) computes one update from this class and an online run.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE
from safetensors.torch import load_file
from torch import Tensor

from lerobot_sd2ail import internals
from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig
from lerobot_sd2ail.cpu_linear import onednn_available, set_backend
from lerobot_sd2ail.diffusion import native_bf16
from lerobot_sd2ail.discriminator import make_discriminator
from lerobot_sd2ail.errors import CheckpointError
from lerobot_sd2ail.preflight import check_env_fits
from lerobot_sd2ail.sac import SAC

logger = logging.getLogger(__name__)
ACTOR, ACTOR_AVERAGE = "sac.actor.", "sac.actor_ema."


def fit_actor_average(state: dict[str, torch.Tensor], ema_tau: float, model_file: str) -> dict[str, torch.Tensor]:
    """The checkpoint's state for a config whose actor_ema_tau differs from its training run's: a checkpoint without
    an actor average starts one at its actor (theta_bar = theta); an average that the config does not keep is left
    out (its online actor acts)."""
    has_average = any(k.startswith(ACTOR_AVERAGE) for k in state)
    if ema_tau > 0 and not has_average:
        logger.info("sd2ail: %s holds no actor average; actor_ema_tau=%g starts it at the actor", model_file, ema_tau)
        return {**state, **{ACTOR_AVERAGE + k[len(ACTOR):]: v.clone() for k, v in state.items()
                            if k.startswith(ACTOR)}}
    if ema_tau == 0 and has_average:
        logger.info("sd2ail: actor_ema_tau=0 leaves out the actor average of %s: its online actor acts", model_file)
        return {k: v for k, v in state.items() if not k.startswith(ACTOR_AVERAGE)}
    return state


def load_checked(model: PreTrainedPolicy, model_file: str, map_location: str) -> PreTrainedPolicy:
    """Strict loading: a corrupted file, non-finite weights, an env of other dims or another config's: one error."""
    try:
        state = load_file(model_file, device=map_location)
    except Exception as e:  # safetensors raises its own error types
        raise CheckpointError(f"corrupted sd2ail checkpoint {model_file}: {e}") from e
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"sd2ail checkpoint {model_file} has non-finite values in {bad[:5]}")
    check_env_fits(model.config, state, model_file)
    state = fit_actor_average(state, model.config.actor_ema_tau, model_file)
    expected = model.state_dict()
    missing, unexpected = sorted(expected.keys() - state.keys()), sorted(state.keys() - expected.keys())
    shapes = [k for k in expected.keys() & state.keys() if expected[k].shape != state[k].shape]
    if missing or unexpected or shapes:
        raise CheckpointError(
            f"sd2ail checkpoint {model_file} does not fit its config.json: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}, shape mismatch {shapes[:5]}"
        )
    model.load_state_dict(state, strict=True)
    return model


@internals.loads_with(load_checked)  # strict, checked loading of model.safetensors
class SD2AILModel(PreTrainedPolicy):
    """SAC actor-critic and discriminator over the model space of one env (abstract: `SD2AILPolicy` trains it)."""

    config_class = SD2AILConfig
    name = "sd2ail"

    def __init__(self, config: SD2AILConfig, dataset_stats: dict | None = None):
        super().__init__(config)
        config.validate_features()
        self.config = config
        obs_dim, action_dim = config.obs_dim, config.action_dim
        low = torch.tensor(config.action_low or [-1.0] * action_dim, dtype=torch.float32)
        high = torch.tensor(config.action_high or [1.0] * action_dim, dtype=torch.float32)
        mean, std = torch.zeros(obs_dim), torch.ones(obs_dim)  # the identity normaliser: obs_std_floor not applied
        if config.normalize_observations and dataset_stats is not None and OBS_STATE in dataset_stats:
            mean = torch.as_tensor(np.asarray(dataset_stats[OBS_STATE]["mean"]), dtype=torch.float32).reshape(obs_dim)
            std = torch.as_tensor(np.asarray(dataset_stats[OBS_STATE]["std"]), dtype=torch.float32).reshape(obs_dim)
            std = std.clamp(min=config.obs_std_floor)
        self.register_buffer("obs_mean", mean)
        self.register_buffer("obs_std", std)
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.sac = SAC(obs_dim, action_dim, config)
        self.discriminator = None
        if config.uses_discriminator:
            self.discriminator = make_discriminator(
                config.discriminator_type, obs_dim, action_dim, steps=config.diffusion_steps,
                beta_start=config.beta_start, beta_end=config.beta_end, hidden_dim=config.disc_hidden_dim,
                num_layers=config.disc_num_layers, time_dim=config.time_embed_dim, obs_clip=config.obs_clip,
            )
            if config.discriminator_type == "diffusion":
                self.discriminator.diffusion.inference_dtype = self._inference_dtype()
        self._route_linear_layers()

    def _route_linear_layers(self) -> None:
        """Every network's float32 CPU linear layers through `cpu_float32_linear` (aten where oneDNN is missing)."""
        backend = self.config.cpu_float32_linear
        if backend == "onednn" and not onednn_available():
            logger.warning("cpu_float32_linear=onednn: this torch build has no oneDNN linear; using aten")
            backend = "aten"
        set_backend(self, backend)

    def _inference_dtype(self) -> torch.dtype | None:
        """bfloat16 for the no-grad diffusion passes when asked, or on 'auto' where the device has native bf16."""
        precision = self.config.disc_inference_precision
        if precision == "bfloat16" or (precision == "auto" and native_bf16(self.config.device or "cpu")):
            return torch.bfloat16
        return None

    # ---------------------------------------------------------------- spaces
    def normalize_obs(self, obs: Tensor) -> Tensor:
        """(obs - mean) / std with the expert statistics, clipped to +-obs_clip where that is > 0."""
        obs = (obs - self.obs_mean) / self.obs_std
        clip = self.config.obs_clip
        return obs.clamp(-clip, clip) if clip > 0 else obs

    def to_env_action(self, action: Tensor) -> Tensor:
        """[-1, 1] -> the env's action bounds."""
        return self.action_low + (action + 1.0) * 0.5 * (self.action_high - self.action_low)

    def from_env_action(self, action: Tensor) -> Tensor:
        """The env's action bounds -> [-1, 1]."""
        return (2.0 * (action - self.action_low) / (self.action_high - self.action_low) - 1.0).clamp(-1.0, 1.0)

    def model_input(self, obs: Tensor | np.ndarray, env_action: Tensor | np.ndarray) -> Tensor:
        """x = (normalised obs, action in [-1, 1]) of raw observations and env-scale actions: the discriminator's and
        the expert buffers' space."""
        obs, env_action = (torch.as_tensor(v).to(self.obs_mean) for v in (obs, env_action))
        return torch.cat([self.normalize_obs(obs), self.from_env_action(env_action)], -1)

    @torch.no_grad()
    def fit_obs_normalisation(self, observations: np.ndarray) -> None:
        """Observation mean/std of the selected expert frames only (as the reference), not of the whole dataset: a
        1-trajectory run sees nothing of the other episodes. Fixed for the run and saved with the weights."""
        obs = torch.from_numpy(observations).double()
        self.obs_mean.copy_(obs.mean(dim=0))
        self.obs_std.copy_(obs.std(dim=0, correction=0).clamp(min=self.config.obs_std_floor))

    # ---------------------------------------------------------------- acting and scoring
    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], deterministic: bool = True, **kwargs) -> Tensor:
        """tanh(mean) action in the env's bounds (evaluation; the actor average where actor_ema_tau > 0 and eval_actor
        is "ema"), or a ~ pi(.|s) of the online actor if not `deterministic`."""
        obs = self.normalize_obs(batch[OBS_STATE])
        actor = self.sac.acting_actor(deterministic, self.config.eval_actor)
        action = actor.deterministic(obs) if deterministic else actor.sample(obs)[0]
        return self.to_env_action(action)

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.select_action(batch)[:, None]

    @torch.no_grad()
    def explore(self, obs: np.ndarray) -> Tensor:
        """a ~ pi(.|s) in [-1, 1] for one raw env observation (the observation moves to the device once)."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.obs_mean.device)
        return self.sac.actor.sample(self.normalize_obs(obs_t)[None])[0][0]

    @torch.no_grad()
    def confidence(self, obs: Tensor, env_action: Tensor) -> Tensor:
        """All-T discriminator confidence D(s, a) of raw observations and env-scale actions."""
        if self.discriminator is None:
            raise ValueError("this policy has no discriminator (reward_source='env' or behavior_cloning)")
        return self.discriminator.confidence(self.model_input(obs, env_action))

    def reset(self) -> None:
        """Stateless between env steps."""

    def optim_parts(self) -> list[tuple[list[Tensor], str, str]]:
        """(parameters, lr field, betas field) of each optimised part, in param-group order."""
        parts = [(list(self.sac.critic.parameters()), "critic_lr", "sac_betas"),
                 (list(self.sac.actor.parameters()), "actor_lr", "sac_betas"),
                 ([self.sac.log_alpha], "temperature_lr", "sac_betas")]
        if self.discriminator is not None:
            parts.insert(0, (list(self.discriminator.parameters()), "disc_lr", "disc_betas"))
        return parts

    def get_optim_params(self) -> list[dict]:
        """One param group per part, each with its own lr and betas (lerobot-train builds a single Adam)."""
        cfg = self.config
        return [{"params": params, "lr": getattr(cfg, lr), "betas": getattr(cfg, betas)}
                for params, lr, betas in self.optim_parts()]
