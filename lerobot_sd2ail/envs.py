"""The `mujoco` LeRobot env type: any Gymnasium MuJoCo task with dict observations LeRobot understands."""

from __future__ import annotations

import functools
import gc
import logging
import os
import platform
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_sd2ail.errors import ConfigError, InputError

GYM_NAMESPACE = "lerobot_sd2ail"
PAPER_TASKS = ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Ant-v5")
TaskKwargs = dict[str, bool | int | float | str]

logger = logging.getLogger(__name__)


class UnknownTaskError(InputError):
    """Raised when a task id is not a registered Gymnasium environment."""


class TaskKwargsError(InputError):
    """Task kwargs that the task refuses when it is made, reset or stepped once (or, without kwargs, a task that cannot
    be made here); `reason`: the task's own message, on one line."""

    def __init__(self, task: str, task_kwargs: Mapping[str, Any], error: BaseException):
        self.reason = " ".join(str(error).split()) or type(error).__name__
        what = f"does not accept task kwargs {dict(task_kwargs)}" if task_kwargs else "cannot be made"
        super().__init__(f"{task} {what}: {self.reason}")


ENV_ERRORS = (TypeError, ValueError, OSError, ArithmeticError, gym.error.Error)  # what a bad kwarg makes a task raise
RENDER_OPTIONS = ("render_mode", "width", "height")


def task_spec(task: str) -> gym.envs.registration.EnvSpec:
    """The Gymnasium spec of `task`, or a clear error listing the paper's tasks."""
    try:
        return gym.spec(task)
    except gym.error.Error as e:
        raise UnknownTaskError(
            f"unknown task '{task}': not a registered Gymnasium environment (try one of {', '.join(PAPER_TASKS)})"
        ) from e


def default_mujoco_gl(environ: Mapping[str, str], system: str) -> str | None:
    """The OpenGL backend to select for MuJoCo's renderer, or None to leave the choice to MuJoCo and Gymnasium.

    "egl" (headless, GPU or Mesa) on Linux without a display (neither DISPLAY nor WAYLAND_DISPLAY); None where
    MUJOCO_GL is already set (any value wins: MUJOCO_GL=osmesa, glfw, ... is the switch), on a Linux desktop, and on
    macOS and Windows, whose native backends (cgl, wgl/glfw) Gymnasium finds itself.
    """
    if "MUJOCO_GL" in environ or system != "Linux":
        return None
    return None if environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY") else "egl"


def prepare_rendering() -> None:
    """Set MUJOCO_GL to `default_mujoco_gl` of this process before the first rendering env is made.

    Gymnasium reads MUJOCO_GL when an env draws its first frame, so nothing is set on import and nothing for envs
    that do not render."""
    choice = default_mujoco_gl(os.environ, platform.system())
    if choice is not None:
        os.environ["MUJOCO_GL"] = choice
        logger.info("sd2ail: MUJOCO_GL=%s (headless rendering; set MUJOCO_GL to choose another backend)", choice)


def make_option_in(task_kwargs: Mapping[str, Any], instead: str) -> str | None:
    """Why `task_kwargs` cannot go to gym.make: they hold one of its own options, the time limit (`instead`: what
    sets it) or a rendering option (the env sets those itself)."""
    if "max_episode_steps" in task_kwargs:
        return f"max_episode_steps is gym.make's time limit, not a task kwarg ({instead})"
    if rendering := [k for k in RENDER_OPTIONS if k in task_kwargs]:
        return f"{rendering[0]} is set by the env's own rendering, not a task kwarg"
    return None


def make_task_env(task: str, task_kwargs: TaskKwargs | None = None, **make_options: Any) -> gym.Env:
    """The raw Gymnasium env of `task` with its own TimeLimit (used for collection and recording); `make_options`
    (render_mode, width, height, max_episode_steps) go to gym.make, with `prepare_rendering` first if it renders."""
    task_spec(task)
    if make_options.get("render_mode") is not None:
        prepare_rendering()
    return gym.make(task, **(task_kwargs or {}), **make_options)


@dataclass(frozen=True)
class TaskSpaces:
    """A task's observation and action spaces and its control frequency (metadata render_fps)."""

    observation: gym.spaces.Space
    action: gym.spaces.Space
    fps: int

    @property
    def obs_dim(self) -> int:
        return int(np.prod(self.observation.shape))

    @property
    def act_dim(self) -> int:
        return int(np.prod(self.action.shape))


def health_checks(task: str, task_kwargs: TaskKwargs | None, obs: np.ndarray) -> dict[str, np.ndarray] | None:
    """Each of the env's own health checks on observations (rows; obs[0] = torso height z, obs[1] = torso angle):
    {"z", "angle", "state"} -> boolean mask of the rows that pass it, for the checks the env has (Hopper all three,
    Walker2d z and angle, Ant z). None where the env has none or its observation holds the x position."""
    wrapped = make_task_env(task, task_kwargs)
    env = wrapped.unwrapped
    wrapped.close()
    z_range = getattr(env, "_healthy_z_range", None)
    if z_range is None or not getattr(env, "_exclude_current_positions_from_observation", False):
        return None
    checks = {"z": (obs[:, 0] > z_range[0]) & (obs[:, 0] < z_range[1])}
    if (angle := getattr(env, "_healthy_angle_range", None)) is not None:
        checks["angle"] = (obs[:, 1] > angle[0]) & (obs[:, 1] < angle[1])
    if (state := getattr(env, "_healthy_state_range", None)) is not None:
        checks["state"] = ((obs[:, 1:] > state[0]) & (obs[:, 1:] < state[1])).all(axis=1)
    return checks


def task_spaces(task: str, task_kwargs: TaskKwargs | None = None) -> TaskSpaces:
    """The spaces and fps of `task` with `task_kwargs`, read from one env built once per process."""
    task_spec(task)
    return _task_spaces(task, tuple(sorted((task_kwargs or {}).items())))


@functools.cache
def _task_spaces(task: str, task_kwargs: tuple[tuple[str, bool | int | float | str], ...]) -> TaskSpaces:
    """Also resets the env and takes one zero-action step: a kwarg of the wrong type fails there, not mid-run."""
    kwargs = dict(task_kwargs)
    try:
        env = make_task_env(task, kwargs)
    except InputError:
        raise
    except ENV_ERRORS as e:
        raise TaskKwargsError(task, kwargs, e) from e
    except RuntimeError as e:  # MuJoCo reads MUJOCO_GL when Gymnasium's MuJoCo envs are first imported
        if "MUJOCO_GL" not in str(e):
            raise
        raise ConfigError(f"{e}: set it to egl, osmesa or glfw, or unset it") from e
    try:
        env.reset(seed=0)
        if isinstance(env.action_space, gym.spaces.Box):
            env.step(np.zeros(env.action_space.shape, dtype=env.action_space.dtype))
        return TaskSpaces(env.observation_space, env.action_space, int(round(env.metadata.get("render_fps", 30))))
    except ENV_ERRORS as e:
        raise TaskKwargsError(task, kwargs, e) from e
    finally:
        env.close()


class LeRobotMujocoWrapper(gym.Wrapper):
    """Dict observations {"agent_pos"}, `info["is_success"]`, and cheap, sparse rendering.

    MuJoCo's headless renderer costs ~100 ms a frame on CPU whatever the size, so only every
    `render_every`-th `render()` call draws a new frame (the others repeat it); 0 draws nothing (black frames).
    """

    def __init__(self, env: gym.Env, task: str, render_every: int, width: int, height: int):
        super().__init__(env)
        self.task = task
        self.task_description = task
        self.render_every = render_every
        self._blank = np.zeros((height, width, 3), dtype=np.uint8)
        self._frame = self._blank
        self._render_calls = 0
        self.observation_space = gym.spaces.Dict(
            {"agent_pos": gym.spaces.Box(-np.inf, np.inf, env.observation_space.shape, dtype=np.float32)}
        )

    def _obs(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {"agent_pos": np.asarray(obs, dtype=np.float32)}

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._render_calls = 0
        info["is_success"] = False
        return self._obs(obs), info

    def step(self, action: np.ndarray):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["is_success"] = False
        return self._obs(obs), reward, terminated, truncated, info

    def render(self) -> np.ndarray:
        if self.render_every > 0 and self._render_calls % self.render_every == 0:
            self._follow_robot()
            self._frame = self.env.render()
        self._render_calls += 1
        return self._frame if self.render_every > 0 else self._blank

    def _follow_robot(self) -> None:
        """Centre the camera on the root body. Gymnasium's rgb_array camera is a FREE camera, on which the tasks'
        `trackbodyid` has no effect, so a walking robot leaves the frame within a second."""
        viewer = self.env.mujoco_renderer.viewer  # None until the first frame, which starts at the origin anyway
        if viewer is not None:
            viewer.cam.lookat[:2] = self.env.data.xpos[1][:2]


def make_lerobot_env(
    task: str,
    task_kwargs: TaskKwargs | None = None,
    render_every: int = 50,
    render_width: int = 128,
    render_height: int = 128,
) -> gym.Env:
    """Gymnasium entry point of `lerobot_sd2ail/<task>` (TimeLimit is added by gym.make from the spec)."""
    render = {"render_mode": "rgb_array", "width": render_width, "height": render_height} if render_every else {}
    inner = make_task_env(task, task_kwargs, **render).unwrapped
    return LeRobotMujocoWrapper(inner, task, render_every, render_width, render_height)


def check_rendering(env: MujocoEnv) -> None:
    """Draw one frame of `env`'s task as its evaluations will, so that an OpenGL backend that does not work is one
    clear error before training starts, not a traceback at the first evaluation (nothing to check at render_every=0)."""
    if env.render_every <= 0:
        return
    reason, unraisable = None, sys.unraisablehook
    sys.unraisablehook = lambda _: None  # a half-made renderer fails again in its __del__: not worth a traceback
    try:
        probe = make_lerobot_env(env.task, env.task_kwargs, 1, env.render_width, env.render_height)
        try:
            probe.reset(seed=0)
            probe.render()
        finally:
            probe.close()
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 (each OpenGL backend fails in its own way)
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    finally:
        gc.collect()  # once the failure's traceback is gone, so is the renderer it held
        sys.unraisablehook = unraisable
    if reason is not None:
        backend = os.environ.get("MUJOCO_GL", "(unset)")
        raise ConfigError(f"MuJoCo cannot draw the evaluation's frames with MUJOCO_GL={backend} "
                          f"({reason}): install that backend, choose another (MUJOCO_GL=egl, osmesa or glfw), or "
                          "pass --env.render_every=0 (evaluations without video frames)")


def wrapper_id(task: str) -> str:
    """The Gymnasium id of the LeRobot wrapper of `task`: `lerobot_sd2ail/<task>`, a namespaced task's namespace joined
    to its name by a dot (a Gymnasium id holds one slash, and gym.make reads a colon as a module to import)."""
    return f"{GYM_NAMESPACE}/{task.replace('/', '.')}"


def register_task(task: str) -> str:
    """Register the LeRobot wrapper of `task` with Gymnasium (idempotent) and return its id."""
    spec = task_spec(task)
    gym_id = wrapper_id(task)
    if gym_id in gym.registry and (wrapped := gym.registry[gym_id].kwargs.get("task")) != task:
        raise UnknownTaskError(f"tasks '{wrapped}' and '{task}' cannot both be used in one process: their LeRobot "
                               f"wrappers would share the id {gym_id}")
    if gym_id not in gym.registry:
        gym.register(
            id=gym_id,
            entry_point=f"{__name__}:make_lerobot_env",
            max_episode_steps=spec.max_episode_steps,
            kwargs={"task": task},
        )
    return gym_id


@EnvConfig.register_subclass("mujoco")
@dataclass
class MujocoEnv(EnvConfig):
    """`--env.type=mujoco --env.task=Hopper-v5`: any Gymnasium MuJoCo task, features read from its spaces."""

    task: str | None = "Hopper-v5"
    fps: int = 0  # 0: the task's own control frequency (metadata render_fps)
    episode_length: int | None = None  # None: the task's own TimeLimit
    task_kwargs: TaskKwargs = field(default_factory=dict)  # to gym.make, e.g. Ant's include_cfrc_ext_in_observation
    render_every: int = 50  # draw a real frame every N render calls (0: black frames, no OpenGL)
    render_width: int = 128  # a frame costs the same ~140 ms headless at 64 or 128 pixels
    render_height: int = 128

    def __post_init__(self) -> None:
        if self.task is None:
            raise UnknownTaskError("--env.task is required for --env.type=mujoco (e.g. Hopper-v5)")
        for name, low in (("fps", 0), ("render_every", 0), ("render_width", 1), ("render_height", 1)):
            if getattr(self, name) < low:
                raise ConfigError(f"--env.{name} must be >= {low}, got {getattr(self, name)}")
        if self.episode_length is not None and self.episode_length < 1:
            raise ConfigError(f"--env.episode_length must be >= 1 (or unset: the task's own limit), got "
                              f"{self.episode_length}")
        if problem := make_option_in(self.task_kwargs, "set --env.episode_length"):
            raise ConfigError(f"--env.task_kwargs={self.task_kwargs}: {problem}")
        register_task(self.task)
        try:
            spaces = task_spaces(self.task, self.task_kwargs)
        except TaskKwargsError as e:
            if not self.task_kwargs:
                raise
            raise ConfigError(f"{self.task} does not accept --env.task_kwargs={self.task_kwargs}: {e.reason}") from e
        if self.fps <= 0:
            self.fps = spaces.fps
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(spaces.act_dim,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(spaces.obs_dim,)),
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}

    @property
    def package_name(self) -> str:
        return __name__

    @property
    def gym_id(self) -> str:
        return wrapper_id(self.task)

    @property
    def gym_kwargs(self) -> dict:
        kwargs: dict[str, Any] = {
            "task_kwargs": dict(self.task_kwargs),
            "render_every": self.render_every,
            "render_width": self.render_width,
            "render_height": self.render_height,
        }
        if self.episode_length is not None:
            kwargs["max_episode_steps"] = self.episode_length
        return kwargs
