"""SD2AILPolicy: LeRobot's face of SD2AIL. forward() is one SD2AIL update; the learner and the online run do it.

Layering: the model (`model.py`: networks, spaces, acting), the algorithm and the training layer (`learner.py`,
`online.py`) never import this module; lerobot-train enters through the policy's hooks (forward, update, save,
push), so this class connects them, and the data and Hub IO it calls see it only through
`protocols.TrainedPolicy`.
"""

from __future__ import annotations

import logging
from pathlib import Path

from huggingface_hub import ModelCard
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from torch import Tensor

from lerobot_sd2ail import internals
from lerobot_sd2ail.checkpoint_extras import write_checkpoint_extras
from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig
from lerobot_sd2ail.context import (
    TrainContext,
    apply_changed_optimizer_settings,
    find_train_context,
    resolve_task,
    warn_if_steps_changed,
)
from lerobot_sd2ail.datasets import ExpertArrays, load_expert_arrays
from lerobot_sd2ail.envs import check_rendering
from lerobot_sd2ail.hub import check_can_push, hub_errors, load_pseudo_seed, push_pseudo_export
from lerobot_sd2ail.learner import Learner
from lerobot_sd2ail.model import SD2AILModel
from lerobot_sd2ail.model_card import render_model_card
from lerobot_sd2ail.online import OnlineRun
from lerobot_sd2ail.process import apply_training_settings
from lerobot_sd2ail.run_state import STATE_DIR, check_state_files
from lerobot_sd2ail.synthetic import to_model_space

logger = logging.getLogger(__name__)

DEFAULT_ETA_HORIZON = 1_000_000  # updates, for an update outside lerobot-train (no --steps)


class SD2AILPolicy(SD2AILModel):
    """SD2AIL (Li et al., 2025): adversarial imitation with a diffusion discriminator, pseudo-experts and PEDR."""

    def __init__(self, config: SD2AILConfig, dataset_stats: dict | None = None,
                 dataset_meta: LeRobotDatasetMetadata | None = None, **kwargs):
        config.validate_features()
        context = find_train_context()
        if context is not None and context.resuming:  # before the experts and the env are loaded
            check_state_files(context.resume_dir / STATE_DIR)
        if context is not None and config.push_to_hub:  # not after the training
            check_can_push(f"--policy.repo_id={config.repo_id} pushes the model at the end of training", config.repo_id)
            if config.pseudo_export_repo_id:
                check_can_push(f"--policy.pseudo_export_repo_id={config.pseudo_export_repo_id} pushes the "
                               "pseudo-experts at the end of training", config.pseudo_export_repo_id,
                               private_dataset=bool(config.private))
        if context is not None and context.env_type == "mujoco" and getattr(context.train_cfg, "eval_freq", 0):
            check_rendering(context.train_cfg.env)  # its evaluations draw frames: fail now, not at the first one
        if dataset_meta is not None:  # the task and the env's action bounds, which the model is built with
            resolve_task(config, context, dataset_meta)
        super().__init__(config, dataset_stats)
        self.train_context: TrainContext | None = context
        self.dataset_meta: LeRobotDatasetMetadata | None = dataset_meta
        self.online_run: OnlineRun | None = None  # built at the first update inside lerobot-train
        self.learner: Learner | None = None
        self._experts = self._load_experts() if dataset_meta is not None else None  # validated before training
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

    # ---------------------------------------------------------------- lerobot-train's hooks: one update
    def forward(self, batch: dict[str, Tensor] | None = None) -> tuple[Tensor, dict]:
        """One SD2AIL update on batches from the run's buffers (lerobot-train's batch is not used)."""
        run = self.online_run or self._start_run()
        if run.signals is not None:
            run.signals.checkpoint_if_requested(self)
        with run.own_rng():
            loss, metrics = self.learner.loss()
        return loss, metrics

    def update(self) -> None:
        """lerobot-train's hook after its optimizer step: `Learner.after_step`; after the last update's, the signals
        go back to their handlers (a signal noted during that update lets the run finish)."""
        if self.learner is None:
            return
        self.learner.after_step()
        run, ctx = self.online_run, self.train_context
        if run.signals is not None and run.lerobot_steps(self.config.env_steps_per_update) >= ctx.steps:
            run.signals.release()

    # ---------------------------------------------------------------- training: start, save, push
    def _start_run(self) -> OnlineRun:
        """Build the online run at the first update (after lerobot-train restored RNG state on resume)."""
        cfg, ctx = self.config, self.train_context
        if self.dataset_meta is None:
            raise ValueError("sd2ail training needs the expert dataset's metadata (make_policy(..., ds_meta=...))")
        apply_training_settings(cfg.torch_threads, cfg.tune_allocator)
        if self._resuming:
            warn_if_steps_changed(cfg, ctx)
            apply_changed_optimizer_settings(cfg, self.optim_parts())
        self._compile(ctx.steps if ctx else 0)
        arrays, self._experts = self._experts if self._experts is not None else self._load_experts(), None
        if cfg.normalize_observations and not self._resuming:
            if cfg.pretrained_path is None:
                self.fit_obs_normalisation(arrays.observations)
            else:  # fine-tuning: the weights' input space stays
                logger.info("sd2ail: keeping the observation statistics of %s", cfg.pretrained_path)
        x = self.model_input(arrays.observations, arrays.actions)  # on the policy's device: so is every buffer
        seed = to_model_space(self, self._pseudo_seed) if self._pseudo_seed is not None else None
        self.online_run = OnlineRun.start(cfg, ctx, [x[start:end] for start, end in arrays.episode_bounds], seed)
        # eta's horizon: eta_anneal_steps, else --steps (which count the warm-up, so a run ends just short of eta_end)
        horizon = cfg.eta_anneal_steps or (ctx.steps if ctx else None) or DEFAULT_ETA_HORIZON
        self.learner = Learner(self, self.online_run, horizon)
        return self.online_run

    def _compile(self, steps: int) -> None:
        """torch.compile the diffusion passes where `compile_model` asks for it (None: runs of COMPILE_MIN_STEPS+)."""
        cfg = self.config
        if not cfg.compiles(steps) or self.discriminator is None or cfg.discriminator_type != "diffusion":
            return
        skip = ("train_confidence",) if cfg.gradient_penalty_weight > 0 else ()  # double backward stays eager
        compiled = self.discriminator.diffusion.compile_passes(skip)
        logger.info("sd2ail: diffusion passes %s", "compiled (torch.compile)" if compiled else "eager")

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
