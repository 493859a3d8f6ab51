"""The actor average against the online actor of the same checkpoints, on the same evaluation episodes.

For a run trained with `--policy.actor_ema_tau` > 0, each checkpoint holds both the online actor θ (which collected
and was trained) and its weight average θ̄ (which lerobot-train evaluated, unless the run set eval_actor=online).
Per checkpoint, `--episodes` deterministic episodes (episode i reset with seed `--seed` + i, as `lerobot-eval --seed`
does) are scored for each actor with the env's terminations, as an evaluation scores them. The pairs share their
episode seeds, so the difference is the actors' alone.

usage: python benchmarks/probe_actor_ema.py --checkpoints RUN/checkpoints/*/pretrained_model \
           --episodes 10 --seed 1000 --out actor_ema.json
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import torch
from bundle_expert import measured_on
from probe_falls import checkpoints_parser, episode, unique_checkpoints

from lerobot_sd2ail.bench import relative
from lerobot_sd2ail.configuration_sd2ail import EVAL_ACTORS
from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy


def probe(checkpoint: Path, episodes: int, seed: int) -> dict:
    """Both actors' evaluation returns on episodes seed .. seed + episodes - 1."""
    policy = SD2AILPolicy.from_pretrained(checkpoint)
    policy.eval()
    result: dict = {"checkpoint": relative(checkpoint), "step": int(checkpoint.parent.name)}  # checkpoints/<step>/
    for actor in EVAL_ACTORS:
        policy.config.eval_actor = actor  # select_action reads it at every call
        returns = [episode(policy, seed + i)["return_with_termination"] for i in range(episodes)]
        result[actor] = {"mean_return": statistics.mean(returns), "returns": returns}
    return result


def main() -> None:
    p = checkpoints_parser(__doc__)
    args = p.parse_args()
    checkpoints = unique_checkpoints(args.checkpoints)
    for checkpoint in checkpoints:
        if not (checkpoint / "config.json").is_file():
            p.error(f"{checkpoint} is not a checkpoint folder (no config.json)")
        if not checkpoint.parent.name.isdigit():
            p.error(f"{checkpoint} is not in a checkpoints/<step>/pretrained_model folder")
        if json.loads((checkpoint / "config.json").read_text()).get("actor_ema_tau", 0.0) <= 0:
            p.error(f"{checkpoint} was trained without --policy.actor_ema_tau: it holds no actor average")
    torch.set_num_threads(1)
    results = sorted((probe(c, args.episodes, args.seed) for c in checkpoints), key=lambda r: r["step"])
    print("| step | actor average θ̄ | online actor θ |\n|---|---|---|")
    for r in results:
        print(f"| {r['step']} | {r['ema']['mean_return']:.1f} | {r['online']['mean_return']:.1f} |")
    means = {actor: statistics.mean(r[actor]["mean_return"] for r in results) for actor in EVAL_ACTORS}
    print(f"| mean | {means['ema']:.1f} | {means['online']:.1f} |")
    report = {"probe": "actor_ema", "episodes": args.episodes, "seed": args.seed, **measured_on(),
              "mean_over_checkpoints": means, "checkpoints": results}
    args.out.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
