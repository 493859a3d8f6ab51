"""The bundled checkpoints (`data/`) load back: the experts agree with their recorded demonstrations, the SD2AIL
checkpoint hops, evaluates as recorded and synthesises pseudo-experts."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import OBS_STATE

from lerobot_sd2ail.datasets import read_sd2ail_metadata, validate_expert_dataset
from lerobot_sd2ail.envs import make_task_env
from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy
from lerobot_sd2ail.recording import load_policy
from lerobot_sd2ail.synthetic import read_pseudo_expert_dataset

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
    summed = np.bincount(frames["episode_index"], weights=np.asarray(frames["next.reward"], np.float64).ravel())
    np.testing.assert_allclose(summed, meta["episode_returns"], rtol=1e-5)  # every episode's recorded return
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


SD2AIL_BUNDLE = DATA / "sd2ail" / "hopper"
BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}


def test_bundled_sd2ail_checkpoint_hops_from_pretrained():
    """data/sd2ail/hopper loads with from_pretrained and, acting deterministically from reset(seed=1000), keeps the
    Hopper healthy for 300 steps at more than twice the healthy bonus a step (standing still earns about 1)."""
    bundle = json.loads((SD2AIL_BUNDLE / "bundle.json").read_text())
    assert bundle["task"] == "Hopper-v5" and bundle["variant"] == "SD2AIL"
    policy = SD2AILPolicy.from_pretrained(SD2AIL_BUNDLE)
    policy.eval()
    env = make_task_env("Hopper-v5")
    obs, _ = env.reset(seed=1000)
    total = 0.0
    for step in range(300):
        with torch.no_grad():
            action = policy.select_action({OBS_STATE: torch.as_tensor(obs, dtype=torch.float32)[None]})
        obs, reward, terminated, truncated, _ = env.step(action[0].numpy())
        total += float(reward)
        assert not (terminated or truncated), f"fell at step {step}"
    assert total > 600.0


@pytest.mark.slow
def test_bundled_sd2ail_evaluation_and_synthesis(tmp_path: Path):
    """bundle.json's lerobot-eval command, run again, gives a mean return within 10 % of the recorded one (other CPUs
    round differently, and a Hopper's contacts amplify that); `lerobot-sd2ail synthesize` from the bundle writes a
    pseudo-expert dataset whose every confidence beats the checkpoint's tau, by the command its model card gives."""
    bundle = json.loads((SD2AIL_BUNDLE / "bundle.json").read_text())
    recorded = bundle["eval"]
    assert recorded["mean"] == pytest.approx(np.mean(recorded["returns"])) and len(recorded["returns"]) == 10
    repo = DATA.parent
    rerun = subprocess.run([str(BIN / recorded["command"].split()[0]), *recorded["command"].split()[1:],
                            f"--output_dir={tmp_path / 'eval'}"], cwd=repo, env=ENV, capture_output=True, text=True,
                           timeout=900)
    assert rerun.returncode == 0, rerun.stderr[-4000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    returns = [r for task in info["per_task"] for r in task["metrics"]["sum_rewards"]]
    assert np.mean(returns) == pytest.approx(recorded["mean"], rel=0.1)

    tau = json.loads((SD2AIL_BUNDLE / "sd2ail_summary.json").read_text())["tau"]
    root = tmp_path / "pseudo"
    card = (SD2AIL_BUNDLE / "README.md").read_text()  # its synthesize command, placeholders filled in, 64 samples
    command = re.search(r"^lerobot-sd2ail synthesize .*?(?:\\\n.*)?$", card, re.M).group(0).replace("\\\n", " ")
    command = (command.replace("<local folder of local/hopper_expert>", str(DATA / "hopper_expert"))
               .replace("<user>/<dataset>", "local/bundled_pseudo").replace("--num-samples 100000", "--num-samples 64"))
    out = subprocess.run([str(BIN / "lerobot-sd2ail"), *command.split()[1:], "--root", str(root)], cwd=repo,
                         env=ENV, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-4000:]
    data = read_pseudo_expert_dataset(root, "Hopper-v5")
    assert len(data) == 64 and bool((data.confidence > tau).all())
    assert read_sd2ail_metadata(root)["tau"] == pytest.approx(tau)
    policy = SD2AILPolicy.from_pretrained(SD2AIL_BUNDLE)  # D of the written rows, again: a 20-draw mean of the estimate
    obs, actions = torch.from_numpy(data.observations), torch.from_numpy(data.actions)
    with torch.no_grad():
        again = torch.stack([policy.confidence(obs, actions) for _ in range(20)]).mean(0).numpy()
    assert again.mean() > tau  # rows the checkpoint trusts more than tau, not arbitrary candidates
    assert np.abs(again - data.confidence).mean() < 0.03  # each row's column is its D, up to one draw's noise (~0.02)
