"""`lerobot-sd2ail`: the plugin's verbs. Each verb is one `add_<verb>` function registered in VERBS."""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from huggingface_hub.errors import HFValidationError
from huggingface_hub.utils import validate_repo_id
from lerobot.utils.constants import HF_LEROBOT_HOME
from lerobot.utils.random_utils import set_seed

from lerobot_sd2ail.bench import TASKS, VARIANTS, Run, plan
from lerobot_sd2ail.bench_report import require_matplotlib, write_report
from lerobot_sd2ail.converters import convert_dataset
from lerobot_sd2ail.dataset_writing import check_new_root, write_expert_dataset
from lerobot_sd2ail.datasets import (
    MIN_EPISODE_FRAMES,
    ActionBoundsError,
    DatasetValidationError,
    data_format,
    read_sd2ail_metadata,
)
from lerobot_sd2ail.envs import make_option_in
from lerobot_sd2ail.errors import CheckpointError, InputError, plugin_error_in_chain
from lerobot_sd2ail.process import tune_allocator
from lerobot_sd2ail.recording import load_policy, rollout


def _json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"not valid JSON ({e})") from e
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text}")
    if problem := make_option_in(value, "record takes --max-steps"):
        raise argparse.ArgumentTypeError(problem)
    nested = [k for k, v in value.items() if not isinstance(v, (bool, int, float, str))]
    if nested:
        raise argparse.ArgumentTypeError(f"task kwargs are numbers, booleans or strings; {nested[0]} is "
                                         f"{json.dumps(value[nested[0]])}")
    return value


def _integer(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got '{text}'") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {value}")
    return value


def _repo_id(text: str) -> str:
    try:
        validate_repo_id(text)
    except HFValidationError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def _positive_int(text: str) -> int:
    return _integer(text, 1)


def _non_negative_int(text: str) -> int:
    return _integer(text, 0)


def _episode_limit(text: str) -> int:
    """A time limit that leaves room for an expert episode's fewest frames."""
    return _integer(text, MIN_EPISODE_FRAMES)


def _threshold(text: str) -> float:
    """An admission threshold tau in (0, 1): D lies in (0, 1), so tau <= 0 admits everything and tau >= 1 nothing."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1), got '{text}'") from None
    if not (math.isfinite(value) and 0.0 < value < 1.0):
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1) (D lies in (0, 1)), got {text}")
    return value


def _add_output_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True, help="Gymnasium task id, e.g. Hopper-v5")
    parser.add_argument("--task-kwargs", type=_json_object, default={}, help="JSON object passed to gym.make")
    parser.add_argument("--repo-id", type=_repo_id, required=True, help="dataset repo id, e.g. user/hopper-expert")
    parser.add_argument("--root", type=Path, help="output folder (must not exist; default $HF_LEROBOT_HOME/<repo-id>)")


def _output_root(args: argparse.Namespace) -> Path:
    return args.root if args.root is not None else HF_LEROBOT_HOME / args.repo_id


def _report(root: Path, lengths: Sequence[int], returns: Sequence[float]) -> None:
    print(f"wrote {len(lengths)} episodes ({int(sum(lengths))} frames) to {root}; "
          f"return mean {np.mean(returns):.2f}, min {np.min(returns):.2f}, max {np.max(returns):.2f}")


def run_record(args: argparse.Namespace) -> int:
    root = _output_root(args)
    check_new_root(root)
    policy = load_policy(args.policy, args.task, args.task_kwargs, args.deterministic)
    data = rollout(policy, args.task, args.episodes, args.seed, args.task_kwargs, args.max_steps, args.clip_actions)
    provenance = {"source": {"type": "policy", "policy": args.policy, "deterministic": args.deterministic},
                  "seed": args.seed, "max_episode_steps": args.max_steps, "clip_actions": args.clip_actions}
    write_expert_dataset(data, args.repo_id, root, args.task, args.task_kwargs, provenance)
    _report(root, data.lengths, data.returns)
    return 0


def add_record(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("record", help="roll out a policy into an expert LeRobotDataset")
    parser.add_argument("--policy.path", dest="policy", required=True,
                        help="LeRobot checkpoint folder or module:function (obs -> action)")
    parser.add_argument("--episodes", type=_positive_int, required=True, help="number of episodes to record")
    parser.add_argument("--seed", type=_non_negative_int, default=0, help="episode i is reset with seed + i")
    parser.add_argument("--max-steps", type=_episode_limit, help="episode time limit (default: the task's)")
    parser.add_argument("--deterministic", action="store_true", help="pass deterministic=True to the policy")
    parser.add_argument("--clip-actions", action="store_true",
                        help="clip actions outside the task's bounds to them (default: such an action is an error)")
    _add_output_options(parser)
    parser.set_defaults(run=run_record)


def run_convert(args: argparse.Namespace) -> int:
    try:
        root = convert_dataset(args.source, args.task, args.repo_id, _output_root(args), args.task_kwargs,
                               args.keep_best, args.clip_actions)
    except ActionBoundsError as e:
        raise ActionBoundsError(f"{e} (--clip-actions clips them to the bounds)") from e
    metadata = read_sd2ail_metadata(root)
    _report(root, metadata["episode_lengths"], metadata["episode_returns"])
    return 0


def add_convert(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("convert", help="convert a D4RL HDF5 file or a Minari folder")
    parser.add_argument("--source", type=Path, required=True, help="D4RL .hdf5 file or Minari dataset folder")
    parser.add_argument("--keep-best", type=_positive_int, help="keep only the N episodes with the highest return")
    parser.add_argument("--clip-actions", action="store_true",
                        help="clip actions outside the task's bounds to them (default: such actions are an error)")
    _add_output_options(parser)
    parser.set_defaults(run=run_convert)


def _load_sd2ail(spec: str) -> tuple[Any, Path, str]:
    """(policy, local folder, description) of an SD2AIL checkpoint with a diffusion model to sample from."""
    from lerobot_sd2ail.hub import checkpoint_dir, read_policy_config
    from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy

    local, source = checkpoint_dir(spec)
    config = read_policy_config(local, spec)
    if config.type != "sd2ail" or not config.uses_pseudo_experts or config.env_task is None:
        raise CheckpointError(
            f"--policy.path {spec} is not a trained SD2AIL checkpoint with a diffusion discriminator "
            f"(type {config.type}, variant switches reward_source/discriminator_type/use_pseudo_experts)"
        )
    spaces = data_format(config.env_task, config.env_task_kwargs)  # the task its samples are written for, up front
    if (spaces.obs_dim, spaces.act_dim) != (config.obs_dim, config.action_dim):
        raise CheckpointError(f"--policy.path {spec} was trained with observation.state dim {config.obs_dim} and "
                              f"action dim {config.action_dim}, but its task {config.env_task} has "
                              f"{spaces.obs_dim} and {spaces.act_dim}")
    policy = SD2AILPolicy.from_pretrained(local, config=config)
    return policy, local, source


def run_synthesize(args: argparse.Namespace) -> int:
    from lerobot_sd2ail import checkpoint_extras, hub, synthetic

    root = _output_root(args)
    check_new_root(root)
    if args.private and not args.push_to_hub:
        raise InputError("--private is the visibility of the Hub repo: it needs --push-to-hub")
    if args.push_to_hub:  # before the sampling, not after it
        hub.check_can_push(f"--push-to-hub {args.repo_id}", args.repo_id, private_dataset=args.private)
    if args.start == "noise":  # before the checkpoint is loaded (or downloaded)
        _check_no_expert_frames(args)
    torch.set_num_threads(args.threads)
    tune_allocator()  # every candidate batch frees and re-allocates the same activations
    policy, local, source = _load_sd2ail(args.policy_path)
    summary = checkpoint_extras.read_summary(local)
    tau, tau_source = args.tau, "--tau"
    if tau is None:
        if "tau" not in summary:
            raise DatasetValidationError(f"{source} records no tau ({checkpoint_extras.SUMMARY_FILE}): pass --tau")
        tau, tau_source = summary["tau"], f"mean D of the checkpoint's {summary['tau_frames']} real expert frames"
        if not (isinstance(tau, float) and 0.0 < tau < 1.0):
            raise DatasetValidationError(f"{source} records tau = {tau} ({checkpoint_extras.SUMMARY_FILE}), not in "
                                         "(0, 1): pass --tau")
    step = int(summary.get("step", synthetic.UNKNOWN_STEP))
    start_frames, start_source = _start_frames(args, policy, source, summary)
    set_seed(args.seed)
    if args.compile and not policy.discriminator.diffusion.compile_passes():
        print("torch.compile does not work on this machine: sampling with the eager passes", file=sys.stderr)
    start = time.perf_counter()
    data, candidates, passed = synthetic.sample_checkpoint(policy, args.num_samples, tau, step, args.batch_size,
                                                           args.max_candidates, start_frames=start_frames)
    minutes = (time.perf_counter() - start) / 60
    provenance = {"generated_by": f"`lerobot-sd2ail synthesize` (seed {args.seed})", "source": f"`{source}`",
                  "step": step, "tau": tau, "tau_source": tau_source, "candidates": candidates, "passed": passed,
                  "seed": args.seed, "start": start_source}
    synthetic.write_pseudo_expert_dataset(data, args.repo_id, root, policy.config.env_task,
                                          policy.config.env_task_kwargs, provenance)
    print(f"wrote {len(data)} pseudo-experts of {policy.config.env_task} to {root}: {candidates} candidates scored, "
          f"{passed} ({passed / candidates:.1%}) with D > tau = {tau:.6g}; {candidates / minutes:.0f} candidates/min, "
          f"{passed / minutes:.0f} admitted/min")
    if args.push_to_hub:
        try:
            hub.push_dataset(root, args.repo_id, args.private or None)  # None: the namespace's default visibility
        except hub.HubError as e:
            retry = ["lerobot-sd2ail", "push", "--root", str(root), "--repo-id", args.repo_id]
            retry += ["--private"] if args.private else []
            raise hub.HubError(f"{e}; retry the upload with `{shlex.join(retry)}`") from e
        print(f"pushed {root} to the dataset {args.repo_id}")
    return 0


def _check_no_expert_frames(args: argparse.Namespace) -> None:
    """Chains from N(0, I) take no expert frames."""
    if args.expert_dataset is not None or args.expert_episodes is not None:
        raise InputError("--expert-dataset and --expert-episodes are only used with --start experts (this "
                         "sampling starts from N(0, I))")


def _start_frames(args: argparse.Namespace, policy: Any, source: str,
                  summary: dict) -> tuple[torch.Tensor | None, str]:
    """(model-space expert frames the reverse chains start from, noised to step T, or None for N(0, I); how the
    chains start, for the dataset's metadata)."""
    start = args.start or policy.config.synthesis_start
    if start == "noise":
        _check_no_expert_frames(args)
        return None, "N(0, I)"
    from lerobot_sd2ail.datasets import validate_expert_dataset

    how = "--start experts" if args.start else f"{source} was trained with synthesis_start=experts"
    root, episodes = _expert_dataset(args, summary, how)
    arrays = validate_expert_dataset(root, policy.config.env_task, policy.config.env_task_kwargs, episodes)
    frames = policy.model_input(arrays.observations, arrays.actions)
    which = "all episodes" if episodes is None else f"episodes {episodes}"
    return frames, f"{len(frames)} expert frames of {root} ({which}) noised to step T"


def _expert_dataset(args: argparse.Namespace, summary: dict, how: str) -> tuple[Path, list[int] | None]:
    """--expert-dataset and --expert-episodes (default all); without them the checkpoint's own expert data: its
    recorded repo id under $HF_LEROBOT_HOME (downloaded from the Hub if absent) and its recorded episodes."""
    from lerobot_sd2ail.hub import HubError, dataset_root, download_dataset

    if args.expert_dataset is not None:
        return dataset_root(args.expert_dataset), args.expert_episodes
    expert = summary.get("expert") or {}
    repo_id = expert.get("repo_id")
    if not repo_id:
        raise InputError(f"{how}: pass --expert-dataset ROOT (the expert frames to noise), or --start noise")

    try:
        root = download_dataset(repo_id)
    except (HubError, DatasetValidationError) as e:
        raise InputError(f"{how} on {repo_id}, which is not a dataset in {HF_LEROBOT_HOME} ({e}): pass "
                         "--expert-dataset ROOT (the expert frames to noise), or --start noise") from None
    return root, args.expert_episodes if args.expert_episodes is not None else expert.get("episodes")


def add_synthesize(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("synthesize", help="sample pseudo-experts from an SD2AIL checkpoint")
    parser.add_argument("--policy.path", dest="policy_path", required=True,
                        help="SD2AIL checkpoint: local pretrained_model (or checkpoint) folder, or a Hub model id")
    parser.add_argument("--num-samples", type=_positive_int, required=True, help="admitted samples to write")
    parser.add_argument("--repo-id", type=_repo_id, required=True,
                        help="dataset repo id, e.g. user/hopper-pseudo-experts")
    parser.add_argument("--root", type=Path, help="output folder (must not exist; default $HF_LEROBOT_HOME/<repo-id>)")
    parser.add_argument("--tau", type=_threshold, help="admission threshold D > tau, in (0, 1) (default: the "
                        "checkpoint's mean D of its real experts, recorded in sd2ail_summary.json)")
    parser.add_argument("--start", choices=("noise", "experts"), help="x_T of the reverse chains: N(0, I), or "
                        "expert frames noised to step T (default: the checkpoint's synthesis_start)")
    parser.add_argument("--expert-dataset", help="expert LeRobotDataset of the task, a folder or a Hub dataset id, "
                        "with --start experts (default: the checkpoint's own, $HF_LEROBOT_HOME/<its repo id>, "
                        "downloaded if absent)")
    parser.add_argument("--expert-episodes", type=_non_negative_int, nargs="+",
                        help="its episodes to start from (default: all; the checkpoint's own with its own dataset)")
    parser.add_argument("--seed", type=_non_negative_int, default=0, help="torch seed of the sampling")
    parser.add_argument("--batch-size", type=_positive_int, default=1024, help="candidates per reverse-diffusion pass")
    parser.add_argument("--max-candidates", type=_positive_int, help="give up after this many (default 100 x N)")
    parser.add_argument("--threads", type=_positive_int, default=1, help="torch threads")
    parser.add_argument("--compile", action="store_true", help="torch.compile the diffusion passes (pays off from "
                        "~10^5 candidates; falls back to eager where it does not work)")
    parser.add_argument("--push-to-hub", action="store_true", help="push the dataset to the Hub as --repo-id")
    parser.add_argument("--private", action="store_true",
                        help="create the Hub repo as private (refused for an existing public one)")
    parser.set_defaults(run=run_synthesize)


def run_push(args: argparse.Namespace) -> int:
    from lerobot_sd2ail import hub, synthetic

    root = _output_root(args)
    recorded = read_sd2ail_metadata(root) if root.is_dir() else None
    if recorded is None or recorded.get("kind") != synthetic.KIND:
        raise DatasetValidationError(f"{root} is not an SD2AIL pseudo-expert dataset (one written by `lerobot-sd2ail "
                                     "synthesize` or --policy.pseudo_export)")
    data = synthetic.read_pseudo_expert_dataset(root, recorded["task"], recorded.get("task_kwargs"))
    hub.push_dataset(root, args.repo_id, args.private or None)
    print(f"pushed {len(data)} pseudo-experts of {recorded['task']} from {root} to the dataset {args.repo_id}")
    return 0


def add_push(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("push", help="upload a local pseudo-expert dataset (e.g. after a failed push)")
    parser.add_argument("--repo-id", type=_repo_id, required=True,
                        help="dataset repo id on the Hub, e.g. user/hopper-pseudo-experts")
    parser.add_argument("--root", type=Path, help="the local dataset (default $HF_LEROBOT_HOME/<repo-id>)")
    parser.add_argument("--private", action="store_true",
                        help="create the Hub repo as private (refused for an existing public one)")
    parser.set_defaults(run=run_push)


def run_bench(args: argparse.Namespace) -> int:
    bench = plan(args)
    if not args.report_only:  # a report reads the runs as they are, whatever their arguments now parse to
        bench.check_commands()
    if args.dry_run:
        states = [bench.state(run) for run in bench.runs]
        for run, state in zip(bench.runs, states, strict=True):
            print(f"{state:>6} {run.key}: {shlex.join(bench.command(run)[1:])}")
        print(f"{len(states)} runs: {states.count('done')} done, {states.count('resume')} to resume, "
              f"{states.count('fresh')} to start")
        return 0
    require_matplotlib()  # the report's plots: refused now, not after the runs
    failed: list[Run] = []
    if not args.report_only:
        try:
            failed = bench.execute(args.jobs)
        except KeyboardInterrupt:
            print("interrupted: the live runs wrote checkpoints; rerun the same command to resume", file=sys.stderr)
            return 130
    for path in write_report(bench):
        print(f"wrote {path}")
    if failed:
        print(f"error: {len(failed)} runs failed: {', '.join(r.key for r in failed)}", file=sys.stderr)
        return 1
    return 0


def add_bench(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("bench", help="benchmark variants with resumable lerobot-train runs; report")
    parser.add_argument("--out", type=Path, required=True, help="output folder (runs, results.json, table.md, PNGs)")
    parser.add_argument("--tasks", nargs="+", default=["hopper"], help=f"of: {', '.join(TASKS)}")
    parser.add_argument("--dataset", action="append", default=[], metavar="TASK=ROOT",
                        help="expert dataset of a task, recorded by `lerobot-sd2ail record` (one per task)")
    parser.add_argument("--trajectories", nargs="+", type=_positive_int, default=[1, 4, 16],
                        help="expert trajectories per run: episodes 0..n-1 of the dataset")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), help=f"of: {', '.join(VARIANTS)}")
    parser.add_argument("--seeds", nargs="+", type=_non_negative_int, default=[0, 1, 2])
    parser.add_argument("--diffusion-steps", nargs="+", type=_positive_int, metavar="T",
                        help="T ablation: one run per T for the diffusion variants (default: the preset's T)")
    parser.add_argument("--steps", type=_positive_int, help="lerobot-train steps = env steps (default: the preset's)")
    parser.add_argument("--eval-freq", type=_positive_int, help="evaluate every N steps (default: the preset's)")
    parser.add_argument("--save-freq", type=_positive_int, help="checkpoint every N steps (default: the preset's)")
    parser.add_argument("--configs", type=Path, default=Path("configs"),
                        help="folder of the sd2ail_<task>.json presets")
    parser.add_argument("--jobs", type=_positive_int, default=1, help="runs in flight at once (each uses one core)")
    parser.add_argument("--dry-run", action="store_true", help="list the runs and their state; start nothing")
    parser.add_argument("--report-only", action="store_true", help="write the report from the runs as they are")
    parser.add_argument("train_args", nargs=argparse.REMAINDER, help="after --: more lerobot-train arguments")
    parser.set_defaults(run=run_bench)


VERBS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (
    add_record, add_convert, add_synthesize, add_push, add_bench
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lerobot-sd2ail", description="Expert and pseudo-expert datasets for SD2AIL.")
    subparsers = parser.add_subparsers(dest="verb", required=True)
    for add_verb in VERBS:
        add_verb(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one verb; a plugin error prints `error: <message>` to stderr and returns its `exit_code` (a bad input 2,
    a failed Hub transfer 1). A bad option value is argparse's usage line and `error: ...` line, exit status 2."""
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except Exception as e:  # a plugin error, also where draccus wraps it (a checkpoint's config out of range)
        found = plugin_error_in_chain(e)
        if found is None:
            raise
        print(f"error: {found}", file=sys.stderr)
        return found.exit_code


if __name__ == "__main__":
    sys.exit(main())
