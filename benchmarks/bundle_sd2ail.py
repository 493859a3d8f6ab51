"""Bundle a trained SD2AIL checkpoint into ``data/sd2ail/<name>``: evaluate candidates, keep the best, write its card.

Each candidate (a checkpoint step of one ``lerobot-train`` run, e.g. a ``lerobot-sd2ail bench`` run's ``train/``
folder) gets the expert bundling's 10-episode ``lerobot-eval`` (seed 1000). The one with the highest mean return is
copied (``train_config.json`` left out), with ``sd2ail_summary.json`` kept as the run wrote it, a model card
(``README.md``, from ``hub_cards/model_card.md``) and ``bundle.json`` (how it was trained, chosen and evaluated, and
on which CPU and date).

usage: python benchmarks/bundle_sd2ail.py --task Hopper-v5 --name hopper --train-dir <run>/train \
           --steps 140000 150000 --selection "why these candidates" --command "the command that trained the run"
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
from lerobot_sd2ail.hub import read_summary, render_model_card


def evaluation_text(returns: list[float], command: str, measured: dict) -> str:
    """The card's evaluation paragraph, with the CPU and date of `measured` (see `measured_on`)."""
    stats = summary(returns)
    return (f"Average return **{stats['mean']:.2f}** (std {stats['std']:.2f}) over {len(returns)} episodes "
            f"(per episode: {', '.join(f'{r:.1f}' for r in returns)}), deterministic tanh(mean) actions, episode i "
            f"reset with seed {EVAL_SEED} + i; {measured['machine']['cpu']}, {measured['date']}:\n\n```bash\n"
            f"{command}\n```")


def main() -> None:
    p = candidate_arguments(__doc__, "data/sd2ail/<name>", "bundle.json")
    p.add_argument("--command", required=True, help="the command that trained the run (stored in bundle.json)")
    p.add_argument("--dataset-repo-id", default=None, help="the expert dataset's repo id, for the card")
    p.add_argument("--data", type=Path, default=DATA, help="output folder (default: the repository's data/)")
    p.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES)
    args = p.parse_args()
    data = args.data.resolve()
    out = data / "sd2ail" / args.name
    if out.exists():
        p.error(f"{out} already exists; remove it (git rm -r) to re-bundle {args.name}")
    candidates = {step: checkpoint_dir(args.train_dir, step) for step in args.steps}  # every step checked first

    returns = {}
    for step, ckpt in candidates.items():
        returns[step] = evaluate(ckpt, args.task, args.eval_episodes)
        print(f"{args.task} step {step}: {summary(returns[step])}", flush=True)
    best = max(returns, key=lambda s: summary(returns[s])["mean"])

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
        "checkpoint_step": best,
        "selection": args.selection,
        "eval": {"command": eval_command, "episodes": args.eval_episodes, "returns": returns[best],
                 **summary(returns[best]), **measured},
        "rejected": [{"checkpoint_step": s, **{f"eval_{k}": v for k, v in summary(r).items()}}
                     for s, r in returns.items() if s != best],
    }
    (out / "bundle.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"kept step {best}: eval {summary(returns[best])} -> {out}")


if __name__ == "__main__":
    main()
