"""Throughput benchmark on Hopper-v5 at the configs/sd2ail_hopper.json settings, all in one run on one machine:

- env-steps/s of plain SAC (the same policy with the env reward), sd2ail with eager passes and sd2ail with its
  diffusion passes compiled, each a real `lerobot-train` run, and stable-baselines3 SAC beside them (`bench` extra);
- the FLOPs of one step, counted by torch's FlopCounterMode over a real update (every matmul forward and backward),
  the machine's matmul rate in each dtype a step uses (float32; bfloat16 for the no-grad passes on a CPU with native
  bf16) measured in the same run, and the fraction of that FLOP floor each step reaches;
- where one update's time goes (in-process breakdown, eager);
- both cores: one sd2ail run with two threads against two one-thread runs side by side.

`--cpu-float32-linear onednn` runs every lerobot-train run and in-process policy with
`--policy.cpu_float32_linear=onednn` (float32 linear layers through oneDNN); the float32 part of the floor then
counts at oneDNN's float32 linear rate at 2560 x 256 x 256, measured in the same run (an approximation: the products
below `cpu_linear.MIN_MACS` stay on MKL and the backward shapes differ; the FLOPs are counted on the default route,
where FlopCounterMode sees each product).

Prints a table and writes a JSON naming the machine and the command.

usage: python benchmarks/bench_throughput.py [--dataset-root data/hopper_expert] [--out FILE] [--device cuda]
       [--cpu-float32-linear aten|onednn]
Run it on a quiet machine: other processes on a 2-core machine slow every number here by up to 2x. With
`--device cuda` the lerobot-train runs train on the GPU (SB3, the FLOP floor and the core study are left out) and the
JSON records the GPU's name and each run's peak GPU memory.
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
from torch.utils.flop_counter import FlopCounterMode

from lerobot_sd2ail.bench import machine
from lerobot_sd2ail.cpu_linear import linear as route_linear
from lerobot_sd2ail.cpu_linear import onednn_available

REPO = Path(__file__).resolve().parent.parent
VARIANTS = {
    "plain_sac": ["--policy.reward_source=env"],
    "sd2ail": ["--policy.compile_model=false"],
    "sd2ail_compiled": ["--policy.compile_model=true"],
}
RATE = re.compile(r"sd2ail .*env_steps_per_s=([0-9.e+]+)")
LOGGED_AT = re.compile(r"sd2ail .*\benv_steps=(\d+)")
CUDA_PEAK = re.compile(r"sd2ail .*cuda_peak_mib=([0-9.e+]+)")
SB3_SCRIPT = """
import sys, time, gymnasium as gym, torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
torch.set_num_threads(1)
warmup, updates = int(sys.argv[1]), int(sys.argv[2])
class Clock(BaseCallback):
    def _on_step(self):
        if self.num_timesteps == warmup + 1:
            self.start = time.perf_counter()
        return True
clock = Clock()
model = SAC("MlpPolicy", gym.make("Hopper-v5"), learning_rate=3e-4, buffer_size=1_000_000, learning_starts=warmup,
            batch_size=256, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, ent_coef="auto",
            policy_kwargs={"net_arch": [256, 256]}, device="cpu", seed=1)
model.learn(warmup + updates, callback=clock)
print("SB3_RATE", (updates - 1) / (time.perf_counter() - clock.start))
"""


def cpu_flags() -> list[str]:
    """The CPU flags that decide which float32 / bfloat16 kernels run."""
    info = Path("/proc/cpuinfo")
    text = info.read_text() if info.is_file() else ""
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), [])
    wanted = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
    return [f for f in wanted if f in flags]


def lerobot_train(
    extra: list[str], root: Path, warmup: int, updates: int, threads: int = 1, device: str = "cpu",
    linear: str = "aten",
) -> subprocess.Popen:
    """Start one lerobot-train run at the preset's settings; its log goes to a temporary folder."""
    tmp = Path(tempfile.mkdtemp(prefix="sd2ail-bench-"))
    log_freq = updates // 4
    args = [
        str(Path(sys.executable).parent / "lerobot-train"), "--config_path=configs/sd2ail_hopper.json",
        f"--dataset.repo_id=local/{root.name}", f"--dataset.root={root}", f"--policy.warmup_steps={warmup}",
        f"--policy.log_freq={log_freq}", f"--log_freq={log_freq}", f"--steps={warmup + updates}",
        f"--policy.torch_threads={threads}", f"--policy.device={device}", "--eval_freq=0",
        f"--save_freq={10 * (warmup + updates)}", f"--output_dir={tmp}/run",
        f"--policy.cpu_float32_linear={linear}", *extra,
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    log = (tmp / "log.txt").open("w")
    proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=REPO)
    proc.log_path = tmp / "log.txt"  # type: ignore[attr-defined]
    proc.warmup = warmup  # type: ignore[attr-defined]
    return proc


def finish(proc: subprocess.Popen) -> dict:
    """Wait for a run; env-steps/s of each logged interval after the first that holds updates (the intervals up to it
    hold the random warm-up and, for compiled passes, the compilation), and peak RSS."""
    _, status, usage = os.wait4(proc.pid, 0)
    text = proc.log_path.read_text()  # type: ignore[attr-defined]
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"lerobot-train failed:\n{text[-3000:]}")
    rates = [float(m) for m in RATE.findall(text)]
    ends = [int(m) for m in LOGGED_AT.findall(text)]
    first = next(i for i, end in enumerate(ends) if end > proc.warmup) + 1  # type: ignore[attr-defined]
    seconds = [(end - start) / rate for start, end, rate in zip([0, *ends], ends, rates[:first], strict=False)]
    gpu_peaks = [float(m) for m in CUDA_PEAK.findall(text)]
    return {"env_steps_per_s": statistics.median(rates[first:]), "intervals": rates[first:],
            "first_interval": ends[first - 1] / sum(seconds),
            "peak_rss_mib": usage.ru_maxrss / 1024, "peak_gpu_mib": max(gpu_peaks) if gpu_peaks else None}


def run_sb3(warmup: int, updates: int) -> float | None:
    """stable-baselines3 SAC with the same networks, batch, buffer and update rhythm, one thread (None if absent)."""
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        return None
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", SB3_SCRIPT, str(warmup), str(updates)], capture_output=True,
                         text=True, env=env, check=True)
    return float(re.search(r"SB3_RATE ([0-9.e+]+)", out.stdout).group(1))


def gemm_gflops(threads: int, dtype: torch.dtype = torch.float32, shape: tuple[int, int, int] = (2560, 256, 256),
                seconds: float = 2.0) -> float:
    """Matmul rate in `dtype` at the diffusion passes' dominant shape (rows x hidden x hidden)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    m, k, n = shape
    a, b, out = torch.randn(m, k, dtype=dtype), torch.randn(k, n, dtype=dtype), torch.empty(m, n, dtype=dtype)
    for _ in range(5):
        torch.mm(a, b, out=out)
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        torch.mm(a, b, out=out)
        calls += 1
    torch.set_num_threads(previous)
    return 2 * m * k * n * calls / (time.perf_counter() - start) / 1e9


def onednn_linear_gflops(shape: tuple[int, int, int] = (2560, 256, 256), seconds: float = 2.0) -> float | None:
    """One thread's float32 rate of the oneDNN route (`lerobot_sd2ail.cpu_linear`) at the same shape, x W^T with W
    (out, in) as nn.Linear holds it; None where this torch has no oneDNN linear."""
    if not onednn_available():
        return None
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    m, k, n = shape
    x, w = torch.randn(m, k), torch.randn(n, k)
    for _ in range(5):
        route_linear(x, w, None, "onednn")
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        route_linear(x, w, None, "onednn")
        calls += 1
    torch.set_num_threads(previous)
    return 2 * m * k * n * calls / (time.perf_counter() - start) / 1e9


def in_process_policy(root: Path, warmup: int, **overrides):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig

    preset = json.loads((REPO / "configs/sd2ail_hopper.json").read_text())["policy"]
    settings = {k: v for k, v in preset.items() if k not in ("type", "push_to_hub", "warmup_steps", "log_freq")}
    config = SD2AILConfig(**{**settings, "warmup_steps": warmup, "expert_episodes": [0], "compile_model": False,
                             "log_freq": 0, **overrides})
    policy = make_policy(config, ds_meta=LeRobotDatasetMetadata(f"local/{root.name}", root=root))
    return policy, config.get_optimizer_preset().build(policy.get_optim_params())


def one_step(policy, optimizer) -> None:
    """What lerobot-train does per step: forward, backward, optimizer step, the policy's update."""
    loss, _ = policy.forward({})
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    policy.update()


class DtypeFlopCounter(FlopCounterMode):
    """FlopCounterMode that also sums each counted op's FLOPs by the dtype of its first tensor input (float32;
    bfloat16 under autocast). Overrides FlopCounterMode's private `_count_flops`: `count_flops` checks that the sum
    by dtype equals the total, so a torch whose counter no longer calls it fails loudly."""

    def __init__(self) -> None:
        super().__init__(display=False)
        self.by_dtype: dict[str, int] = defaultdict(int)

    def _count_flops(self, func_packet, out, args, kwargs):
        if func_packet in self.flop_registry:
            first = next(a for a in args if isinstance(a, torch.Tensor))
            flops = self.flop_registry[func_packet](*args, **kwargs, out_val=out)
            self.by_dtype[str(first.dtype).removeprefix("torch.")] += flops
        return super()._count_flops(func_packet, out, args, kwargs)


def count_flops(root: Path, warmup: int, **overrides) -> dict[str, float]:
    """FLOPs of one update once pseudo-experts exist, by dtype, counted by FlopCounterMode (matmuls, forward and
    backward) on the default linear route, whose products it sees."""
    policy, optimizer = in_process_policy(root, warmup, **{**overrides, "cpu_float32_linear": "aten"})
    for _ in range(warmup + 20):
        one_step(policy, optimizer)
    counter = DtypeFlopCounter()
    with counter:
        one_step(policy, optimizer)
    assert sum(counter.by_dtype.values()) == counter.get_total_flops()
    return {dtype: float(flops) for dtype, flops in counter.by_dtype.items()}


def floor_seconds(flops: dict[str, float], rates: dict[str, float]) -> float:
    """Time the counted FLOPs take at the measured matmul rate of their dtype (GFLOP/s)."""
    return sum(n / (rates[dtype] * 1e9) for dtype, n in flops.items())


def breakdown(root: Path, warmup: int, updates: int, **overrides) -> dict[str, float]:
    """ms per step of each part of an update, timed in-process with the policy's own methods (eager passes)."""
    import lerobot_sd2ail.learner as learner

    policy, optimizer = in_process_policy(root, warmup, **overrides)
    totals: dict[str, float] = defaultdict(float)

    def timed_method(owner: object, name: str, label: str) -> None:
        inner = getattr(owner, name)

        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            out = inner(*args, **kwargs)
            totals[label] += time.perf_counter() - start
            return out

        setattr(owner, name, wrapper)

    for _ in range(warmup + 20):
        one_step(policy, optimizer)
    timed_method(policy.online_run, "collect", "env step + actor")
    timed_method(policy.sac, "critic_loss", "critic loss")
    timed_method(policy.sac, "actor_and_temperature_loss", "actor + temperature loss")
    if policy.discriminator is not None:
        timed_method(policy.learner, "discriminator_loss", "discriminator loss (incl. PEDR sampling)")
        timed_method(policy.discriminator, "confidence", "all-T confidence passes (reward and filter)")
        timed_method(learner, "synthesize", "pseudo-expert synthesis (incl. filter)")
    start = time.perf_counter()
    for _ in range(updates):
        one_step(policy, optimizer)
    totals["whole step"] = time.perf_counter() - start
    return {label: seconds / updates * 1e3 for label, seconds in totals.items()}


def cores(root: Path, warmup: int, updates: int, linear: str) -> dict[str, float]:
    """Compiled sd2ail: one run with two threads, then two one-thread runs at once (aggregate env-steps/s)."""
    two_threads = finish(lerobot_train(VARIANTS["sd2ail_compiled"], root, warmup, updates, threads=2, linear=linear))
    pair = [lerobot_train(VARIANTS["sd2ail_compiled"], root, warmup, updates, linear=linear) for _ in range(2)]
    side_by_side = [finish(p)["env_steps_per_s"] for p in pair]
    return {"one_run_two_threads": two_threads["env_steps_per_s"], "two_runs_one_thread_each": side_by_side,
            "two_runs_aggregate": sum(side_by_side)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset-root", type=Path, default=Path("data/hopper_expert"))
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--sac-updates", type=int, default=3000)
    parser.add_argument("--sd2ail-updates", type=int, default=2000)
    parser.add_argument("--no-cores", action="store_true", help="skip the two-core comparison")
    parser.add_argument("--device", default="cpu", help="--policy.device of the lerobot-train runs (cpu or cuda)")
    parser.add_argument("--cpu-float32-linear", choices=("aten", "onednn"), default="aten",
                        help="--policy.cpu_float32_linear of every run (float32 linear layers on the CPU)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/throughput/throughput.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    root = args.dataset_root.resolve()
    if args.cpu_float32_linear == "onednn" and (args.device != "cpu" or not onednn_available()):
        sys.exit("--cpu-float32-linear onednn: " + ("CPU runs only" if args.device != "cpu" else
                                                    "this torch build has no oneDNN linear"))
    if args.device != "cpu":
        return gpu_main(args, root)
    linear = args.cpu_float32_linear
    sgemm_before, onednn_before = gemm_gflops(1), onednn_linear_gflops()
    sb3_before = run_sb3(args.warmup, args.sac_updates)
    results = {}
    for name, extra in VARIANTS.items():
        updates = args.sac_updates if name == "plain_sac" else args.sd2ail_updates
        results[name] = finish(lerobot_train(extra, root, args.warmup, updates, linear=linear))
        print(f"{name}: {results[name]['env_steps_per_s']:.1f} env-steps/s through lerobot-train")
    sb3_after = run_sb3(args.warmup, args.sac_updates)
    sgemm = statistics.mean([sgemm_before, gemm_gflops(1)])
    onednn = statistics.mean([onednn_before, onednn_linear_gflops()]) if onednn_before else None
    flops = {"sd2ail": count_flops(root, 300), "plain_sac": count_flops(root, 300, reward_source="env")}
    # float32 at the rate of the route the runs take; each other dtype a step runs (e.g. bfloat16 passes on a CPU
    # with native bf16) at its own matmul rate
    rates = {"float32": onednn if linear == "onednn" else sgemm}
    for dtype in {d for counted in flops.values() for d in counted} - set(rates):
        rates[dtype] = gemm_gflops(1, getattr(torch, dtype))
    parts = {"sd2ail": breakdown(root, 300, 200, cpu_float32_linear=linear),
             "plain_sac": breakdown(root, 300, 500, reward_source="env", cpu_float32_linear=linear)}
    for name, r in results.items():
        kind = "plain_sac" if name == "plain_sac" else "sd2ail"
        r["gflop_per_step"] = sum(flops[kind].values()) / 1e9
        r["gflop_per_step_by_dtype"] = {dtype: n / 1e9 for dtype, n in flops[kind].items()}
        r["flop_floor_fraction"] = floor_seconds(flops[kind], rates) * r["env_steps_per_s"]  # floor / step time
        r["breakdown_ms"] = parts[kind] if name != "sd2ail_compiled" else None
    sb3 = [r for r in (sb3_before, sb3_after) if r is not None]
    plain = results["plain_sac"]["env_steps_per_s"]
    best = max(results["sd2ail"]["env_steps_per_s"], results["sd2ail_compiled"]["env_steps_per_s"])
    report = {
        "task": "Hopper-v5",
        "settings": "configs/sd2ail_hopper.json (paper settings), one torch thread, batch_size=1, num_workers=0",
        "cpu_float32_linear": linear,
        "dataset_root": os.path.relpath(root, REPO),
        "warmup_steps": args.warmup,
        "sgemm_gflops_one_thread": sgemm,
        "sgemm_gflops_two_threads": gemm_gflops(2),
        "onednn_float32_linear_gflops_one_thread": onednn,
        "bf16_gemm_gflops_one_thread": rates.get("bfloat16"),
        "sb3_sac_env_steps_per_s": sb3,
        "variants": results,
        "sd2ail_over_plain_sac": best / plain,
        "plain_sac_over_sb3": plain / statistics.mean(sb3) if sb3 else None,
        "cores": None if args.no_cores else cores(root, args.warmup, args.sd2ail_updates, linear),
        "command": " ".join(["python", *sys.argv]),
        "machine": {**machine(), "cpu_flags": cpu_flags(), "cores": os.cpu_count()},
        "date": time.strftime("%Y-%m-%d"),
    }
    print_table(report)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


def gpu_main(args: argparse.Namespace, root: Path) -> None:
    """The lerobot-train runs on the GPU: env-steps/s and peak GPU memory, the GPU named."""
    results = {}
    for name, extra in VARIANTS.items():
        updates = args.sac_updates if name == "plain_sac" else args.sd2ail_updates
        results[name] = finish(lerobot_train(extra, root, args.warmup, updates, device=args.device))
        r = results[name]
        print(f"{name}: {r['env_steps_per_s']:.1f} env-steps/s, peak GPU memory {r['peak_gpu_mib']:.0f} MiB")
    best = max(results["sd2ail"]["env_steps_per_s"], results["sd2ail_compiled"]["env_steps_per_s"])
    report = {
        "task": "Hopper-v5",
        "settings": f"configs/sd2ail_hopper.json (paper settings), --policy.device={args.device}",
        "dataset_root": os.path.relpath(root, REPO),
        "warmup_steps": args.warmup,
        "variants": results,
        "sd2ail_over_plain_sac": best / results["plain_sac"]["env_steps_per_s"],
        "sd2ail_450k_steps_minutes": 450_000 / best / 60,
        "command": " ".join(["python", *sys.argv]),
        "machine": {**machine(), "cpu_flags": cpu_flags(), "cores": os.cpu_count(),
                    "gpu": torch.cuda.get_device_name(torch.device(args.device))},
        "date": time.strftime("%Y-%m-%d"),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"sd2ail / plain SAC: {report['sd2ail_over_plain_sac']:.2f}x; a 450k-step run: "
          f"{report['sd2ail_450k_steps_minutes']:.0f} min; wrote {args.out}")


def print_table(report: dict) -> None:
    m = report["machine"]
    bf16 = report["bf16_gemm_gflops_one_thread"]
    onednn = report.get("onednn_float32_linear_gflops_one_thread")
    print(f"\n{m['cpu']} ({', '.join(m['cpu_flags'])}), torch {m['torch']}, sgemm "
          f"{report['sgemm_gflops_one_thread']:.1f} GFLOP/s on one thread"
          + (f", oneDNN float32 linear {onednn:.1f}" if onednn else "") + (f", bf16 gemm {bf16:.1f}" if bf16 else "")
          + f"; float32 linear layers: {report.get('cpu_float32_linear', 'aten')}")
    print(f"{'run':<18} {'env-steps/s':>12} {'GFLOP/step':>11} {'of FLOP floor':>14}")
    for name, r in report["variants"].items():
        floor = r["flop_floor_fraction"]
        print(f"{name:<18} {r['env_steps_per_s']:>12.1f} {r['gflop_per_step']:>11.2f} {floor:>13.0%}")
    for rate in report["sb3_sac_env_steps_per_s"]:
        print(f"{'SB3 SAC':<18} {rate:>12.1f}")
    print(f"sd2ail / plain SAC: {report['sd2ail_over_plain_sac']:.2f}x; plain SAC / SB3: "
          f"{report['plain_sac_over_sb3'] or float('nan'):.2f}x")
    for name, r in report["variants"].items():
        for label, ms in (r["breakdown_ms"] or {}).items():
            print(f"    {name:<10} {label:<44} {ms:7.2f} ms")
    if report["cores"]:
        c = report["cores"]
        print(f"both cores: one run, two threads {c['one_run_two_threads']:.1f}; two one-thread runs "
              f"{c['two_runs_aggregate']:.1f} env-steps/s in all")


if __name__ == "__main__":
    main()
