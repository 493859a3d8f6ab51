"""A short seeded lerobot-train run of SD2AIL learns: its evaluation beats uniformly random actions by a margin."""

import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_train import BIN, ENV

from lerobot_sd2ail.cli import main
from lerobot_sd2ail.envs import make_task_env

TASK = "InvertedPendulum-v5"


def random_return(episodes: int, seed: int) -> float:
    """Mean return of uniformly random actions in the env's bounds, episode i reset with seed + i."""
    env, rng, returns = make_task_env(TASK, {}), np.random.default_rng(seed), []
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(rng.uniform(env.action_space.low, env.action_space.high))
            total, done = total + reward, terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


@pytest.mark.slow
def test_a_short_seeded_run_balances_far_longer_than_random_actions(tmp_path: Path):
    demos, out = tmp_path / "demos", tmp_path / "run"
    record = ["record", "--policy.path", "expert_policies:pendulum_push", "--task", TASK, "--episodes", "2", "--seed",
              "0", "--max-steps", "200", "--repo-id", "test/pendulum_experts", "--root", str(demos)]
    assert main(record) == 0
    args = ["--policy.type=sd2ail", "--policy.push_to_hub=false", "--policy.device=cpu", "--policy.warmup_steps=200",
            "--policy.agent_batch_size=64", "--policy.expert_batch_size=64", "--policy.num_generated_per_update=64",
            "--policy.disc_hidden_dim=64", "--policy.actor_hidden_dims=[64,64]", "--policy.critic_hidden_dims=[64,64]",
            "--policy.log_freq=0", "--batch_size=1", "--num_workers=0", "--seed=0", "--env.type=mujoco",
            f"--env.task={TASK}", "--env.render_every=0", "--dataset.repo_id=test/pendulum_experts",
            f"--dataset.root={demos}", "--steps=1000", "--save_freq=1000", "--eval_freq=1000", "--eval.n_episodes=5",
            "--eval.batch_size=1", f"--output_dir={out}"]
    result = subprocess.run([str(BIN / "lerobot-train"), *args], env=ENV, capture_output=True, text=True, timeout=600)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-3000:]
    (trained,) = [float(v) for v in re.findall(r"'avg_sum_reward': ([0-9.eE+-]+)", log.split("Suite overall")[-1])]
    random = random_return(20, seed=0)
    assert random < 10 and trained > 5 * random and trained > 30, (trained, random)
