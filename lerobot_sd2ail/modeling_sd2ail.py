"""SD2AILPolicy: LeRobot's face of SD2AIL. forward() is one SD2AIL update; the online run (online.py) owns the rest.

Layering: the algorithm (diffusion, discriminator, SAC, PEDR, replay) and the online run never import this module;
lerobot-train enters through the policy's hooks (forward, update, save, push), so this class assembles them, and
the data and Hub IO it calls see it only through `protocols.TrainedPolicy`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from huggingface_hub import ModelCard
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE
from safetensors.torch import load_file
from torch import Tensor

from lerobot_sd2ail import internals
from lerobot_sd2ail.configuration_sd2ail import COMPILE_MIN_STEPS, SD2AILConfig
from lerobot_sd2ail.context import TrainContext, find_train_context, resolve_task
from lerobot_sd2ail.datasets import ExpertArrays, load_expert_arrays
from lerobot_sd2ail.diffusion import native_bf16
from lerobot_sd2ail.discriminator import discriminator_loss, gradient_penalty, make_discriminator, surrogate_reward
from lerobot_sd2ail.errors import CheckpointError
from lerobot_sd2ail.hub import (
    check_can_push,
    hub_errors,
    load_pseudo_seed,
    push_pseudo_export,
    render_model_card,
    write_checkpoint_extras,
)
from lerobot_sd2ail.online import OnlineRun
from lerobot_sd2ail.preflight import check_env_fits
from lerobot_sd2ail.process import apply_training_settings
from lerobot_sd2ail.pseudo_experts import synthesize
from lerobot_sd2ail.run_state import STATE_DIR, check_state_files
from lerobot_sd2ail.sac import SAC
from lerobot_sd2ail.synthetic import to_model_space

logger = logging.getLogger(__name__)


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
class SD2AILPolicy(PreTrainedPolicy):
    """SD2AIL (Li et al., 2025): adversarial imitation with a diffusion discriminator, pseudo-experts and PEDR."""

    config_class = SD2AILConfig
    name = "sd2ail"

    def __init__(self, config: SD2AILConfig, dataset_stats: dict | None = None,
                 dataset_meta: LeRobotDatasetMetadata | None = None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.train_context: TrainContext | None = find_train_context()
        self.dataset_meta: LeRobotDatasetMetadata | None = dataset_meta
        self.online_run: OnlineRun | None = None  # built at the first update inside lerobot-train
        if self._resuming:  # before the experts and the env are loaded
            check_state_files(self.train_context.resume_dir / STATE_DIR)
        if self.train_context is not None and config.push_to_hub:  # not after the training
            check_can_push(f"--policy.repo_id={config.repo_id} pushes the model at the end of training")
        if dataset_meta is not None:
            resolve_task(config, self.train_context, dataset_meta)
        self._experts = self._load_experts() if dataset_meta is not None else None  # validated before training
        obs_dim, action_dim = config.obs_dim, config.action_dim
        low = torch.tensor(config.action_low or [-1.0] * action_dim, dtype=torch.float32)
        high = torch.tensor(config.action_high or [1.0] * action_dim, dtype=torch.float32)
        mean, std = torch.zeros(obs_dim), torch.ones(obs_dim)
        if config.normalize_observations and dataset_stats is not None and OBS_STATE in dataset_stats:
            mean = torch.as_tensor(np.asarray(dataset_stats[OBS_STATE]["mean"]), dtype=torch.float32).reshape(obs_dim)
            std = torch.as_tensor(np.asarray(dataset_stats[OBS_STATE]["std"]), dtype=torch.float32).reshape(obs_dim)
        self.register_buffer("obs_mean", mean)
        self.register_buffer("obs_std", std.clamp(min=config.obs_std_floor))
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
        self._pseudo_seed = None
        if dataset_meta is not None and config.pseudo_seed_dataset:
            if self._resuming:
                logger.info("sd2ail: resuming, so the pseudo-expert buffer comes from the checkpoint; "
                            "pseudo_seed_dataset=%s is not read", config.pseudo_seed_dataset)
            else:  # validated before training
                self._pseudo_seed = load_pseudo_seed(self)

    def _load_experts(self) -> ExpertArrays:
        """The validated expert frames of the selected episodes (--policy.expert_episodes, else --dataset.episodes)."""
        cfg, meta = self.config, self.dataset_meta
        return load_expert_arrays(meta.repo_id, meta.root, self.expert_episodes, cfg.env_task, cfg.env_task_kwargs)

    @property
    def expert_episodes(self) -> list[int] | None:
        """The expert episodes of the run: --policy.expert_episodes, else lerobot-train's --dataset.episodes."""
        if self.config.expert_episodes is not None:
            return self.config.expert_episodes
        return self.train_context.episodes if self.train_context is not None else None

    @property
    def _resuming(self) -> bool:
        return self.train_context is not None and self.train_context.resuming

    def _inference_dtype(self) -> torch.dtype | None:
        """bfloat16 for the no-grad diffusion passes when asked, or on 'auto' where the device has native bf16."""
        precision = self.config.disc_inference_precision
        if precision == "bfloat16" or (precision == "auto" and native_bf16(self.config.device or "cpu")):
            return torch.bfloat16
        return None

    # ---------------------------------------------------------------- inference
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

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], deterministic: bool = True, **kwargs) -> Tensor:
        """tanh(mean) action in the env's bounds (evaluation), or a ~ pi(.|s) if not `deterministic`."""
        obs = self.normalize_obs(batch[OBS_STATE])
        action = self.sac.actor.deterministic(obs) if deterministic else self.sac.actor.sample(obs)[0]
        return self.to_env_action(action)

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.select_action(batch)[:, None]

    def model_input(self, obs: Tensor | np.ndarray, env_action: Tensor | np.ndarray) -> Tensor:
        """x = (normalised obs, action in [-1, 1]) of raw observations and env-scale actions: the discriminator's and
        the expert buffers' space."""
        obs, env_action = (torch.as_tensor(v).to(self.obs_mean) for v in (obs, env_action))
        return torch.cat([self.normalize_obs(obs), self.from_env_action(env_action)], -1)

    @torch.no_grad()
    def confidence(self, obs: Tensor, env_action: Tensor) -> Tensor:
        """All-T discriminator confidence D(s, a) of raw observations and env-scale actions."""
        if self.discriminator is None:
            raise ValueError("this policy has no discriminator (reward_source='env' or behavior_cloning)")
        return self.discriminator.confidence(self.model_input(obs, env_action))

    def reset(self) -> None:
        """Stateless between env steps."""

    def get_optim_params(self) -> list[dict]:
        """One param group per part, each with its own lr and betas (lerobot-train builds a single Adam)."""
        cfg = self.config
        groups = [
            {"params": list(self.sac.critic.parameters()), "lr": cfg.critic_lr, "betas": cfg.sac_betas},
            {"params": list(self.sac.actor.parameters()), "lr": cfg.actor_lr, "betas": cfg.sac_betas},
            {"params": [self.sac.log_alpha], "lr": cfg.temperature_lr, "betas": cfg.sac_betas},
        ]
        if self.discriminator is not None:
            disc = {"params": list(self.discriminator.parameters()), "lr": cfg.disc_lr, "betas": cfg.disc_betas}
            groups.insert(0, disc)
        return groups

    @torch.no_grad()
    def explore(self, obs: np.ndarray) -> Tensor:
        """a ~ pi(.|s) in [-1, 1] for one raw env observation (the observation moves to the device once)."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.obs_mean.device)
        return self.sac.actor.sample(self.normalize_obs(obs_t)[None])[0][0]

    # ---------------------------------------------------------------- training: one update
    def forward(self, batch: dict[str, Tensor] | None = None) -> tuple[Tensor, dict]:
        """One SD2AIL update on batches from the run's buffers (lerobot-train's batch is not used)."""
        run = self.online_run or self._start_run()
        if run.signals is not None:
            run.signals.checkpoint_if_requested(self)
        with run.own_rng():
            loss, metrics = self._update(run)
        ctx = self.train_context
        if run.signals is not None and run.lerobot_steps(self.config.env_steps_per_update) >= ctx.steps:
            run.signals.release()  # the last update
        return loss, metrics

    def _update(self, run: OnlineRun) -> tuple[Tensor, dict]:
        """Collect, then the losses of Algorithm 1: discriminator (real + pseudo experts vs agent), reward, SAC."""
        cfg = self.config
        run.did_update = False
        if cfg.behavior_cloning:
            _, x_e, _ = run.experts.sample(cfg.agent_batch_size, eta=0.0)
            loss = self.sac.actor.bc_loss(x_e[:, : cfg.obs_dim], x_e[:, cfg.obs_dim :], cfg.bc_loss)  # on (s_E, a_E)
            run.updates += 1
            return loss, run.log(cfg, {"loss_bc": loss.detach()}, None, self.normalize_obs)
        run.collect(cfg.env_steps_per_update, cfg.warmup_steps, cfg.action_dim, self.explore)
        if run.collector.env_steps < cfg.warmup_steps or len(run.replay) < 2:
            zero = torch.zeros((), device=self.obs_mean.device, requires_grad=True)
            return zero, run.log(cfg, {}, None, self.normalize_obs)
        agent = run.replay.sample(cfg.agent_batch_size)
        obs, next_obs = self.normalize_obs(agent["obs"]), self.normalize_obs(agent["next_obs"])
        action = agent["action"]
        metrics: dict[str, Tensor] = {}  # host floats only on log steps (see OnlineRun.log)
        total = torch.zeros((), device=obs.device)
        x_agent = torch.cat([obs, action], dim=-1)
        if self.discriminator is not None and run.updates % cfg.disc_updates_every == 0:
            total = total + self._discriminator_loss(run, x_agent, metrics)
        if cfg.reward_source == "env":
            reward = agent["env_reward"]
        else:
            with torch.no_grad():
                d_agent = self.discriminator.confidence(x_agent)
                reward = cfg.reward_scale * surrogate_reward(d_agent, cfg.reward_eps, cfg.reward_form)  # R(D)
            metrics["reward_mean"] = reward.mean()
        loss_q = self.sac.critic_loss(obs, action, reward, next_obs, agent["terminated"])
        loss_pi, loss_alpha, log_pi = self.sac.actor_and_temperature_loss(obs)
        total = total + loss_q + loss_pi + loss_alpha
        lam_bc = self.bc_coefficient()
        if lam_bc > 0:  # annealed BC term (a deviation): + lambda * L_BC(s_E, a_E)
            _, x_bc, _ = run.experts.sample(cfg.agent_batch_size, eta=0.0)
            loss_bc = self.sac.actor.bc_loss(x_bc[:, : cfg.obs_dim], x_bc[:, cfg.obs_dim :], cfg.bc_loss)
            total = total + lam_bc * loss_bc
            metrics.update(loss_bc=loss_bc.detach(), bc_weight=lam_bc)
        run.updates += 1
        run.did_update = True
        metrics.update(
            loss_critic=loss_q.detach(),
            loss_actor=loss_pi.detach(),
            loss_temperature=loss_alpha.detach(),
            alpha=self.sac.alpha,
            entropy=-log_pi.mean(),
        )
        rewards = None if cfg.reward_source == "env" else (reward, agent["env_reward"])
        return total, run.log(cfg, metrics, rewards, self.normalize_obs)

    def _discriminator_loss(self, run: OnlineRun, x_agent: Tensor, metrics: dict[str, Tensor]) -> Tensor:
        """Weighted BCE on real and pseudo experts (PEDR weights), BCE on agent samples; refresh priorities."""
        cfg = self.config
        eta = self.eta()
        idx_e, x_e, w_e = run.experts.sample(cfg.expert_batch_size, eta)
        parts, use_pseudo = [x_e, x_agent], run.pseudo is not None and len(run.pseudo) > 0
        if use_pseudo:
            idx_p, x_p, w_p = run.pseudo.sample(cfg.pseudo_batch_size, eta)
            parts.append(x_p)
        d = self.discriminator.train_confidence(torch.cat(parts))
        n_e, n_a = x_e.shape[0], x_agent.shape[0]
        d_e, d_a = d[:n_e], d[n_e : n_e + n_a]
        d_p = d[n_e + n_a :] if use_pseudo else None
        loss, terms = discriminator_loss(d_e, w_e, d_a, d_p, w_p if use_pseudo else None, cfg.reward_eps)
        if cfg.gradient_penalty_weight > 0:
            gp = gradient_penalty(self.discriminator, x_e, x_agent)
            loss = loss + cfg.gradient_penalty_weight * gp
            metrics["loss_gp"] = gp.detach()
        run.experts.update_priorities(idx_e, d_e)
        if use_pseudo:
            run.pseudo.update_priorities(idx_p, d_p)
            metrics["d_pseudo"] = d_p.detach().mean()
        run.last_expert_batch = x_e.detach()
        metrics.update({k: v.detach() for k, v in terms.items()}, d_real=d_e.detach().mean())
        metrics["d_agent"] = d_a.detach().mean()
        metrics.update(loss_discriminator=loss.detach(), eta=eta)
        return loss

    def update(self) -> None:
        """After lerobot-train's optimizer step: Polyak targets, then pseudo-experts from the updated model."""
        run = self.online_run
        if run is None or not run.did_update:
            return
        self.sac.update_target()
        if self.config.uses_pseudo_experts and run.last_expert_batch is not None:
            with run.own_rng():
                syn = synthesize(self.discriminator, self.config.num_generated_per_update, run.last_expert_batch,
                                 run.tau_conf, self.config.synthesis_start)
            run.admit(syn, run.collector.env_steps // self.config.env_steps_per_update)
            run.last_expert_batch = None

    def eta(self) -> float:
        """PEDR importance exponent, linear in the updates from eta_start to eta_end at eta_anneal_steps updates
        (default: --steps, which count the warm-up too, so a run ends just short of eta_end)."""
        cfg, ctx, run = self.config, self.train_context, self.online_run
        horizon = cfg.eta_anneal_steps or (ctx.steps if ctx else None) or 1_000_000
        frac = min(1.0, run.updates / max(horizon, 1)) if run else 0.0
        return cfg.eta_start + (cfg.eta_end - cfg.eta_start) * frac

    def bc_coefficient(self) -> float:
        """lambda of the BC term: bc_weight at the first update, linearly down to 0 after bc_anneal_steps updates."""
        cfg, run = self.config, self.online_run
        updates = run.updates if run is not None else 0
        return cfg.bc_weight * max(0.0, 1.0 - updates / cfg.bc_anneal_steps)

    # ---------------------------------------------------------------- training: start, save, push
    def _start_run(self) -> OnlineRun:
        """Build the online run at the first update (after lerobot-train restored RNG state on resume)."""
        cfg, ctx = self.config, self.train_context
        if self.dataset_meta is None:
            raise ValueError("sd2ail training needs the expert dataset's metadata (make_policy(..., ds_meta=...))")
        apply_training_settings(cfg.torch_threads, cfg.tune_allocator)
        self._compile(ctx.steps if ctx else 0)
        arrays, self._experts = self._experts if self._experts is not None else self._load_experts(), None
        if cfg.normalize_observations and not self._resuming:
            if cfg.pretrained_path is None:
                self._fit_obs_normalisation(arrays.observations)
            else:  # fine-tuning: the weights' input space stays
                logger.info("sd2ail: keeping the observation statistics of %s", cfg.pretrained_path)
        x = self.model_input(arrays.observations, arrays.actions)  # on the policy's device: so is every buffer
        seed = to_model_space(self, self._pseudo_seed) if self._pseudo_seed is not None else None
        self.online_run = OnlineRun.start(cfg, ctx, [x[start:end] for start, end in arrays.episode_bounds], seed)
        return self.online_run

    def _compile(self, steps: int) -> None:
        """torch.compile the diffusion passes where `compile_model` asks for it (None: runs of COMPILE_MIN_STEPS+)."""
        cfg = self.config
        wanted = cfg.compile_model if cfg.compile_model is not None else steps >= COMPILE_MIN_STEPS
        if not wanted or self.discriminator is None or cfg.discriminator_type != "diffusion":
            return
        skip = ("train_confidence",) if cfg.gradient_penalty_weight > 0 else ()  # double backward stays eager
        compiled = self.discriminator.diffusion.compile_passes(skip)
        logger.info("sd2ail: diffusion passes %s", "compiled (torch.compile)" if compiled else "eager")

    @torch.no_grad()
    def _fit_obs_normalisation(self, observations: np.ndarray) -> None:
        """Observation mean/std of the selected expert frames only (as the reference), not of the whole dataset: a
        1-trajectory run sees nothing of the other episodes. Fixed for the run and saved with the weights."""
        obs = torch.from_numpy(observations).double()
        self.obs_mean.copy_(obs.mean(dim=0))
        self.obs_std.copy_(obs.std(dim=0, correction=0).clamp(min=self.config.obs_std_floor))

    def _save_pretrained(self, save_directory: Path) -> None:
        """Weights and config; inside a lerobot-train checkpoint also the buffers and env state (not uploaded)."""
        super()._save_pretrained(save_directory)
        if self.online_run is not None and internals.is_training_checkpoint(save_directory):
            self.online_run.save(Path(save_directory).parent)
        write_checkpoint_extras(self, Path(save_directory))

    def generate_model_card(
        self, dataset_repo_id: str, model_type: str, license: str | None, tags: list[str] | None
    ) -> ModelCard:
        """lerobot's push_model_to_hub hook: the card of hub_cards/model_card.md, with no call to huggingface.co."""
        return render_model_card(self, dataset_repo_id, license, tags)

    def push_model_to_hub(self, cfg: TrainPipelineConfig, peft_model=None) -> None:
        """lerobot's push (weights, config, card), then the pseudo-expert export; failures become one-line errors."""
        with hub_errors(f"push model {self.config.repo_id}", local=cfg.output_dir):
            super().push_model_to_hub(cfg, peft_model)
        push_pseudo_export(self, cfg.output_dir)
