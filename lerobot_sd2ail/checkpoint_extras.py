"""What an sd2ail checkpoint holds beside LeRobot's files: its summary (`sd2ail_summary.json`: task, variant,
switches, steps, expert data and tau) and, with `pseudo_export`, the pseudo-expert buffer as a LeRobotDataset."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from lerobot_sd2ail import internals, synthetic
from lerobot_sd2ail.datasets import read_json
from lerobot_sd2ail.errors import CheckpointError

if TYPE_CHECKING:
    from lerobot_sd2ail.protocols import TrainedPolicy

logger = logging.getLogger(__name__)

SUMMARY_FILE = "sd2ail_summary.json"  # beside config.json in pretrained_model/ (and so on the Hub)
TAU_CHUNK = 4096  # expert frames per all-T confidence pass when computing tau
SWITCHES = ("use_pseudo_experts", "use_pedr", "discriminator_type", "reward_source", "behavior_cloning",
            "synthesis_start", "fallen_tail_steps", "bc_weight", "bc_loss", "entropy_backup", "temperature_lr",
            "critic_layer_norm", "obs_clip", "normalize_observations", "reward_form", "actor_ema_tau",
            "eval_actor", "disc_updates_every")


def read_summary(directory: Path) -> dict[str, Any]:
    """The checkpoint summary written by `write_checkpoint_extras` ({} for checkpoints without one)."""
    path = directory / SUMMARY_FILE
    return read_json(path, CheckpointError) if path.is_file() else {}


@torch.no_grad()
def expert_tau(policy: TrainedPolicy) -> tuple[float, int] | None:
    """(tau = mean all-T D over every real expert frame of the run, frames), on a private fixed-seed RNG stream."""
    run = policy.online_run
    if run is None or not policy.config.uses_pseudo_experts:
        return None
    x = run.expert_frames().to(policy.obs_mean)
    device = policy.obs_mean.device
    cuda = [device.index if device.index is not None else torch.cuda.current_device()] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda):
        torch.manual_seed(0)
        d = torch.cat([policy.discriminator.confidence(chunk) for chunk in x.split(TAU_CHUNK)])
    return float(d.double().mean()), int(x.shape[0])


def checkpoint_summary(policy: TrainedPolicy) -> dict[str, Any]:
    """Task, variant, steps, expert data and tau of the run, as stored in SUMMARY_FILE."""
    cfg, run, meta = policy.config, policy.online_run, policy.dataset_meta
    switches = {k: getattr(cfg, k) for k in SWITCHES}
    if cfg.actor_ema_tau == 0:
        del switches["eval_actor"]  # no weight average: the online actor is the only one
    summary: dict[str, Any] = {"task": cfg.env_task, "task_kwargs": cfg.env_task_kwargs, "variant": cfg.variant,
                               "switches": switches}
    if run is None:
        return summary
    counters = run.summary(cfg.env_steps_per_update)
    summary.update({k: counters[k] for k in ("step", "updates", "env_steps", "pseudo_buffer")})
    summary["expert"] = {"repo_id": meta.repo_id if meta else None, "episodes": policy.expert_episodes,
                         "trajectories": counters["trajectories"], "frames": counters["frames"]}
    tau = expert_tau(policy)
    if tau is not None:
        summary.update(tau=tau[0], tau_frames=tau[1])
    return summary


def write_checkpoint_extras(policy: TrainedPolicy, directory: Path) -> None:
    """SUMMARY_FILE beside the weights; in a lerobot-train checkpoint with `pseudo_export`, the pseudo-expert export."""
    summary = checkpoint_summary(policy)
    (directory / SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    if policy.config.pseudo_export and internals.is_training_checkpoint(directory):
        export_pseudo_experts(policy, directory.parent / synthetic.EXPORT_DIR, f"`{directory}`", summary)


def export_pseudo_experts(policy: TrainedPolicy, root: Path, source: str, summary: dict[str, Any]) -> Path | None:
    """Write the run's pseudo-expert buffer as a dataset at `root` (replacing an earlier export there)."""
    data = synthetic.buffer_contents(policy)
    if data is None:
        logger.info("sd2ail: the pseudo-expert buffer is empty; nothing exported to %s", root)
        return None
    repo_id = policy.config.pseudo_export_repo_id or f"local/{policy.config.env_task.replace('/', '.')}-pseudo-experts"
    provenance = {"generated_by": f"the pseudo-expert buffer of an SD2AIL run at lerobot-train step {summary['step']}",
                  "source": source, "step": summary["step"], "tau": summary.get("tau"),
                  "start": "N(0, I)" if policy.config.synthesis_start == "noise"
                  else "the run's real expert frames noised to step T",
                  "tau_source": "each update admitted D > mean D of its real-expert batch; this is the mean D of all "
                                "real experts with the final weights"}
    fresh = root.with_name(f".{root.name}.new")  # an earlier export stays until this one is complete
    shutil.rmtree(fresh, ignore_errors=True)
    synthetic.write_pseudo_expert_dataset(data, repo_id, fresh, policy.config.env_task, policy.config.env_task_kwargs,
                                          provenance)
    earlier = root.with_name(f".{root.name}.old")
    shutil.rmtree(earlier, ignore_errors=True)
    if root.exists():
        root.rename(earlier)
    fresh.rename(root)
    shutil.rmtree(earlier, ignore_errors=True)
    logger.info("sd2ail: exported %d pseudo-experts to %s", len(data), root)
    return root
