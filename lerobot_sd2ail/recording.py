"""Rolling a policy out into expert demonstrations: a LeRobot checkpoint or a `module:function`, action checks."""

from __future__ import annotations

import importlib
import inspect
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_STATE, POLICY_PREPROCESSOR_DEFAULT_NAME
from lerobot.utils.random_utils import set_seed
from tqdm import tqdm

from lerobot_sd2ail import internals
from lerobot_sd2ail.datasets import (
    ActionBoundsError,
    DataFormat,
    DatasetValidationError,
    Trajectories,
    data_format,
    out_of_bounds,
)
from lerobot_sd2ail.envs import TaskKwargs, make_task_env
from lerobot_sd2ail.errors import CheckpointError
from lerobot_sd2ail.hub import read_policy_config
from lerobot_sd2ail.processor_sd2ail import make_sd2ail_pre_post_processors

Policy = Callable[[np.ndarray], Any]  # observation -> action; an optional `reset()` runs before each episode


def _deterministic_kwargs(fn: Callable, deterministic: bool, name: str) -> dict[str, bool]:
    """`{"deterministic": flag}` if `fn` takes that keyword; asking a policy that does not for it is an error."""
    if "deterministic" in inspect.signature(fn).parameters:
        return {"deterministic": deterministic}
    if deterministic:
        raise DatasetValidationError(f"--deterministic: {name} takes no 'deterministic' argument")
    return {}


class LeRobotPolicy:
    """A LeRobot checkpoint as an observation -> action function: preprocessor, select_action, postprocessor."""

    def __init__(self, path: Path, task: str, task_kwargs: TaskKwargs | None, deterministic: bool):
        self.config = read_policy_config(path, path)
        trained_on = getattr(self.config, "env_task", None)  # an sd2ail checkpoint names its task and kwargs
        if trained_on is not None and trained_on != task:
            raise DatasetValidationError(f"policy {path} was trained on {trained_on}, not {task}: record with --task "
                                         f"{trained_on}")
        trained_kwargs = dict(getattr(self.config, "env_task_kwargs", None) or {})
        if trained_on is not None and trained_kwargs != dict(task_kwargs or {}):
            raise DatasetValidationError(f"policy {path} was trained on {task} with task kwargs {trained_kwargs}, not "
                                         f"{dict(task_kwargs or {})}: record with --task-kwargs "
                                         f"'{json.dumps(trained_kwargs)}'")
        spaces = data_format(task, task_kwargs)
        obs_dim, act_dim = spaces.obs_dim, spaces.act_dim
        for features, key, dim in ((self.config.input_features, OBS_STATE, obs_dim),
                                   (self.config.output_features, ACTION, act_dim)):
            shape = features[key].shape if key in features else None
            if shape != (dim,):
                raise DatasetValidationError(f"policy {path} has {key} of shape {shape} but {task} needs ({dim},)")
        self.policy = get_policy_class(self.config.type).from_pretrained(path, config=self.config)
        self.policy.eval()
        self.preprocessor, self.postprocessor = _processors(self.config, path)
        self.kwargs = _deterministic_kwargs(self.policy.select_action, deterministic, f"policy {path}")

    def reset(self) -> None:
        self.policy.reset()

    @torch.inference_mode()
    def __call__(self, observation: np.ndarray) -> np.ndarray:
        state = torch.from_numpy(np.asarray(observation, dtype=np.float32)).unsqueeze(0)
        action = self.postprocessor(self.policy.select_action(self.preprocessor({OBS_STATE: state}), **self.kwargs))
        return action.squeeze(0).cpu().numpy()


def _processors(config: Any, path: Path) -> tuple[Any, Any]:
    """The checkpoint's saved pre- and postprocessor (on this machine's device, as in lerobot-eval). A folder
    without them (a `save_pretrained` of the model alone) is refused, except for sd2ail, whose processors hold no
    state (its normalisation lives in the weights) and are built from the config."""
    if (path / f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json").is_file():
        device = {"device_processor": {"device": str(config.device)}}
        return make_pre_post_processors(config, pretrained_path=str(path), preprocessor_overrides=device)
    if config.type != "sd2ail":
        raise CheckpointError(f"policy {path} has no {POLICY_PREPROCESSOR_DEFAULT_NAME}.json: record from the "
                              "pretrained_model folder of a lerobot-train checkpoint, which holds the processors")
    return make_sd2ail_pre_post_processors(config)


def load_policy(spec: str, task: str, task_kwargs: TaskKwargs | None = None, deterministic: bool = False) -> Policy:
    """A LeRobot checkpoint folder, or `module:function` (imported with the current directory on sys.path)."""
    path = Path(spec)
    if path.is_dir():
        return LeRobotPolicy(internals.policy_dir(path), task, task_kwargs, deterministic)
    module_name, _, function_name = spec.partition(":")
    if not module_name or not function_name:
        raise DatasetValidationError(f"--policy.path {spec} is neither a checkpoint folder nor module:function")
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name != module_name and not module_name.startswith(f"{e.name}."):
            raise  # the module exists but one of its own imports is missing
        raise DatasetValidationError(f"--policy.path {spec}: no module named '{module_name}'") from e
    function = getattr(module, function_name, None)
    if not callable(function):
        raise DatasetValidationError(f"--policy.path {spec}: module '{module_name}' has no function '{function_name}'")
    kwargs = _deterministic_kwargs(function, deterministic, spec)
    return lambda observation: function(observation, **kwargs)


def _checked_action(raw: Any, spaces: DataFormat, task: str, episode: int, step: int, clip: bool) -> np.ndarray:
    """The policy's action as float32 of the task's shape, finite and inside its bounds (clipped there if `clip`)."""
    action = np.asarray(raw.detach().cpu() if isinstance(raw, torch.Tensor) else raw)  # a tensor may need grad
    where = f"at episode {episode} step {step}"
    if action.dtype.kind not in "fiu" or action.size != spaces.act_dim:
        raise DatasetValidationError(
            f"policy returned an action of shape {action.shape} and dtype {action.dtype} {where} "
            f"but {task} actions have shape ({spaces.act_dim},)"
        )
    action = action.reshape(spaces.act_dim).astype(np.float32)
    if not np.isfinite(action).all():
        raise DatasetValidationError(f"policy returned a non-finite action {action.tolist()} {where}")
    if clip:
        return np.clip(action, spaces.low, spaces.high).astype(np.float32)
    excess = out_of_bounds(action[None].astype(np.float64), spaces.low, spaces.high)[0]
    if excess.any():
        dim = int(np.argmax(excess))
        raise ActionBoundsError(
            f"policy returned an action outside the {task} action bounds {where}: {ACTION}[{dim}] = "
            f"{float(action[dim]):.6g}, bounds [{spaces.low[dim]:.6g}, {spaces.high[dim]:.6g}] (--clip-actions clips "
            "actions to the bounds)"
        )
    return action


def rollout(
    policy: Policy,
    task: str,
    episodes: int,
    seed: int,
    task_kwargs: TaskKwargs | None = None,
    max_steps: int | None = None,
    clip_actions: bool = False,
) -> Trajectories:
    """Run `policy` for `episodes` episodes of `task`: episode i resets with seed + i; global RNGs get `seed`.

    An action outside the task's bounds is an error, or with `clip_actions` clipped to them (as MuJoCo applies it)
    before it is stepped and stored."""
    spaces = data_format(task, task_kwargs)
    act_dim = spaces.act_dim
    set_seed(seed)
    env = make_task_env(task, task_kwargs, **({"max_episode_steps": max_steps} if max_steps else {}))
    frames: dict[str, list] = {"obs": [], "act": [], "rew": [], "term": [], "trunc": []}
    lengths = []
    try:
        with tqdm(total=episodes, desc=f"record {task}", unit="episode") as bar:
            for episode in range(episodes):
                if callable(getattr(policy, "reset", None)):
                    policy.reset()
                obs, _ = env.reset(seed=seed + episode)
                step, done, episode_return = 0, False, 0.0
                while not done:
                    action = _checked_action(policy(obs), spaces, task, episode, step, clip_actions)
                    next_obs, reward, terminated, truncated, _ = env.step(action)
                    for key, value in zip(frames, (obs, action, reward, terminated, truncated), strict=True):
                        frames[key].append(value)
                    obs, step, done = next_obs, step + 1, terminated or truncated
                    episode_return += reward
                lengths.append(step)
                bar.set_postfix(steps=step, ret=f"{episode_return:.1f}", refresh=False)
                bar.update()
    finally:
        env.close()
    return Trajectories(
        np.asarray(frames["obs"], dtype=np.float32), np.asarray(frames["act"], dtype=np.float32).reshape(-1, act_dim),
        np.asarray(frames["rew"], dtype=np.float32), np.asarray(frames["term"], dtype=bool),
        np.asarray(frames["trunc"], dtype=bool), np.asarray(lengths, dtype=np.int64),
    )
