"""Throughput benchmark: env-steps/s and peak RSS of sd2ail (paper settings) and of the same policy as plain SAC
(reward from the env, no discriminator), each a real `lerobot-train` run on Hopper-v5, plus an in-process breakdown
of where one step's time goes. Prints a table and writes a JSON.

usage: python benchmarks/bench_throughput.py [--dataset-root data/hopper_expert] [--out FILE]
Run it on a quiet machine: other processes on these 2 vCPUs slow every number here by up to 2x.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch

from lerobot_sd2ail.bench import machine

VARIANTS = {"plain_sac": ["--policy.reward_source=env"], "sd2ail": []}
RATE = re.compile(r"sd2ail .*env_steps_per_s=([0-9.e+]+)")
LOOP = re.compile(r"updt_s:([0-9.]+) data_s:([0-9.]+)")


def run_lerobot_train(extra: list[str], root: Path, warmup: int, updates: int, log_freq: int) -> dict:
    """One lerobot-train run; env-steps/s from the policy's log lines after warm-up, peak RSS from wait4."""
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            str(Path(sys.executable).parent / "lerobot-train"), "--config_path=configs/sd2ail_hopper.json",
            f"--dataset.repo_id=local/{root.name}", f"--dataset.root={root}", f"--policy.warmup_steps={warmup}",
            f"--policy.log_freq={log_freq}", f"--log_freq={log_freq}", f"--steps={warmup + updates}",
            "--eval_freq=0", f"--save_freq={10 * (warmup + updates)}", f"--output_dir={tmp}/run", *extra,
        ]
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        log_path = Path(tmp) / "log.txt"
        with log_path.open("w") as log:
            proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env)
            _, status, usage = os.wait4(proc.pid, 0)
        text = log_path.read_text()
        if os.waitstatus_to_exitcode(status) != 0:
            raise RuntimeError(f"lerobot-train failed:\n{text[-3000:]}")
    rates = [float(m) for m in RATE.findall(text)][1:]  # the first interval includes the random warm-up
    loop = LOOP.findall(text)
    return {
        "env_steps_per_s": statistics.median(rates),
        "intervals": rates,
        "lerobot_updt_s": float(loop[-1][0]) if loop else None,
        "lerobot_data_s": float(loop[-1][1]) if loop else None,
        "peak_rss_mib": usage.ru_maxrss / 1024,
    }


def breakdown(extra: list[str], root: Path, warmup: int, updates: int) -> dict[str, float]:
    """ms per step of each part of an update, timed in-process with the policy's own methods."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    import lerobot_sd2ail.modeling_sd2ail as modeling
    from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig

    overrides = {"reward_source": "env"} if "--policy.reward_source=env" in extra else {}
    config = SD2AILConfig(device="cpu", warmup_steps=warmup, expert_episodes=[0], **overrides)
    policy = make_policy(config, ds_meta=LeRobotDatasetMetadata(f"local/{root.name}", root=root))
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    totals: dict[str, float] = defaultdict(float)

    def timed_method(owner: object, name: str, label: str) -> None:
        inner = getattr(owner, name)

        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            out = inner(*args, **kwargs)
            totals[label] += time.perf_counter() - start
            return out

        setattr(owner, name, wrapper)

    def step(record: bool) -> None:
        marks = [time.perf_counter()]
        loss, _ = policy.forward({})
        marks.append(time.perf_counter())
        optimizer.zero_grad()
        loss.backward()
        marks.append(time.perf_counter())
        optimizer.step()
        marks.append(time.perf_counter())
        policy.update()
        marks.append(time.perf_counter())
        if record:
            for label, a, b in zip(("forward", "backward", "optimizer", "update"), marks, marks[1:], strict=False):
                totals[label] += b - a

    for _ in range(warmup + 20):
        step(record=False)
    totals.clear()
    timed_method(policy, "_collect", "forward: env step + actor")
    timed_method(policy.sac, "critic_loss", "forward: critic loss")
    timed_method(policy.sac, "actor_and_temperature_loss", "forward: actor + temperature loss")
    if policy.discriminator is not None:
        timed_method(policy, "_discriminator_loss", "forward: discriminator loss (incl. PEDR sampling)")
        timed_method(policy.discriminator, "confidence", "all-T confidence passes (reward; filter in update)")
        timed_method(modeling, "synthesize", "update: pseudo-expert synthesis + filter")
    for _ in range(updates):
        step(record=True)
    return {label: seconds / updates * 1e3 for label, seconds in totals.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset-root", type=Path, default=Path("data/hopper_expert"))
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--sac-updates", type=int, default=3000)
    parser.add_argument("--sd2ail-updates", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/throughput.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    root = args.dataset_root.resolve()
    results = {}
    for name, extra in VARIANTS.items():
        updates = args.sac_updates if name == "plain_sac" else args.sd2ail_updates
        log_freq = updates // 4
        results[name] = run_lerobot_train(extra, root, args.warmup, updates, log_freq)
        results[name]["breakdown_ms"] = breakdown(extra, root, min(args.warmup, 500), min(updates, 300))
        r = results[name]
        rate, rss = r["env_steps_per_s"], r["peak_rss_mib"]
        print(f"{name}: {rate:.1f} env-steps/s through lerobot-train, peak RSS {rss:.0f} MiB")
        for label, ms in r["breakdown_ms"].items():
            print(f"    {label:<52} {ms:7.2f} ms")
    ratio = results["sd2ail"]["env_steps_per_s"] / results["plain_sac"]["env_steps_per_s"]
    print(f"sd2ail / plain SAC throughput: {ratio:.2f}x")
    report = {
        "task": "Hopper-v5",
        "settings": "configs/sd2ail_hopper.json (paper settings), one torch thread, batch_size=1, num_workers=0",
        "dataset_root": str(args.dataset_root),
        "warmup_steps": args.warmup,
        "variants": results,
        "sd2ail_over_plain_sac": ratio,
        "command": " ".join(["python", *sys.argv]),
        "machine": machine(),
        "at": time.strftime("%Y-%m-%d %H:%M:%S %z"),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
