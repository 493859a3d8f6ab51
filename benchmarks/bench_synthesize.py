"""Synthesis benchmark: admitted pseudo-expert samples per minute of `lerobot-sd2ail synthesize` on Hopper-v5 at the
default discriminator width (256), one torch thread.

The reverse chains start as the checkpoint was trained to (its `synthesis_start`): from N(0, I), or from the frames
of --expert-dataset (episodes --expert-episodes, default all) noised to step T.

Unless --policy.path names a checkpoint, a short real SD2AIL run makes one (lerobot-train with
configs/sd2ail_hopper.json on episode 0 of data/hopper_expert, kept in outputs/bench_synthesize/ and reused). Then:
1. in-process, per candidate batch size, over a fixed candidate budget: the sampling + D > tau filter rate;
2. the end-to-end `lerobot-sd2ail synthesize` command (start-up, sampling, writing the LeRobotDataset), timed.
Prints a table and writes a JSON.

usage: python benchmarks/bench_synthesize.py [--policy.path DIR] [--expert-dataset ROOT [--expert-episodes N ...]]
       [--candidates 200000] [--num-samples 20000] [--out FILE]
Run it on a quiet machine: other processes on the same cores slow every number by up to 2x.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from lerobot_sd2ail.bench import machine, relative
from lerobot_sd2ail.checkpoint_extras import read_summary

BIN = Path(sys.executable).parent
RUN_DIR = Path("outputs/bench_synthesize/hopper_expert_run")
TRAIN = ["--config_path=configs/sd2ail_hopper.json", "--dataset.repo_id=local/hopper_expert",
         "--dataset.root=data/hopper_expert", "--dataset.episodes=[0]", "--policy.warmup_steps=1000", "--steps=3000",
         "--eval_freq=0", "--save_freq=3000", "--policy.log_freq=1000", "--log_freq=1000"]
MAX_CANDIDATES = 50_000_000  # the end-to-end command's cap (about an hour on one core); its sample count keeps it short
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def checkpoint(path: Path | None) -> Path:
    """The checkpoint to sample from: the one given, or a short real SD2AIL run's last checkpoint (made once)."""
    if path is not None:
        return path
    last = RUN_DIR / "checkpoints" / "last" / "pretrained_model"
    if not last.is_dir():
        print(f"training a default-width SD2AIL checkpoint into {RUN_DIR} (once) ...", flush=True)
        out = subprocess.run([str(BIN / "lerobot-train"), *TRAIN, f"--output_dir={RUN_DIR}"], env=ENV,
                             capture_output=True, text=True)
        if out.returncode != 0:
            raise RuntimeError(out.stdout[-2000:] + out.stderr[-3000:])
    return last


def start_frames(path: Path, dataset: Path | None, episodes: list[int] | None) -> torch.Tensor | None:
    """Model-space expert frames the chains start from (noised to step T), or None for N(0, I): as the checkpoint's
    `synthesis_start`, and as `lerobot-sd2ail synthesize` reads them."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_sd2ail.datasets import validate_expert_dataset
    from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy

    config = PreTrainedConfig.from_pretrained(path)
    if config.synthesis_start == "noise":
        if dataset is not None:
            sys.exit(f"{path} samples from N(0, I) (synthesis_start=noise): drop --expert-dataset")
        return None
    if dataset is None:
        sys.exit(f"{path} was trained with synthesis_start=experts: pass --expert-dataset ROOT (the frames to noise)")
    arrays = validate_expert_dataset(dataset, config.env_task, config.env_task_kwargs, episodes)
    return SD2AILPolicy.from_pretrained(path).model_input(arrays.observations, arrays.actions)


def sampling_rate(path: Path, batch_size: int, candidates: int, precision: str | None,
                  frames: torch.Tensor | None) -> dict[str, float]:
    """Candidates and admitted samples per minute of the synthesis loop (reverse diffusion + all-T D + D > tau) over
    a fixed candidate budget: the admission rate of a checkpoint can be far below 1 %, so a fixed number of admitted
    samples would make the run time unbounded."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy
    from lerobot_sd2ail.process import tune_allocator
    from lerobot_sd2ail.pseudo_experts import synthesize

    config = PreTrainedConfig.from_pretrained(path)
    if precision is not None:
        config.disc_inference_precision = precision
    policy = SD2AILPolicy.from_pretrained(path, config=config)
    tau = read_summary(path)["tau"]
    tune_allocator()  # as `lerobot-sd2ail synthesize` does
    torch.manual_seed(0)
    start = "noise" if frames is None else "experts"

    def draw() -> int:
        return int(synthesize(policy.discriminator, batch_size, None, tau, start, frames).admitted.sum())

    draw()  # warm-up
    batches = -(-candidates // batch_size)
    begin = time.perf_counter()
    admitted = sum(draw() for _ in range(batches))
    seconds = time.perf_counter() - begin
    drawn = batches * batch_size
    return {"batch_size": batch_size, "precision": precision or config.disc_inference_precision, "seconds": seconds,
            "admitted_per_min": admitted / seconds * 60, "candidates_per_min": drawn / seconds * 60,
            "admission_rate": admitted / drawn, "candidates": drawn, "tau": tau}


def end_to_end(path: Path, samples: int, experts: list[str]) -> dict[str, float | str]:
    """Wall time of the real command, writing a LeRobotDataset of `samples` admitted frames; `experts`: its
    --expert-dataset / --expert-episodes arguments."""
    with tempfile.TemporaryDirectory() as tmp:
        command = [str(BIN / "lerobot-sd2ail"), "synthesize", f"--policy.path={path}", "--num-samples", str(samples),
                   "--max-candidates", str(MAX_CANDIDATES), "--repo-id", "local/bench-synthesize",
                   "--root", f"{tmp}/synth", *experts]
        start = time.perf_counter()
        out = subprocess.run(command, env=ENV, capture_output=True, text=True)
        seconds = time.perf_counter() - start
        if out.returncode != 0:
            raise RuntimeError(out.stderr[-3000:])
    command[0] = "lerobot-sd2ail"  # recorded without the machine's paths
    command[command.index("--root") + 1] = "<new folder>"
    report = out.stdout.strip().splitlines()[-1].replace(f"{tmp}/synth", "<new folder>")
    return {"command": " ".join(command), "seconds": seconds, "admitted_per_min": samples / seconds * 60,
            "report": report}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy.path", dest="policy_path", type=Path, help="SD2AIL checkpoint (default: train one)")
    parser.add_argument("--expert-dataset", type=Path,
                        help="expert LeRobotDataset whose frames the chains start from (synthesis_start=experts)")
    parser.add_argument("--expert-episodes", type=int, nargs="+", help="its episodes to start from (default: all)")
    parser.add_argument("--candidates", type=int, default=200_000, help="candidates per in-process measurement")
    parser.add_argument("--num-samples", type=int, default=20_000,
                        help="admitted samples for the end-to-end command (fewer if that would take over a minute)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/synthesize.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    path = checkpoint(args.policy_path)
    config = json.loads((path / "config.json").read_text())
    frames = start_frames(path, args.expert_dataset, args.expert_episodes)
    experts = [] if frames is None else ["--expert-dataset", str(args.expert_dataset)] + (
        [] if args.expert_episodes is None else ["--expert-episodes", *map(str, args.expert_episodes)])
    precisions = [None] + (["float32"] if "disc_inference_precision" in config else [])
    rates = [sampling_rate(path, batch, args.candidates, precision, frames)
             for precision in precisions for batch in (256, 1024)]
    torch.set_num_threads(2)  # `synthesize --threads 2`: a standalone command may use two cores
    two_threads = {**sampling_rate(path, 1024, args.candidates, None, frames), "threads": 2}
    torch.set_num_threads(1)
    print(f"checkpoint {path}: disc_hidden_dim={config['disc_hidden_dim']}, T={config['diffusion_steps']}, "
          f"tau={rates[0]['tau']:.4f}, start {'N(0, I)' if frames is None else 'noised experts'}; 1 torch thread; "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"{'precision':>10} {'batch':>6} {'admitted/min':>13} {'candidates/min':>15} {'admitted':>9}")
    for r in rates:
        print(f"{r['precision']:>10} {r['batch_size']:>6} {r['admitted_per_min']:>13,.0f} "
              f"{r['candidates_per_min']:>15,.0f} {r['admission_rate']:>9.2%}")
    print(f"{two_threads['precision']:>10} {1024:>6} {two_threads['admitted_per_min']:>13,.0f} "
          f"{two_threads['candidates_per_min']:>15,.0f} {two_threads['admission_rate']:>9.2%}  (2 torch threads)")
    samples = min(args.num_samples, max(100, int(max(r["admitted_per_min"] for r in rates))))
    e2e = end_to_end(path, samples, experts)
    print(f"end to end: {e2e['command']}\n  {e2e['seconds']:.1f} s for {samples} samples = "
          f"{e2e['admitted_per_min']:,.0f} admitted/min (start-up and dataset writing included)")
    report = {"benchmark": "synthesize", "checkpoint": relative(path), "checkpoint_step": read_summary(path)["step"],
              "start": "noise" if frames is None else f"experts: {' '.join(experts[1:])}",
              "disc_hidden_dim": config["disc_hidden_dim"], "diffusion_steps": config["diffusion_steps"],
              "torch_threads": 1, "machine": machine(), "date": time.strftime("%Y-%m-%d"),
              "load_average_1min": os.getloadavg()[0], "sampling": rates, "sampling_2_threads": two_threads,
              "end_to_end": e2e}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
