"""`--policy.cpu_float32_linear`: ms per update with torch's float32 products (`aten`) against oneDNN's (`onednn`),
side by side in one process on one thread, for plain SAC, SD2AIL with eager passes and SD2AIL with compiled passes
(Hopper-v5, configs/sd2ail_hopper.json settings).

For each of the three, two policies with the same weights, one per route, take turns: `--rounds` rounds of a fixed
number of updates each (100 for plain SAC, 10 for SD2AIL), the route that goes first alternating between rounds, so
a slower or faster stretch of the machine falls on both. Reports the median ms per update
of each route and the median of the per-round ratios. Prints a table and writes a JSON naming the machine and the
command. Run it on a quiet machine.

usage: python benchmarks/bench_linear_route.py [--out FILE] [--rounds 12] [--dataset-root data/hopper_expert]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from bench_throughput import cpu_flags, in_process_policy, one_step

from lerobot_sd2ail.bench import machine
from lerobot_sd2ail.cpu_linear import onednn_available

CASES = {  # name: (policy overrides, updates per round)
    "plain_sac": ({"reward_source": "env"}, 100),
    "sd2ail": ({"compile_model": False}, 10),
    "sd2ail_compiled": ({"compile_model": True}, 10),
}
WARMUP = 300


def paired(root: Path, overrides: dict, steps: int, rounds: int) -> dict:
    """Median ms per update of each route, taking turns, and the median per-round ratio aten / onednn."""
    policies = {}
    for route in ("aten", "onednn"):
        torch.manual_seed(0)
        policy, optimizer = in_process_policy(root, WARMUP, cpu_float32_linear=route, **overrides)
        for _ in range(WARMUP + 30):  # the warm-up, then the first updates (and any compilation)
            one_step(policy, optimizer)
        policies[route] = (policy, optimizer)
    ms: dict[str, list[float]] = {route: [] for route in policies}
    for index in range(rounds):
        for route in (("aten", "onednn") if index % 2 == 0 else ("onednn", "aten")):
            policy, optimizer = policies[route]
            start = time.perf_counter()
            for _ in range(steps):
                one_step(policy, optimizer)
            ms[route].append((time.perf_counter() - start) / steps * 1e3)
    ratios = [a / o for a, o in zip(ms["aten"], ms["onednn"], strict=True)]
    return {"ms_per_update": {route: statistics.median(v) for route, v in ms.items()}, "rounds_ms": ms,
            "aten_over_onednn": statistics.median(ratios), "updates_per_round": steps}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset-root", type=Path, default=Path("data/hopper_expert"))
    parser.add_argument("--rounds", type=int, default=12)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/throughput/linear_route.json"))
    args = parser.parse_args()
    if not onednn_available():
        sys.exit("this torch build has no oneDNN linear: nothing to compare")
    torch.set_num_threads(1)
    root = args.dataset_root.resolve()
    results = {}
    for name, (overrides, steps) in CASES.items():
        results[name] = paired(root, overrides, steps, args.rounds)
        r = results[name]
        print(f"{name}: aten {r['ms_per_update']['aten']:.1f} ms, onednn {r['ms_per_update']['onednn']:.1f} ms "
              f"per update ({r['aten_over_onednn']:.2f}x)", flush=True)
    report = {"task": "Hopper-v5", "settings": "configs/sd2ail_hopper.json, one torch thread, in-process updates",
              "warmup_steps": WARMUP, "rounds": args.rounds, "cases": results,
              "command": " ".join(["python", *sys.argv]),
              "machine": {**machine(), "cpu_flags": cpu_flags()}, "date": time.strftime("%Y-%m-%d")}
    print(f"\n{report['machine']['cpu']} ({', '.join(report['machine']['cpu_flags'])}), torch "
          f"{report['machine']['torch']}, one thread")
    print(f"{'case':<16} {'aten ms':>9} {'onednn ms':>10} {'aten / onednn':>14}")
    for name, r in results.items():
        print(f"{name:<16} {r['ms_per_update']['aten']:>9.1f} {r['ms_per_update']['onednn']:>10.1f} "
              f"{r['aten_over_onednn']:>13.2f}x")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
