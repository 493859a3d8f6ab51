"""The README's quick start as written: lerobot-train of configs/sd2ail_quick.json, then lerobot-eval of its last
checkpoint. Keeps both logs and writes a JSON of the evaluations, the wall times, the commands, the CPU and the date.

Run from the repository root (the preset's dataset path is relative). The outputs go to a temporary folder, which the
kept logs name `outputs/` as the README's commands do.

usage: python benchmarks/quick_start.py --out benchmarks/results/quick_start
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bundle_expert import measured_on

from lerobot_sd2ail.bench_report import parse_log

PRESET = "configs/sd2ail_quick.json"
EVAL_ARGS = ["--env.type=mujoco", "--env.task=Hopper-v5", "--eval.n_episodes=5", "--eval.batch_size=5",
             "--policy.device=cpu"]
ENV_KEYS = ("MUJOCO_GL", "OMP_NUM_THREADS", "HF_HUB_OFFLINE")  # what the process environment set for the runs
_EVAL_RETURN = re.compile(r"'avg_sum_reward': ([-+0-9.eE]+)")
_PROGRESS = re.compile(r"^([^\n:|]{1,80}):\s+\d+%\|")  # tqdm's "Training:  42%|####  | 2520/6000 ..."


def compact(log: str) -> str:
    """`log` with each progress bar at its last state: a bar's line followed by another of the same bar is left out."""
    lines = [line.rsplit("\r", 1)[-1] for line in log.split("\n")]
    bars = [m.group(1) if (m := _PROGRESS.match(line)) else None for line in lines]
    kept = zip(lines, bars, [*bars[1:], None], strict=True)
    return "\n".join(line for line, bar, after in kept if bar is None or bar != after)


def timed(argv: list[str], log: Path, tmp: Path) -> float:
    """Run `argv` with its output in `log`; its wall time in seconds (a failure ends the script with its log). The
    log keeps each progress bar's last state, names the temporary folder `tmp` as `outputs` (the README's) and the
    Python environment as `<venv>`."""
    start = time.perf_counter()
    with log.open("w") as out:
        code = subprocess.run(argv, stdout=out, stderr=subprocess.STDOUT).returncode
    seconds = time.perf_counter() - start
    log.write_text(compact(log.read_text(errors="replace").replace(str(tmp), "outputs").replace(sys.prefix, "<venv>")))
    if code != 0:
        sys.exit(f"{shlex.join(argv)} exited {code}; see {log}")
    return seconds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="folder for the logs and quick_start.json (must not exist)")
    args = p.parse_args()
    if args.out.exists():
        p.error(f"{args.out} already exists; choose a new --out")
    if not Path(PRESET).is_file():
        p.error(f"{PRESET} not found: run from the repository root")
    bin_dir = Path(sys.executable).parent
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="sd2ail-quick-") as tmp:
        args.out.mkdir(parents=True)
        train = [str(bin_dir / "lerobot-train"), f"--config_path={PRESET}", f"--output_dir={Path(tmp) / 'quick'}"]
        train_s = timed(train, args.out / "train.log", Path(tmp))
        checkpoint = Path(tmp) / "quick" / "checkpoints" / "last" / "pretrained_model"
        evaluate = [str(bin_dir / "lerobot-eval"), f"--policy.path={checkpoint}", *EVAL_ARGS,
                    f"--output_dir={Path(tmp) / 'quick_eval'}"]
        eval_s = timed(evaluate, args.out / "eval.log", Path(tmp))
    evals, _ = parse_log((args.out / "train.log").read_text(errors="replace"))
    returns = _EVAL_RETURN.findall((args.out / "eval.log").read_text(errors="replace"))
    record = {
        "train": {"command": f"lerobot-train --config_path={PRESET} --output_dir=outputs/quick", "wall_s": train_s,
                  "evals": [{"step": e["step"], "return": e["return"], "episode_returns": e["episode_returns"]}
                            for e in evals]},
        "eval": {"command": shlex.join(["lerobot-eval", "--policy.path=outputs/quick/checkpoints/last/pretrained_model",
                                        *EVAL_ARGS, "--output_dir=outputs/quick_eval"]),
                 "wall_s": eval_s, "return": float(returns[-1]) if returns else None},
        "environment": {key: os.environ.get(key) for key in ENV_KEYS},
        "load_average_at_start": load,  # other work on the cores lengthens the wall times, not the returns
        "script": shlex.join(["python", *sys.argv]), **measured_on(),
    }
    (args.out / "quick_start.json").write_text(json.dumps(record, indent=2) + "\n")
    steps = ", ".join(f"{e['step']}: {e['return']:.1f}" for e in evals)
    print(f"| {record['machine']['cpu']} | {record['date']} | {train_s / 60:.1f} min | {steps} | "
          f"lerobot-eval {record['eval']['return']} ({eval_s:.0f} s) |")


if __name__ == "__main__":
    main()
