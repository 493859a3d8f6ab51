"""Synthetic pseudo-expert datasets: drawn from a checkpoint's diffusion model or a run's pseudo-expert buffer, written
as LeRobotDatasets with a dataset card, and read back (validated against the task) to seed a run's buffer.

A dataset holds `observation.state` (raw scale), `action` (env bounds), `confidence` (the all-T D at generation) and
`generated_at_step` per frame; frames are independent samples, grouped into storage episodes of FRAMES_PER_EPISODE.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow.dataset as pads
import torch
from huggingface_hub import DatasetCard, DatasetCardData
from lerobot.datasets.utils import load_info
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor
from tqdm import tqdm

from lerobot_sd2ail import internals
from lerobot_sd2ail.dataset_writing import check_new_root, new_lerobot_dataset
from lerobot_sd2ail.datasets import (
    METADATA_PATH,
    DatasetValidationError,
    check_arrays,
    data_format,
    is_lerobot_dataset,
    read_sd2ail_metadata,
    table_column,
    validate_expert_dataset,
)
from lerobot_sd2ail.pseudo_experts import synthesize

if TYPE_CHECKING:
    from lerobot_sd2ail.protocols import TrainedPolicy

CONFIDENCE = "confidence"
GENERATED_AT = "generated_at_step"
UNKNOWN_STEP = -1  # generated_at_step of samples whose generating step is unknown (e.g. seeded from a dataset)
FRAMES_PER_EPISODE = 10_000
KIND = "sd2ail-pseudo-experts"
EXPORT_DIR = "pseudo_experts"  # inside checkpoints/<step>/ (pseudo_export) and <output_dir>/ (pushed at the end)


@dataclass
class PseudoExperts:
    """Pseudo-expert samples in env units, with their confidence and generating training step."""

    observations: np.ndarray  # (N, obs_dim) float32
    actions: np.ndarray  # (N, act_dim) float32
    confidence: np.ndarray  # (N,) float32
    generated_at_step: np.ndarray  # (N,) int64

    def __len__(self) -> int:
        return len(self.observations)


def from_model_space(policy: TrainedPolicy, x: Tensor, confidence: Tensor, step: Tensor) -> PseudoExperts:
    """Rows x = (normalised s, a in [-1, 1]) of the policy's buffers -> raw observations and env-scale actions."""
    x = x.to(policy.obs_mean)
    obs_dim = policy.config.obs_dim
    obs = x[:, :obs_dim] * policy.obs_std + policy.obs_mean
    return PseudoExperts(
        obs.cpu().numpy().astype(np.float32),
        policy.to_env_action(x[:, obs_dim:]).cpu().numpy().astype(np.float32),
        confidence.detach().cpu().numpy().astype(np.float32).reshape(-1),
        step.detach().cpu().numpy().astype(np.int64).reshape(-1),
    )


def to_model_space(policy: TrainedPolicy, data: PseudoExperts) -> tuple[Tensor, Tensor]:
    """(rows x for the pseudo-expert buffer, their (confidence, step) info columns)."""
    x = policy.model_input(data.observations, data.actions)
    columns = (data.confidence, data.generated_at_step)
    info = torch.stack([torch.from_numpy(np.asarray(c, dtype=np.float64)) for c in columns], dim=1)
    return x.cpu(), info


def buffer_contents(policy: TrainedPolicy) -> PseudoExperts | None:
    """The run's pseudo-expert buffer, oldest sample first (None when there is no run or it is empty)."""
    contents = policy.online_run.pseudo_contents() if policy.online_run is not None else None
    if contents is None:
        return None
    rows, info = contents
    return from_model_space(policy, rows, info[:, 0], info[:, 1])


@torch.no_grad()
def sample_checkpoint(
    policy: TrainedPolicy,
    num_samples: int,
    tau: float,
    step: int,
    batch_size: int = 1024,
    max_candidates: int | None = None,
    start_frames: Tensor | None = None,
) -> tuple[PseudoExperts, int, int]:
    """Reverse-diffuse candidates from the checkpoint's diffusion model until `num_samples` have D > tau; from
    N(0, I), or with `start_frames` (model space) from those frames, drawn uniformly, noised to the last step.

    Returns the first `num_samples` admitted samples, the number of candidates scored and how many of them had
    D > tau (the last batch may pass more than are kept). Fails (nothing returned) once `max_candidates` (default
    100 x num_samples) candidates are scored, the last batch cut to that limit.
    """
    disc = policy.discriminator
    limit = max_candidates or 100 * num_samples
    rows, confidences, candidates, admitted, passed = [], [], 0, 0, 0
    with tqdm(total=num_samples, desc="synthesize", unit="sample") as bar:
        while admitted < num_samples:
            if candidates >= limit:
                raise DatasetValidationError(
                    f"only {admitted} of {num_samples} samples had D > tau = {tau:.6g} after {candidates} candidates "
                    f"({passed / candidates:.2%} admitted): lower --tau or raise --max-candidates"
                )
            size = min(batch_size, limit - candidates)  # never more than `max_candidates` in all
            syn = synthesize(disc, size, None, tau, "noise" if start_frames is None else "experts", start_frames)
            passing = syn.admitted.nonzero().squeeze(1)
            keep = passing[: num_samples - admitted]
            rows.append(syn.samples[keep])
            confidences.append(syn.confidence[keep])
            candidates += size
            passed += passing.numel()
            admitted += keep.numel()
            bar.update(keep.numel())
            bar.set_postfix(candidates=candidates, admitted=f"{passed / candidates:.1%}", refresh=False)
    confidence = torch.cat(confidences)
    data = from_model_space(policy, torch.cat(rows), confidence, torch.full(confidence.shape, step, dtype=torch.int64))
    return data, candidates, passed


def _features(obs_dim: int, act_dim: int) -> dict[str, dict]:
    types = {OBS_STATE: ("float32", obs_dim), ACTION: ("float32", act_dim), CONFIDENCE: ("float32", 1),
             GENERATED_AT: ("int64", 1)}
    return {key: {"dtype": dtype, "shape": (dim,), "names": None} for key, (dtype, dim) in types.items()}


def plural(n: int, noun: str) -> str:
    """'1 episode', '2 episodes'."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _range(values: np.ndarray, mean: bool) -> dict[str, float]:
    stats = {"min": values.min().item(), "max": values.max().item()}
    return stats | ({"mean": float(values.astype(np.float64).mean())} if mean else {})


def write_pseudo_expert_dataset(
    data: PseudoExperts,
    repo_id: str,
    root: str | Path,
    task: str,
    task_kwargs: dict | None,
    provenance: dict[str, Any],
) -> Path:
    """Validate `data` for `task`, then write a new LeRobotDataset at `root` with `meta/sd2ail.json` and a README.md
    dataset card. `provenance` ({"generated_by", "source", "tau", ...}) goes to the metadata and the card."""
    root = Path(root)
    check_new_root(root)
    n = len(data)
    if n == 0:
        raise DatasetValidationError("there are no pseudo-expert samples to write")
    spaces = data_format(task, task_kwargs)
    obs_dim, act_dim, fps = spaces.obs_dim, spaces.act_dim, spaces.fps
    check_arrays(data.observations, data.actions, [n], task, spaces, None, min_length=1)
    for name, values in ((CONFIDENCE, data.confidence), (GENERATED_AT, data.generated_at_step)):
        if np.shape(values) != (n,):
            raise DatasetValidationError(f"'{name}' has shape {np.shape(values)} but there are {n} samples")
    if not np.isfinite(data.confidence).all():
        raise DatasetValidationError(f"'{CONFIDENCE}' has {int((~np.isfinite(data.confidence)).sum())} NaN/inf values")
    metadata = {"kind": KIND, "task": task, "task_kwargs": dict(task_kwargs or {}), "frames": n, **provenance,
                CONFIDENCE: _range(data.confidence, mean=True), GENERATED_AT: _range(data.generated_at_step, False),
                "frames_are_independent_samples": True}
    metadata_text = json.dumps(metadata, indent=2) + "\n"
    features = _features(obs_dim, act_dim)
    with new_lerobot_dataset(repo_id, fps, features, root) as dataset, internals.without_image_embedding():
        columns = {OBS_STATE: data.observations, ACTION: data.actions, CONFIDENCE: data.confidence.reshape(-1, 1),
                   GENERATED_AT: data.generated_at_step.reshape(-1, 1)}
        for start in range(0, n, FRAMES_PER_EPISODE):
            size = min(FRAMES_PER_EPISODE, n - start)
            episode = dataset.create_episode_buffer()
            episode.update({key: values[start : start + size] for key, values in columns.items()})
            episode.update(size=size, task=[task] * size, frame_index=np.arange(size),
                           timestamp=(np.arange(size) / fps).astype(np.float32))
            dataset.save_episode(episode_data=episode)
        dataset.finalize()
        (dataset.root / METADATA_PATH).write_text(metadata_text)
        (dataset.root / "README.md").write_text(str(dataset_card(repo_id, metadata, obs_dim, act_dim)))
    return root


def dataset_card(repo_id: str, metadata: dict[str, Any], obs_dim: int, act_dim: int) -> DatasetCard:
    """The dataset card of hub_cards/dataset_card.md with the dataset's values."""
    n, conf, steps = metadata["frames"], metadata[CONFIDENCE], metadata[GENERATED_AT]
    candidates, passed = metadata.get("candidates"), metadata.get("passed", n)
    admission = (f"{candidates} → {n} ({passed / candidates:.1%} of the candidates had D > tau)" if candidates
                 else f"{n} (the run's buffer holds only admitted samples)")
    tau = metadata.get("tau")
    card_data = DatasetCardData(
        license="apache-2.0", task_categories=["robotics"], tags=["LeRobot", "sd2ail", "synthetic", metadata["task"]],
        configs=[{"config_name": "default", "data_files": "data/*/*.parquet"}],
    )
    template = files("lerobot_sd2ail").joinpath("hub_cards", "dataset_card.md").read_text(encoding="utf-8")
    return DatasetCard.from_template(
        card_data, template_str=template, repo_id=repo_id, task=metadata["task"], frames=n,
        task_kwargs=f" with `{metadata['task_kwargs']}`" if metadata["task_kwargs"] else "",
        episodes=plural(-(-n // FRAMES_PER_EPISODE), "storage chunk"), chunk=FRAMES_PER_EPISODE,
        generated_by=metadata["generated_by"], source=metadata["source"], start=metadata.get("start", "not recorded"),
        admission=admission, obs_dim=obs_dim, act_dim=act_dim,
        tau="unknown" if tau is None else f"{tau:.6g} ({metadata.get('tau_source', 'unknown source')})",
        confidence=f"{conf['min']:.4g} / {conf['mean']:.4g} / {conf['max']:.4g}",
        steps=f"{steps['min']} – {steps['max']}",
    )


def dataset_card_for(root: Path, repo_id: str) -> DatasetCard:
    """The card of the pseudo-expert dataset at `root` as the dataset `repo_id` (its README.md names the repo id it
    was written with)."""
    features = load_info(root)["features"]
    return dataset_card(repo_id, read_sd2ail_metadata(root), features[OBS_STATE]["shape"][0],
                        features[ACTION]["shape"][0])


def read_pseudo_expert_dataset(root: Path, task: str, task_kwargs: dict | None = None) -> PseudoExperts:
    """A pseudo-expert dataset at `root`, validated against `task` (features, dims, dtypes, finite values, task)."""
    recorded = read_sd2ail_metadata(root)
    features = load_info(root)["features"] if is_lerobot_dataset(root) else {}
    if recorded is None or recorded.get("kind") != KIND or not {CONFIDENCE, GENERATED_AT} <= features.keys():
        raise DatasetValidationError(
            f"{root} is not an SD2AIL pseudo-expert dataset (one written by `lerobot-sd2ail synthesize` or "
            "--policy.pseudo_export)"
        )
    arrays = validate_expert_dataset(root, task, task_kwargs, min_length=1)
    parquet = sorted(str(p) for p in (root / "data").glob("*/*.parquet"))
    table = pads.dataset(parquet, format="parquet").to_table(columns=[CONFIDENCE, GENERATED_AT])
    confidence = table_column(table, CONFIDENCE).astype(np.float32).reshape(-1)
    step = table_column(table, GENERATED_AT).astype(np.int64).reshape(-1)
    if not np.isfinite(confidence).all() or len(confidence) != len(arrays.observations):
        raise DatasetValidationError(f"{root}: '{CONFIDENCE}' must be finite with one value per frame")
    return PseudoExperts(arrays.observations, arrays.actions, confidence, step)
