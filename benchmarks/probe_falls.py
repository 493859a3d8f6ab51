"""Why a policy's evaluation episodes end early: which of the env's health checks ends them, and what follows.

For each checkpoint, `--episodes` deterministic episodes (episode i reset with seed `--seed` + i, as `lerobot-eval
--seed` does) run with the env's termination off (`terminate_when_unhealthy=False`) to the env's time limit. Per
episode: the first step at which the env would have terminated, the health checks that failed there (torso height
`z`, torso `angle`, `state` range) and the torso's height and angle there (observation dims 0 and 1), the return up
to and including that step (what an evaluation with terminations scores), the return over the whole time limit, and
how many later steps pass every check again. Hopper-v5, Walker2d-v5 and Ant-v5 (the tasks with health checks).

usage: python benchmarks/probe_falls.py --checkpoints RUN/checkpoints/055000/pretrained_model ... \
           --episodes 10 --seed 1000 --out falls.json
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np
import torch
from bundle_expert import measured_on

from lerobot_sd2ail.bench import relative
from lerobot_sd2ail.envs import health_checks, make_task_env
from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy


def episode(policy: SD2AILPolicy, seed: int) -> dict:
    """One deterministic episode without termination, with where and why the env would have ended it."""
    cfg = policy.config
    env = make_task_env(cfg.env_task, {**cfg.env_task_kwargs, "terminate_when_unhealthy": False})
    obs, _ = env.reset(seed=seed)
    observations, rewards, truncated = [], [], False
    while not truncated:
        with torch.no_grad():
            action = policy.select_action({"observation.state": torch.as_tensor(obs, dtype=torch.float32)[None]})
        obs, reward, _, truncated, _ = env.step(action[0].numpy())
        observations.append(obs)
        rewards.append(float(reward))
    env.close()
    checks = health_checks(cfg.env_task, cfg.env_task_kwargs, np.asarray(observations))
    passed = np.logical_and.reduce(list(checks.values()))
    failed_at = np.flatnonzero(~passed)
    first = int(failed_at[0]) if len(failed_at) else None
    return {
        "seed": seed,
        "steps": len(rewards),
        "terminated_at": None if first is None else first + 1,  # env steps taken when the env would have ended it
        "failed_checks": [] if first is None else [name for name, ok in checks.items() if not ok[first]],
        "z_and_angle_there": None if first is None else [float(v) for v in observations[first][:2]],
        "return_with_termination": float(sum(rewards[: len(rewards) if first is None else first + 1])),
        "return_without_termination": float(sum(rewards)),
        "healthy_steps_after": 0 if first is None else int(passed[first + 1 :].sum()),
    }


def probe(checkpoint: Path, episodes: int, seed: int) -> dict:
    policy = SD2AILPolicy.from_pretrained(checkpoint)
    policy.eval()
    runs = [episode(policy, seed + i) for i in range(episodes)]
    ended = [r for r in runs if r["terminated_at"] is not None]
    checks = sorted({name for r in ended for name in r["failed_checks"]})
    return {
        "checkpoint": relative(checkpoint),
        "task": policy.config.env_task,
        "mean_return_with_termination": statistics.mean(r["return_with_termination"] for r in runs),
        "mean_return_without_termination": statistics.mean(r["return_without_termination"] for r in runs),
        "episodes_ended": len(ended),
        "ended_by": {name: sum(name in r["failed_checks"] for r in ended) for name in checks},
        "episodes": runs,
    }


def checkpoints_parser(doc: str) -> argparse.ArgumentParser:
    """The arguments of a probe over checkpoints' seeded evaluation episodes (`doc`: the probe's docstring)."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--checkpoints", type=Path, nargs="+", required=True, help="pretrained_model folders")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=1000, help="episode i is reset with seed + i")
    p.add_argument("--out", type=Path, required=True)
    return p


def unique_checkpoints(paths: list[Path]) -> list[Path]:
    """The checkpoint folders once each, resolved (checkpoints/last is a link to a step's folder)."""
    return list(dict.fromkeys(path.resolve() for path in paths))


def main() -> None:
    p = checkpoints_parser(__doc__)
    args = p.parse_args()
    args.checkpoints = unique_checkpoints(args.checkpoints)
    missing = [c for c in args.checkpoints if not (c / "config.json").is_file()]
    if missing:
        p.error(f"{missing[0]} is not a checkpoint folder (no config.json)")
    torch.set_num_threads(1)
    results = []
    for checkpoint in args.checkpoints:
        result = probe(checkpoint, args.episodes, args.seed)
        results.append(result)
        print(f"{result['checkpoint']}: return {result['mean_return_with_termination']:.1f} with termination, "
              f"{result['mean_return_without_termination']:.1f} without; {result['episodes_ended']} of "
              f"{args.episodes} episodes ended early, by {result['ended_by']}", flush=True)
    report = {"probe": "falls", "episodes": args.episodes, "seed": args.seed, **measured_on(), "checkpoints": results}
    args.out.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
