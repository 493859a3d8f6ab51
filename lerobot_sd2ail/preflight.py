"""Checks of lerobot-train's and lerobot-eval's inputs made from the policy's side, before lerobot fails on them."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from torch import Tensor

from lerobot_sd2ail import internals
from lerobot_sd2ail.errors import CheckpointError, ConfigError

if TYPE_CHECKING:
    from lerobot.configs.policies import PreTrainedConfig


def find_env_dims() -> tuple[str | None, int, int] | None:
    """(task, observation.state dim, action dim) of the env of the lerobot-train / lerobot-eval call up the stack."""
    from lerobot.envs.utils import env_to_policy_features
    from lerobot.utils.constants import ACTION, OBS_STATE

    env = internals.caller_env_config()
    if env is None:
        return None
    features = env_to_policy_features(env)
    if OBS_STATE not in features or ACTION not in features:
        return None
    dims = (int(np.prod(features[OBS_STATE].shape)), int(np.prod(features[ACTION].shape)))
    return getattr(env, "task", None), *dims


def check_dataset_selection(train_cfg: Any) -> None:
    """lerobot-train's `--dataset.root` and `--dataset.episodes`, checked before lerobot loads the dataset.

    Catches a dataset that is not on disk while the Hub is offline (HF_HUB_OFFLINE) and, for a dataset on disk, an
    empty or out-of-range episode selection. A dataset that lerobot still has to download is checked after the download
    (by lerobot, then by the plugin's validator).
    """
    from huggingface_hub import constants
    from lerobot.datasets.utils import INFO_PATH, load_info
    from lerobot.utils.constants import HF_LEROBOT_HOME

    if train_cfg is None or getattr(train_cfg, "dataset", None) is None:
        return
    dataset = train_cfg.dataset
    if not isinstance(dataset.repo_id, str):
        return
    root = Path(dataset.root) if dataset.root else HF_LEROBOT_HOME / dataset.repo_id
    where = f"--dataset.root={dataset.root}" if dataset.root else f"{root} (the default root of {dataset.repo_id})"
    if not (root / INFO_PATH).is_file():
        if constants.HF_HUB_OFFLINE:
            raise ConfigError(f"no LeRobotDataset at {where}: {root / INFO_PATH} does not exist, and HF_HUB_OFFLINE "
                              f"is set, so lerobot cannot download {dataset.repo_id}")
        return
    if dataset.episodes is None:
        return
    total = load_info(root)["total_episodes"]
    if not dataset.episodes:
        raise ConfigError(f"--dataset.episodes=[] selects no episode of {root} ({total} episodes, 0-{total - 1})")
    missing = [e for e in dataset.episodes if not 0 <= e < total]
    if missing:
        raise ConfigError(f"--dataset.episodes: episode {missing[0]} does not exist: {root} has {total} episodes "
                          f"(0-{total - 1})")


def check_env_fits(config: PreTrainedConfig, state: dict[str, Tensor], model_file: str) -> None:
    """The env the checkpoint is loaded for (lerobot-eval's --env, else the config's features) has its dims and is
    its task (another task of the same dims, e.g. Walker2d-v5 and HalfCheetah-v5, would run and mean nothing; other
    task kwargs are allowed: evaluating on the standard env is common)."""
    if "obs_mean" not in state or "action_low" not in state:
        return
    trained = (state["obs_mean"].shape[0], state["action_low"].shape[0])
    env = find_env_dims() or (None, config.obs_dim, config.action_dim)
    if env[1:] != trained:
        task = f"the env {env[0]}" if env[0] else "the env"
        raise CheckpointError(
            f"{task} does not match the sd2ail checkpoint {Path(model_file).parent}: the checkpoint was trained on "
            f"{config.env_task} (observation.state dim {trained[0]}, action dim {trained[1]}), {task} has "
            f"observation.state dim {env[1]}, action dim {env[2]}; evaluate it on --env.task={config.env_task}"
        )
    mujoco = getattr(internals.caller_env_config(), "type", None) == "mujoco"  # other env types name tasks their way
    if mujoco and env[0] is not None and config.env_task is not None and env[0] != config.env_task:
        raise CheckpointError(f"the env {env[0]} is not the task of the sd2ail checkpoint {Path(model_file).parent}, "
                              f"which was trained on {config.env_task}; evaluate it on --env.task={config.env_task}")
