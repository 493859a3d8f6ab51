"""The env side of an online run: one Gymnasium env of the task, stepped with actions in [-1, 1]."""

from __future__ import annotations

import weakref

import mujoco
import numpy as np
import torch

from lerobot_sd2ail import internals
from lerobot_sd2ail.envs import make_task_env
from lerobot_sd2ail.replay import AgentReplay

# Frames of bodies, geoms and sites that mj_step leaves computed from the qpos of its last substep, not the new one.
# A Gymnasium step may read them before it simulates (Ant-v5: the torso's xpos; Humanoid-v5: xipos), so a resumed
# env restores them as saved: mj_forward would recompute them from the current qpos and change the first reward.
KINEMATICS = ("xpos", "xquat", "xmat", "xipos", "ximat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat",
              "subtree_com")


class Collector:
    """Steps one Gymnasium env of the task; keeps raw observations and episode statistics."""

    def __init__(
        self, task: str, task_kwargs: dict, seed: int | None, ignore_terminations: bool,
        fallen_tail_steps: int | None = None, time_limit: int | None = None,
    ):
        """`fallen_tail_steps` (with `ignore_terminations`): end an episode that many steps after its first
        termination, as a truncation (bootstrapped), instead of running it to the time limit. `time_limit`: the
        episodes' length in env steps (None: the task's own TimeLimit)."""
        self.env = make_task_env(task, task_kwargs, **({} if time_limit is None else {"max_episode_steps": time_limit}))
        self._close = weakref.finalize(self, self.env.close)  # lerobot-train has no end-of-training hook
        self.ignore_terminations = ignore_terminations
        self.fallen_tail_steps = fallen_tail_steps
        self.fallen_at: int | None = None  # episode step of the current episode's first termination
        self.low = self.env.action_space.low.astype(np.float64)
        self.high = self.env.action_space.high.astype(np.float64)
        self.obs, _ = self.env.reset(seed=seed)
        self.env_steps = 0
        self.episodes = 0
        self.episode_return = 0.0  # env reward up to the first termination: the env's own episode return
        self.episode_length = 0
        self.last_return = float("nan")
        self.last_length = 0  # env steps of the last episode up to its first termination

    def close(self) -> None:
        """Close the env (also done when the collector is garbage-collected or the process exits)."""
        self._close()

    def step(self, action: np.ndarray, replay: AgentReplay) -> None:
        """Apply `action` in [-1, 1] (scaled to the env's bounds) and store the transition."""
        env_action = self.low + (action.astype(np.float64) + 1.0) * 0.5 * (self.high - self.low)
        next_obs, reward, terminated, truncated, _ = self.env.step(env_action)
        bootstrap_stop = bool(terminated) and not self.ignore_terminations
        replay.add(self.obs, action, float(reward), next_obs, bootstrap_stop)
        self.env_steps += 1
        if self.fallen_at is None:
            self.episode_return += float(reward)
        self.episode_length += 1
        if terminated and self.fallen_at is None:
            self.fallen_at = self.episode_length
        tail = self.fallen_tail_steps
        cut = tail is not None and self.fallen_at is not None and self.episode_length - self.fallen_at >= tail
        if bootstrap_stop or truncated or cut:
            self.episodes += 1
            self.last_return, self.last_length = self.episode_return, self.fallen_at or self.episode_length
            self.episode_return, self.episode_length, self.fallen_at = 0.0, 0, None
            next_obs, _ = self.env.reset()
        self.obs = next_obs

    def state_dict(self) -> tuple[dict[str, torch.Tensor], dict]:
        """Full MuJoCo integration state, env RNG and episode counters: the env continues bit-exactly."""
        base = self.env.unwrapped
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(base.model, spec))
        mujoco.mj_getState(base.model, base.data, physics, spec)
        time_limit = self.env.spec.max_episode_steps is not None
        scalars = {
            "env.rng": base.np_random.bit_generator.state,
            "env.elapsed": internals.elapsed_steps(self.env) if time_limit else 0,
            "env.steps": self.env_steps,
            "env.episodes": self.episodes,
            "env.episode_return": self.episode_return,
            "env.episode_length": self.episode_length,
            "env.last_return": self.last_return,
            "env.last_length": self.last_length,
            "env.fallen_at": self.fallen_at,
        }
        tensors = {"env.physics": torch.from_numpy(physics), "env.obs": torch.from_numpy(np.asarray(self.obs))}
        tensors |= {f"env.{name}": torch.from_numpy(getattr(base.data, name).copy()) for name in KINEMATICS}
        return tensors, scalars

    def load_state_dict(self, tensors: dict[str, torch.Tensor], scalars: dict) -> None:
        base = self.env.unwrapped
        mujoco.mj_setState(base.model, base.data, tensors["env.physics"].numpy(), mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(base.model, base.data)
        for name in KINEMATICS:  # as the last step left them (mj_step's, one substep behind qpos): see KINEMATICS
            if (saved := tensors.get(f"env.{name}")) is not None:
                getattr(base.data, name)[...] = saved.numpy()
        base.np_random.bit_generator.state = scalars["env.rng"]
        if self.env.spec.max_episode_steps is not None:
            internals.set_elapsed_steps(self.env, int(scalars["env.elapsed"]))
        self.obs = tensors["env.obs"].numpy().copy()
        self.env_steps = int(scalars["env.steps"])
        self.episodes = int(scalars["env.episodes"])
        self.episode_return = float(scalars["env.episode_return"])
        self.episode_length = int(scalars["env.episode_length"])
        self.last_return = float(scalars["env.last_return"])
        self.last_length = int(scalars["env.last_length"])
        self.fallen_at = scalars.get("env.fallen_at")
