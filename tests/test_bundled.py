"""The bundled expert checkpoints and their recorded demonstrations (`data/`) load back and agree with each other."""

import json
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_sd2ail.datasets import read_sd2ail_metadata, validate_expert_dataset
from lerobot_sd2ail.envs import make_task_env
from lerobot_sd2ail.recording import load_policy

DATA = Path(__file__).resolve().parents[1] / "data"
BUNDLED = [  # (task, expert checkpoint, demonstrations, target return)
    ("Hopper-v5", "experts/hopper", "hopper_expert", 3000.0),
    ("Walker2d-v5", "experts/walker2d", "walker2d_expert", 4000.0),
    ("HalfCheetah-v5", "experts/halfcheetah", "halfcheetah_expert", 4500.0),
    ("Ant-v5", "experts/ant", "ant_expert", 3500.0),
]
# Observed on an AVX2-only AMD EPYC against demos recorded on an AVX-512/AMX Xeon: the policy's actions differ by up to
# 1.7e-6, and under the recorded actions the env's observations differ from a contact on, then diverge (HalfCheetah:
# 1e-7 at step 35, 3.8 at step 50; Ant from step 120). So the env is checked over the first REPLAY_STEPS frames only.
REPLAY_STEPS = 20
ATOL = 1e-5


@pytest.mark.parametrize("task, expert, demos, target", [  # Hopper in the fast tier, the other three slow
    pytest.param(*b, id=b[0], marks=() if b[0] == "Hopper-v5" else pytest.mark.slow) for b in BUNDLED])
def test_bundled_demos_replay_from_the_bundled_expert(task: str, expert: str, demos: str, target: float):
    """16 episodes with their returns; every frame's action is the checkpoint's deterministic action for its
    observation, episode i starts at `reset(seed + i)`, and episode 0's first frames are the env's under its recorded
    actions (all to 1e-5)."""
    root = DATA / demos
    meta = read_sd2ail_metadata(root)
    assert meta["task"] == task and meta["source"] == {"type": "policy", "policy": f"data/{expert}",
                                                       "deterministic": True}
    dataset = LeRobotDataset(f"local/{demos}", root=root)
    validate_expert_dataset(dataset, task)
    assert dataset.meta.total_episodes == 16 == len(meta["episode_returns"])
    frames = dataset.hf_dataset.with_format("numpy")[:]
    first = frames["episode_index"] == 0
    np.testing.assert_allclose(frames["next.reward"][first].sum(), meta["episode_returns"][0], rtol=1e-5)
    returns = np.asarray(meta["episode_returns"])
    checked = json.loads((DATA / expert / "expert.json").read_text())
    assert checked["task"] == task
    assert returns.mean() >= target and checked["eval"]["mean"] >= target, f"{task}: below the target {target}"

    policy = load_policy(str(DATA / expert), task, deterministic=True)
    policy_actions = np.stack([policy(state) for state in frames["observation.state"]])
    np.testing.assert_allclose(policy_actions, frames["action"], rtol=0, atol=ATOL)
    env = make_task_env(task)
    for episode in range(16):
        (start,) = frames["observation.state"][(frames["episode_index"] == episode) & (frames["frame_index"] == 0)]
        reset = env.reset(seed=meta["seed"] + episode)[0].astype(np.float32)
        np.testing.assert_allclose(reset, start, rtol=0, atol=ATOL)
    obs, _ = env.reset(seed=meta["seed"])
    states, actions = frames["observation.state"][first][:REPLAY_STEPS], frames["action"][first][:REPLAY_STEPS]
    np.testing.assert_array_equal(frames["frame_index"][first][:REPLAY_STEPS], np.arange(REPLAY_STEPS))  # in order
    for state, action in zip(states, actions, strict=True):
        np.testing.assert_allclose(obs.astype(np.float32), state, rtol=0, atol=ATOL)
        obs, *_ = env.step(action)
