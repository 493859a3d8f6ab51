"""The `mujoco` env type through LeRobot's own factory, and plugin registration."""

import json
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.envs.factory import make_env

from lerobot_sd2ail.envs import MujocoEnv, UnknownTaskError, default_mujoco_gl, health_checks


def test_make_env_gives_what_lerobot_eval_needs():
    cfg = MujocoEnv(task="Hopper-v5", render_every=1)
    assert cfg.fps == 125
    assert cfg.features["agent_pos"].shape == (11,) and cfg.features["action"].shape == (3,)
    envs = make_env(cfg, n_envs=1)["mujoco"][0]
    try:
        obs, info = envs.reset(seed=0)
        assert set(obs) == {"agent_pos"}
        assert obs["agent_pos"].shape == (1, 11) and obs["agent_pos"].dtype == np.float32
        obs, reward, terminated, truncated, info = envs.step(np.zeros((1, 3), dtype=np.float32))
        assert obs["agent_pos"].shape == (1, 11) and reward.shape == (1,)
        assert "is_success" in info and not info["is_success"][0]
        assert envs.call("_max_episode_steps")[0] == 1000
        frame = envs.call("render")[0]
        assert frame.dtype == np.uint8 and frame.shape == (128, 128, 3) and frame.any()
    finally:
        envs.close()


def test_rendered_frames_follow_the_robot():
    envs = make_env(MujocoEnv(task="Hopper-v5", render_every=1), n_envs=1)["mujoco"][0]
    inner = envs.envs[0].unwrapped
    try:
        envs.reset(seed=0)
        envs.call("render")

        def move_to(x: float) -> None:
            qpos = inner.data.qpos.copy()
            qpos[0] = x
            inner.set_state(qpos, inner.data.qvel.copy())

        move_to(10.0)  # 10 m down the track: a camera left at the origin no longer sees it
        with_robot = envs.call("render")[0]
        move_to(13.0)
        robot_gone = inner.render()  # the same camera, without re-centring
        assert (with_robot != robot_gone).any(axis=-1).mean() > 0.01
    finally:
        envs.close()


def test_episode_length_overrides_the_time_limit():
    envs = make_env(MujocoEnv(task="Hopper-v5", episode_length=7, render_every=0), n_envs=1)["mujoco"][0]
    try:
        assert envs.call("_max_episode_steps")[0] == 7
        envs.reset(seed=0)
        for _ in range(7):
            _, _, terminated, truncated, _ = envs.step(np.zeros((1, 3), dtype=np.float32))
        assert truncated[0] and not terminated[0]
        frame = envs.call("render")[0]
        assert frame.shape == (128, 128, 3) and not frame.any()  # render_every=0: black frames, no OpenGL
    finally:
        envs.close()


@pytest.mark.parametrize("include_cfrc_ext, obs_dim", [(False, 27), (True, 105)])
def test_task_kwargs_reach_the_env(include_cfrc_ext: bool, obs_dim: int):
    cfg = MujocoEnv(task="Ant-v5", task_kwargs={"include_cfrc_ext_in_observation": include_cfrc_ext}, render_every=0)
    assert cfg.features["agent_pos"].shape == (obs_dim,)
    envs = make_env(cfg, n_envs=1)["mujoco"][0]
    try:
        obs, _ = envs.reset(seed=0)
        assert obs["agent_pos"].shape == (1, obs_dim)
    finally:
        envs.close()


def test_a_namespaced_task_gets_a_wrapper_and_a_name_clash_is_refused():
    gym.register(id="sd2ailtest/Hop-v5", entry_point="gymnasium.envs.mujoco.hopper_v5:HopperEnv", max_episode_steps=9)
    gym.register(id="sd2ailtest.Hop-v5", entry_point="gymnasium.envs.mujoco.hopper_v5:HopperEnv", max_episode_steps=9)
    cfg = MujocoEnv(task="sd2ailtest/Hop-v5", render_every=0)
    envs = make_env(cfg, n_envs=1)["mujoco"][0]
    try:
        obs, _ = envs.reset(seed=0)
        assert obs["agent_pos"].shape == (1, 11) and envs.call("_max_episode_steps")[0] == 9
    finally:
        envs.close()
    with pytest.raises(UnknownTaskError, match=r"tasks 'sd2ailtest/Hop-v5' and 'sd2ailtest.Hop-v5' cannot both be"):
        MujocoEnv(task="sd2ailtest.Hop-v5")


def test_unknown_task_is_a_clear_error():
    with pytest.raises(UnknownTaskError, match=r"unknown task 'Hopperr-v5': not a registered Gymnasium environment"):
        MujocoEnv(task="Hopperr-v5")
    with pytest.raises(UnknownTaskError, match="--env.task is required"):
        MujocoEnv(task=None)


@pytest.mark.parametrize("ignore_terminations", [False, True])
def test_collector_termination_semantics(ignore_terminations: bool):
    from lerobot_sd2ail.collector import Collector
    from lerobot_sd2ail.replay import AgentReplay

    collector = Collector("Hopper-v5", {}, seed=0, ignore_terminations=ignore_terminations)
    replay = AgentReplay(1000, 11, 3)
    rng = np.random.default_rng(0)
    for _ in range(1000):  # uniformly random actions: the hopper falls within tens of steps
        collector.step(rng.uniform(-1.0, 1.0, 3), replay)
    terminal = replay.storage["terminated"].numpy().astype(bool)
    z, angle = replay.storage["next_obs"].numpy()[:, :2].T
    unhealthy = (z <= 0.7) | (np.abs(angle) >= 0.2)  # Hopper-v5 is healthy only while z > 0.7 and |angle| < 0.2
    if ignore_terminations:  # the reference's no_terminal: fallen states keep coming until the 1000-step limit
        assert not terminal.any() and unhealthy.sum() > 500 and collector.episodes == 1
        fall = int(np.flatnonzero(unhealthy)[0])  # the logged return is the env's: rewards up to the first fall
        rewards = replay.storage["env_reward"].numpy().astype(np.float64)
        assert collector.last_length == fall + 1 < 1000
        assert collector.last_return == pytest.approx(rewards[: fall + 1].sum(), rel=1e-6)
        assert abs(collector.last_return - rewards.sum()) > 1.0
    else:  # Gymnasium semantics: every fall is a terminal transition and starts a new episode
        assert terminal.sum() == collector.episodes > 10 and unhealthy[terminal].all()


@pytest.mark.parametrize("task", ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Ant-v5"])
def test_a_collector_loaded_from_its_state_continues_bit_exactly(task: str):
    """What a resumed run collects: a second collector (another seed) loaded from the first's state mid-episode
    stores the same transitions, to the bit, as the first one continuing."""
    from lerobot_sd2ail.collector import Collector
    from lerobot_sd2ail.replay import AgentReplay

    straight = Collector(task, {}, seed=0, ignore_terminations=True)
    obs_dim, act_dim = straight.env.observation_space.shape[0], straight.env.action_space.shape[0]
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, (60, act_dim))

    def collect(collector: Collector, steps: np.ndarray) -> dict[str, torch.Tensor]:
        replay = AgentReplay(len(steps), obs_dim, act_dim)
        for action in steps:
            collector.step(action, replay)
        return replay.storage

    collect(straight, actions[:30])
    tensors, scalars = straight.state_dict()
    tensors, scalars = {k: v.clone() for k, v in tensors.items()}, json.loads(json.dumps(scalars))
    continued = collect(straight, actions[30:])
    resumed = Collector(task, {}, seed=1, ignore_terminations=True)
    resumed.load_state_dict(tensors, scalars)
    again = collect(resumed, actions[30:])
    assert continued.keys() == again.keys()
    assert all(torch.equal(continued[key], again[key]) for key in continued), task


def test_fallen_tail_ends_an_episode_k_steps_after_its_first_fall_as_a_truncation():
    from lerobot_sd2ail.collector import Collector
    from lerobot_sd2ail.replay import AgentReplay

    k = 25
    collector = Collector("Hopper-v5", {}, seed=0, ignore_terminations=True, fallen_tail_steps=k)
    replay = AgentReplay(1000, 11, 3)
    rng = np.random.default_rng(0)
    for _ in range(1000):
        collector.step(rng.uniform(-1.0, 1.0, 3), replay)
    z, angle = replay.storage["next_obs"].numpy()[:, :2].T
    unhealthy = (z <= 0.7) | (np.abs(angle) >= 0.2)  # Hopper-v5's termination condition on the reached state
    assert not replay.storage["terminated"].numpy().any()  # a truncation: the tail is bootstrapped, not terminal
    starts = [0]  # each episode ends k steps after the step of its first fall, then the env resets
    while len(falls := np.flatnonzero(unhealthy[starts[-1] :])) and starts[-1] + falls[0] + k + 1 < 1000:
        starts.append(starts[-1] + int(falls[0]) + k + 1)
    assert len(starts) - 1 == collector.episodes > 10
    assert np.allclose(replay.storage["obs"].numpy()[starts, 0], 1.25, atol=0.01)  # fresh resets (z = 1.25 + noise)
    assert unhealthy.sum() <= (k + 1) * len(starts)  # at most the k-step tail (+ the fall) of each episode is fallen


def test_importing_registers_the_types_and_sets_no_mujoco_gl_and_rendering_picks_egl_headless():
    script = (
        "import json, os\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "before = [sorted(PreTrainedConfig.get_known_choices()), sorted(EnvConfig.get_known_choices())]\n"
        "import lerobot_sd2ail, lerobot_sd2ail.envs, lerobot_sd2ail.modeling_sd2ail, lerobot_sd2ail.cli\n"
        "after = [sorted(PreTrainedConfig.get_known_choices()), sorted(EnvConfig.get_known_choices())]\n"
        "imported_gl = os.environ.get('MUJOCO_GL')\n"
        "from lerobot_sd2ail.envs import make_lerobot_env\n"
        "env = make_lerobot_env('Hopper-v5', render_every=1, render_width=32, render_height=32)\n"
        "env.reset(seed=0)\n"
        "drawn = bool(env.render().any())\n"
        "print(json.dumps([before, after, imported_gl, os.environ.get('MUJOCO_GL'), drawn]))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, env=env)
    (policies_before, envs_before), (policies_after, envs_after), *gl = json.loads(out.stdout.strip().splitlines()[-1])
    assert "sd2ail" not in policies_before and "mujoco" not in envs_before
    assert "sd2ail" in policies_after and "mujoco" in envs_after
    assert gl == [None, "egl", True]  # nothing on import; egl once a headless env renders, and it draws


@pytest.mark.parametrize(
    ("environ", "system", "expected"),
    [
        ({}, "Linux", "egl"),
        ({"MUJOCO_GL": "osmesa"}, "Linux", None),  # the user's choice wins
        ({"MUJOCO_GL": "egl"}, "Linux", None),
        ({"DISPLAY": ":0"}, "Linux", None),  # a desktop: Gymnasium's own choice (glfw first)
        ({"WAYLAND_DISPLAY": "wayland-0"}, "Linux", None),
        ({}, "Darwin", None),  # egl does not exist on macOS
        ({}, "Windows", None),
    ],
)
def test_mujoco_gl_is_chosen_by_platform(environ, system, expected):
    assert default_mujoco_gl(environ, system) == expected


def test_task_spaces_come_from_one_env_per_task_and_kwargs():
    from lerobot_sd2ail.datasets import data_format
    from lerobot_sd2ail.envs import _task_spaces, task_spaces

    reference = gym.make("Pusher-v5")
    _task_spaces.cache_clear()
    spaces = task_spaces("Pusher-v5")
    assert (spaces.obs_dim, spaces.act_dim, spaces.fps) == (23, 7, 20)
    assert data_format("Pusher-v5").low.shape == (7,)
    assert spaces.action == reference.action_space and spaces.observation == reference.observation_space
    cfg = MujocoEnv(task="Pusher-v5", render_every=0)
    assert cfg.fps == 20 and cfg.features["action"].shape == (7,) and cfg.features["agent_pos"].shape == (23,)
    assert _task_spaces.cache_info().misses == 1  # both task_spaces and MujocoEnv read one env
    assert task_spaces("Ant-v5", {"include_cfrc_ext_in_observation": False}).obs_dim == 27
    assert task_spaces("Ant-v5", {"include_cfrc_ext_in_observation": True}).obs_dim == 105


@pytest.mark.parametrize("task, names", [("Hopper-v5", ["z", "angle", "state"]), ("Walker2d-v5", ["z", "angle"]),
                                         ("Ant-v5", ["z"])])
def test_health_checks_on_observations_agree_with_the_envs_is_healthy(task: str, names: list[str]):
    """Every check passes exactly where the env's own is_healthy holds, along random rollouts that fall."""
    env = gym.make(task, terminate_when_unhealthy=False)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    env.action_space.seed(0)
    observations, healthy = [], []
    for _ in range(300):
        obs, *_ = env.step(env.action_space.sample() * rng.uniform(0.5, 1.0))
        observations.append(obs)
        healthy.append(env.unwrapped.is_healthy)
    checks = health_checks(task, None, np.asarray(observations))
    assert list(checks) == names
    assert np.logical_and.reduce(list(checks.values())).tolist() == healthy
    assert any(healthy) and (task == "Ant-v5" or not all(healthy))  # Hopper and Walker2d fall (random Ant stays up)
    assert health_checks("HalfCheetah-v5", None, np.asarray(observations)[:, :1]) is None


def test_collector_closes_its_env_once_when_closed_or_dropped(monkeypatch):
    import gc

    from lerobot_sd2ail import collector as collector_module
    from lerobot_sd2ail.envs import make_task_env

    closed = []

    def make_recording_close(task, task_kwargs):
        env = make_task_env(task, task_kwargs)
        close = env.close
        env.close = lambda: (closed.append(task), close())
        return env

    monkeypatch.setattr(collector_module, "make_task_env", make_recording_close)
    dropped = collector_module.Collector("Hopper-v5", {}, seed=0, ignore_terminations=False)
    del dropped
    gc.collect()
    assert closed == ["Hopper-v5"]
    explicit = collector_module.Collector("Hopper-v5", {}, seed=0, ignore_terminations=False)
    explicit.close()
    del explicit
    gc.collect()
    assert closed == ["Hopper-v5", "Hopper-v5"]
