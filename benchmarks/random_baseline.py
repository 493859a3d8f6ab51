"""The return of uniformly random actions on a task: the floor a short run's evaluation is read against.

Episode i is reset with seed + i; its actions are drawn uniformly within the env's bounds by numpy's
`default_rng(seed)`. Prints the returns and writes a JSON with the command, the CPU and the date.

usage: python benchmarks/random_baseline.py --task Hopper-v5 --episodes 20 --seed 1000 \
           --out benchmarks/results/random_hopper.json
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np
from bundle_expert import measured_on, summary

from lerobot_sd2ail.envs import make_task_env


def rollouts(task: str, episodes: int, seed: int) -> tuple[list[float], list[int]]:
    """(returns, lengths) of `episodes` episodes of uniformly random actions."""
    env, rng = make_task_env(task, {}), np.random.default_rng(seed)
    returns, lengths = [], []
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        total, steps, done = 0.0, 0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(rng.uniform(env.action_space.low, env.action_space.high))
            total, steps, done = total + float(reward), steps + 1, terminated or truncated
        returns.append(total)
        lengths.append(steps)
    env.close()
    return returns, lengths


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help="Gymnasium id, e.g. Hopper-v5")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000, help="reset seed of episode 0, and the action RNG's seed")
    p.add_argument("--out", type=Path, required=True, help="JSON to write (must not exist)")
    args = p.parse_args()
    if args.out.exists():
        p.error(f"{args.out} already exists; choose a new --out")
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    returns, lengths = rollouts(args.task, args.episodes, args.seed)
    stats = summary(returns)
    print(f"{args.task}, {args.episodes} episodes of uniformly random actions (seed {args.seed}): "
          f"{stats['mean']:.1f} ± {stats['std']:.1f}, lengths {min(lengths)}–{max(lengths)}")
    record = {"task": args.task, "episodes": args.episodes, "seed": args.seed, "returns": returns,
              "lengths": lengths, **stats, "command": shlex.join(["python", *sys.argv]), **measured_on()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
