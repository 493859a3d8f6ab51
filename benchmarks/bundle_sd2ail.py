"""Bundle a trained SD2AIL checkpoint into ``data/sd2ail/<name>``: evaluate candidates, keep the best, write its card.

Each candidate (a checkpoint step of one ``lerobot-train`` run, e.g. a ``lerobot-sd2ail bench`` run's ``train/``
folder) gets the expert bundling's 10-episode ``lerobot-eval`` (seed 1000). The one with the highest mean return is
copied (``train_config.json`` left out), with ``sd2ail_summary.json`` kept as the run wrote it, a model card
(``README.md``, from ``hub_cards/model_card.md``) and ``bundle.json`` (how it was trained, chosen and evaluated, and
on which CPU and date).

Candidates may come from several runs (e.g. the seeds of one benchmark): each `--train-dir` is followed by its
`--steps`; `bundle.json` names the run of the kept checkpoint and of each rejected one.

usage: python benchmarks/bundle_sd2ail.py --task Hopper-v5 --name hopper --train-dir <run>/train \
           --steps 140000 150000 [--train-dir <other run>/train --steps 150000] --selection "why these candidates" \
           --command "the command that trained the runs"
"""

from __future__ import annotations

import json
from pathlib import Path

from bundle_expert import (
    DATA,
    EVAL_EPISODES,
    EVAL_SEED,
    candidate_arguments,
    checkpoint_dir,
    copy_checkpoint,
    eval_args,
    evaluate,
    measured_on,
    summary,
)

from lerobot_sd2ail import SD2AILPolicy
from lerobot_sd2ail.checkpoint_extras import read_summary
from lerobot_sd2ail.model_card import render_model_card


def evaluation_text(returns: list[float], command: str, measured: dict) -> str:
    """The card's evaluation paragraph, with the CPU and date of `measured` (see `measured_on`)."""
    stats = summary(returns)
    return (f"Average return **{stats['mean']:.2f}** (std {stats['std']:.2f}) over {len(returns)} episodes "
            f"(per episode: {', '.join(f'{r:.1f}' for r in returns)}), deterministic tanh(mean) actions, episode i "
            f"reset with seed {EVAL_SEED} + i; {measured['machine']['cpu']}, {measured['date']}:\n\n```bash\n"
            f"{command}\n```")


def main() -> None:
    p = candidate_arguments(__doc__, "data/sd2ail/<name>", "bundle.json", runs=True)
    p.add_argument("--command", required=True, help="the command that trained the runs (stored in bundle.json)")
    p.add_argument("--dataset-repo-id", default=None, help="the expert dataset's repo id, for the card")
    p.add_argument("--data", type=Path, default=DATA, help="output folder (default: the repository's data/)")
    p.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES)
    args = p.parse_args()
    data = args.data.resolve()
    out = data / "sd2ail" / args.name
    if out.exists():
        p.error(f"{out} already exists; remove it (git rm -r) to re-bundle {args.name}")
    if len(args.steps) != len(args.train_dir):
        p.error(f"{len(args.train_dir)} --train-dir but {len(args.steps)} --steps: give each run its own --steps")
    candidates = {(str(run), step): checkpoint_dir(run, step)  # every step of every run checked first
                  for run, steps in zip(args.train_dir, args.steps, strict=True) for step in steps}

    returns = {}
    for (run, step), ckpt in candidates.items():
        returns[run, step] = evaluate(ckpt, args.task, args.eval_episodes)
        print(f"{args.task} {run} step {step}: {summary(returns[run, step])}", flush=True)
    best = max(returns, key=lambda c: summary(returns[c])["mean"])

    copy_checkpoint(candidates[best], out)

    rel = f"{data.name}/sd2ail/{args.name}"
    eval_command = " ".join(["lerobot-eval", *eval_args(rel, args.task, args.eval_episodes)])
    policy = SD2AILPolicy.from_pretrained(str(out))
    measured = measured_on()
    card = render_model_card(policy, args.dataset_repo_id, None, None, summary=read_summary(out),
                             evaluation=evaluation_text(returns[best], eval_command, measured), repo_id=rel)
    (out / "README.md").write_text(str(card) + "\n")
    meta = {
        "task": args.task,
        "variant": policy.config.variant,
        "command": args.command,
        "run": best[0],
        "checkpoint_step": best[1],
        "selection": args.selection,
        "eval": {"command": eval_command, "episodes": args.eval_episodes, "returns": returns[best],
                 **summary(returns[best]), **measured},
        "rejected": [{"run": run, "checkpoint_step": step, **{f"eval_{k}": v for k, v in summary(r).items()}}
                     for (run, step), r in returns.items() if (run, step) != best],
    }
    (out / "bundle.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"kept {best[0]} step {best[1]}: eval {summary(returns[best])} -> {out}")


if __name__ == "__main__":
    main()
