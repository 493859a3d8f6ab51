"""The lerobot-train run a policy is built in: its options, and the task they and the expert dataset name."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lerobot_sd2ail import internals
from lerobot_sd2ail.datasets import dataset_task, read_json, read_sd2ail_metadata
from lerobot_sd2ail.envs import task_spaces
from lerobot_sd2ail.errors import CheckpointError, ConfigError

if TYPE_CHECKING:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig

logger = logging.getLogger(__name__)
FROM = "the command line, or the config.json of a --policy.path checkpoint"  # where a policy config's task came from


@dataclass
class TrainContext:
    """What the policy needs from the lerobot-train run it lives in."""

    steps: int
    seed: int | None
    episodes: list[int] | None
    env_type: str | None
    env_task: str | None
    env_task_kwargs: dict
    resume_dir: Path | None
    batch_size: int
    num_workers: int
    train_cfg: Any  # lerobot TrainPipelineConfig (used for the signal-time checkpoint)
    episode_length: int | None = None  # --env.episode_length: with --env.type=mujoco, the training episodes' too

    @property
    def resuming(self) -> bool:
        """In `lerobot-train --resume=true`: stats, buffers, pseudo-experts and env state come from the checkpoint."""
        return self.resume_dir is not None

    def time_limit(self, task: str) -> int | None:
        """--env.episode_length where the run trains on the task lerobot-train evaluates (None: the task's own)."""
        return self.episode_length if self.env_type == "mujoco" and self.env_task == task else None


def find_train_context() -> TrainContext | None:
    """The options of the lerobot-train call that is building this policy, if any.

    lerobot-train passes the policy only its own config and the dataset's metadata (all episodes); the user's
    `--dataset.episodes`, `--env.task`, `--steps`, `--seed` and `--resume` are in its TrainPipelineConfig.
    """
    cfg = internals.train_pipeline_config()
    if cfg is None:
        return None
    env = cfg.env
    return TrainContext(
        steps=cfg.steps,
        seed=cfg.seed,
        episodes=list(cfg.dataset.episodes) if cfg.dataset.episodes is not None else None,
        env_type=env.type if env is not None else None,
        env_task=env.task if env is not None else None,
        env_task_kwargs=dict(getattr(env, "task_kwargs", {}) or {}),
        resume_dir=Path(cfg.checkpoint_path) if cfg.resume and cfg.checkpoint_path else None,
        batch_size=cfg.batch_size,
        num_workers=cfg.num_workers,
        train_cfg=cfg,
        episode_length=getattr(env, "episode_length", None),
    )


def resolve_task(config: SD2AILConfig, context: TrainContext | None, meta: LeRobotDatasetMetadata | None) -> None:
    """Fill config.env_task / env_task_kwargs / action bounds and check that the dataset fits the env.

    Order: --policy.env_task, then --env.task (with --env.type=mujoco), then the task recorded in the dataset.
    """
    env_task = context.env_task if context is not None and context.env_type == "mujoco" else None
    env_kwargs = context.env_task_kwargs if env_task else {}
    recorded = read_sd2ail_metadata(meta.root)
    data_task, data_kwargs = dataset_task(Path(meta.root), recorded), dict((recorded or {}).get("task_kwargs") or {})
    if config.env_task and env_task and config.env_task != env_task:
        raise ConfigError(f"--policy.env_task={config.env_task} ({FROM}) contradicts --env.task={env_task}")
    task = config.env_task or env_task or data_task
    if task is None:
        raise ConfigError(
            f"sd2ail cannot tell which env dataset '{meta.repo_id}' comes from: pass --env.type=mujoco "
            "--env.task=<Gymnasium id> (or --policy.env_task=<id>), or record it with `lerobot-sd2ail record`"
        )
    if config.env_task_kwargs and task == env_task and dict(config.env_task_kwargs) != env_kwargs:
        raise ConfigError(f"--policy.env_task_kwargs={dict(config.env_task_kwargs)} ({FROM}) contradicts "
                          f"--env.task_kwargs={env_kwargs}, the env lerobot-train evaluates on: give both the same "
                          "kwargs, or only --env.task_kwargs")
    kwargs = dict(config.env_task_kwargs or (env_kwargs if task == env_task else data_kwargs))
    spaces = task_spaces(task, kwargs)
    obs_dim, act_dim = spaces.obs_dim, spaces.act_dim
    low, high = spaces.action.low.tolist(), spaces.action.high.tolist()
    for name, have, want in (("observation.state", config.obs_dim, obs_dim), ("action", config.action_dim, act_dim)):
        if have != want:
            raise ConfigError(f"dataset '{meta.repo_id}' has {name} dim {have} but {task} expects dim {want}")
    config.env_task, config.env_task_kwargs = task, kwargs
    config.action_low, config.action_high = low, high
    if context is None or config.behavior_cloning:
        return
    if context.steps * config.env_steps_per_update <= config.warmup_steps:
        raise ConfigError(
            f"--steps={context.steps} gives {context.steps * config.env_steps_per_update} env steps, not more than "
            f"the {config.warmup_steps} random warm-up steps: at most one update would happen (lower "
            "--policy.warmup_steps)"
        )
    if context.batch_size > 1 or context.num_workers > 0:
        logger.warning(
            "sd2ail samples expert and agent batches from in-memory buffers; lerobot-train's dataloader batch is "
            "unused and costs ~0.75 ms per frame: pass --batch_size=1 --num_workers=0 (the presets do)"
        )


def warn_if_steps_changed(config: SD2AILConfig, context: TrainContext) -> None:
    """On resume with other --steps than the checkpoint's: warn where a default follows --steps (eta's horizon
    without eta_anneal_steps, compile_model's threshold), since the run then repeats neither --steps from the start."""
    path = context.resume_dir / internals.PRETRAINED_MODEL_DIR / "train_config.json"
    before = read_json(path, CheckpointError).get("steps") if path.is_file() else None
    if before is None or before == context.steps:
        return
    follow = []  # (what follows --steps, the field that fixes it)
    if config.eta_anneal_steps is None:
        follow.append(("eta's anneal horizon", "--policy.eta_anneal_steps"))
    if config.compiles(before) != config.compiles(context.steps):
        follow.append(("whether the diffusion passes compile", "--policy.compile_model"))
    if follow:
        logger.warning("sd2ail: resuming with --steps=%d, not the checkpoint's %d: %s %s --steps from here, so the "
                       "run repeats neither --steps from the start; set %s to extend a run exactly", context.steps,
                       before, " and ".join(what for what, _ in follow), "follows" if len(follow) == 1 else "follow",
                       " and ".join(flag for _, flag in follow))


def apply_changed_optimizer_settings(config: SD2AILConfig, parts: list[tuple[Any, str, str]]) -> None:
    """On resume: lerobot-train's optimizer comes back with the checkpoint's learning rates and betas, whatever the
    command line says. Each part whose lr or betas the command line changed gets the config's, with a warning naming
    the option (`parts`: the model's `optim_parts`, in param-group order)."""
    loop = internals.train_loop_locals()
    optimizer = loop.get("optimizer") if loop else None
    if optimizer is None or len(optimizer.param_groups) != len(parts):
        return
    warned: set[str] = set()  # sac_betas is the betas of three parts: one warning
    for group, (_, lr, betas) in zip(optimizer.param_groups, parts, strict=True):
        for key, field in (("lr", lr), ("betas", betas)):
            now = getattr(config, field)
            now = tuple(float(b) for b in now) if key == "betas" else float(now)
            before = tuple(group[key]) if key == "betas" else group[key]
            if before != now:
                if field not in warned:
                    logger.warning("sd2ail: resuming with --policy.%s=%s, not the checkpoint's %s: the run goes on "
                                   "with %s", field, now, before, now)
                    warned.add(field)
                group[key] = now
