"""Bundle a plain-SAC expert into ``data/``: evaluate candidate checkpoints, keep the best, record its demonstrations.

Each candidate (a ``benchmarks/train_expert.sh`` checkpoint step) gets a 10-episode ``lerobot-eval`` (seed 1000); the
one with the highest mean return is copied to ``data/experts/<name>`` (``train_config.json`` left out), described in
``expert.json`` and replayed for 16 deterministic episodes with ``lerobot-sd2ail record`` into ``data/<name>_expert``.

usage: python benchmarks/bundle_expert.py --task Ant-v5 --name ant --train-dir outputs/experts/ant \
           --steps 950000 1000000 --selection "why these candidates"
(``--data``, ``--eval-episodes`` and ``--demo-episodes`` exist for the test; the defaults are the bundling protocol.)
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import tempfile
from datetime import date
from pathlib import Path

from lerobot_sd2ail.bench import machine
from lerobot_sd2ail.datasets import read_sd2ail_metadata

DATA = Path(__file__).resolve().parent.parent / "data"
EVAL_EPISODES, EVAL_SEED, DEMO_EPISODES = 10, 1000, 16


def eval_args(policy: str, task: str, episodes: int) -> list[str]:
    """The ``lerobot-eval`` arguments of the bundling protocol."""
    return [f"--policy.path={policy}", "--env.type=mujoco", f"--env.task={task}", f"--eval.n_episodes={episodes}",
            f"--eval.batch_size={episodes}", "--policy.device=cpu", f"--seed={EVAL_SEED}"]


def evaluate(policy_dir: Path, task: str, episodes: int) -> list[float]:
    """Per-episode returns of an ``episodes``-episode ``lerobot-eval`` of ``policy_dir``."""
    with tempfile.TemporaryDirectory() as out:
        subprocess.run(["lerobot-eval", *eval_args(str(policy_dir), task, episodes), f"--output_dir={out}/eval"],
                       check=True)
        info = json.loads((Path(out) / "eval" / "eval_info.json").read_text())
    return [float(r) for t in info["per_task"] for r in t["metrics"]["sum_rewards"]]


def summary(returns: list[float]) -> dict[str, float]:
    """Mean and (population) std of episode returns."""
    return {"mean": statistics.fmean(returns), "std": statistics.pstdev(returns)}


def checkpoint_dir(train_dir: Path, step: int) -> Path:
    """The pretrained_model folder of checkpoint `step` (lerobot pads step folder names to the run's digit count)."""
    found = [d for d in (train_dir / "checkpoints").iterdir() if d.name.isdigit() and int(d.name) == step]
    if not found:
        raise SystemExit(f"no checkpoint for step {step} in {train_dir / 'checkpoints'}")
    return found[0] / "pretrained_model"


def measured_on() -> dict:
    """The CPU and date of an evaluation: other kernels change the last digits of a rollout, and then its course."""
    return {"machine": machine(), "date": date.today().isoformat()}


def candidate_arguments(description: str | None, name_help: str, record: str,
                        runs: bool = False) -> argparse.ArgumentParser:
    """The parser of a bundling script: the task, the bundle's name and the candidate checkpoints of one run (`runs`:
    of several, each `--train-dir` followed by its `--steps`)."""
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help="Gymnasium id, e.g. Hopper-v5")
    p.add_argument("--name", required=True, help=f"short name: {name_help}")
    each = {"action": "append"} if runs else {}
    again = " (repeat it for another run, each with its --steps)" if runs else ""
    p.add_argument("--train-dir", type=Path, required=True, **each,
                   help=f"the lerobot-train output directory of the run{again}")
    p.add_argument("--steps", type=int, nargs="+", required=True, help="candidate checkpoint steps", **each)
    p.add_argument("--selection", required=True, help=f"why these candidates (stored in {record})")
    return p


def copy_checkpoint(source: Path, out: Path) -> None:
    """The checkpoint's files into a new folder `out`, without train_config.json (it holds the run's machine paths)
    and with config.json's pretrained_path cleared; the copies get the umask's mode, not lerobot's private 0600."""
    out.mkdir(parents=True)
    for f in source.iterdir():
        if f.name != "train_config.json":
            shutil.copyfile(f, out / f.name)
    config = json.loads((out / "config.json").read_text())
    config["pretrained_path"] = None
    (out / "config.json").write_text(json.dumps(config, indent=4) + "\n")


def main() -> None:
    p = candidate_arguments(__doc__, "data/experts/<name>, data/<name>_expert", "expert.json")
    p.add_argument("--training-note", default="", help="how training went, e.g. 'stopped and resumed by SIGTERM'")
    p.add_argument("--data", type=Path, default=DATA, help="output folder (default: the repository's data/)")
    p.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES)
    p.add_argument("--demo-episodes", type=int, default=DEMO_EPISODES)
    args = p.parse_args()
    data = args.data.resolve()
    for out in (data / "experts" / args.name, data / f"{args.name}_expert"):
        if out.exists():
            p.error(f"{out} already exists; remove it (git rm -r) to re-bundle {args.name}")

    candidates: dict[int, tuple[Path, list[float]]] = {}
    for step in args.steps:
        ckpt = checkpoint_dir(args.train_dir, step)
        candidates[step] = (ckpt, evaluate(ckpt, args.task, args.eval_episodes))
        print(f"{args.task} step {step}: {summary(candidates[step][1])}", flush=True)
    best = max(candidates, key=lambda s: statistics.fmean(candidates[s][1]))
    ckpt, returns = candidates[best]
    train_cfg = json.loads((ckpt / "train_config.json").read_text())

    expert_dir = data / "experts" / args.name
    copy_checkpoint(ckpt, expert_dir)

    rel_expert, dataset = f"{data.name}/experts/{args.name}", f"{data.name}/{args.name}_expert"
    note = f", {args.training_note}" if args.training_note else ""
    record = [
        "lerobot-sd2ail", "record", "--policy.path", rel_expert, "--task", args.task,
        "--episodes", str(args.demo_episodes),
        "--seed", "0", "--deterministic", "--repo-id", f"local/{args.name}_expert", "--root", dataset,
    ]
    meta = {
        "task": args.task,
        "algorithm": "SAC with this package's policy, --policy.reward_source=env (plain SAC, no discriminator)",
        "command": f"benchmarks/train_expert.sh {args.task} <random-policy dataset of {args.task}> <out>  "
        f"(seed {train_cfg['seed']}, {train_cfg['steps']:,}-step schedule{note})",
        "checkpoint_step": best,
        "selection": args.selection,
        "eval": {
            "command": " ".join(["lerobot-eval", *eval_args(rel_expert, args.task, args.eval_episodes)]),
            "episodes": args.eval_episodes,
            "returns": returns,
            **summary(returns),
            **measured_on(),
        },
        "rejected": [
            {"checkpoint_step": s, **{f"eval_{k}": v for k, v in summary(r).items()}}
            for s, (_, r) in candidates.items()
            if s != best
        ],
        "demonstrations": {"dataset": dataset, "command": " ".join(record)},
    }
    (expert_dir / "expert.json").write_text(json.dumps(meta, indent=2) + "\n")
    subprocess.run(record, check=True, cwd=data.parent)
    demo = read_sd2ail_metadata(data.parent / dataset)["episode_returns"]
    print(f"kept step {best}: eval {summary(returns)}; demonstrations {summary(demo)} "
          f"(min {min(demo):.1f}, max {max(demo):.1f})")


if __name__ == "__main__":
    main()
