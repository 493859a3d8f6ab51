"""Converters of foreign expert data into this project's expert LeRobotDatasets: D4RL-layout HDF5 and Minari folders."""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from lerobot_sd2ail.dataset_writing import check_new_root, write_expert_dataset
from lerobot_sd2ail.datasets import (
    DatasetValidationError,
    Trajectories,
    data_format,
    out_of_bounds,
    read_json,
)
from lerobot_sd2ail.envs import TaskKwargs

D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
MINARI_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")


def _close_open_episodes(data: Trajectories) -> Trajectories:
    """Mark the last frame of an episode that neither terminated nor timed out (e.g. a cut-off tail) truncated."""
    ends = (np.cumsum(data.lengths) - 1)[data.lengths > 0]
    data.truncated[ends[~data.terminated[ends]]] = True
    return data


def _h5_array(group: h5py.Group, key: str, where: str) -> np.ndarray:
    if key not in group:
        raise DatasetValidationError(f"{where} has no '{key}' (found: {', '.join(sorted(group.keys())) or 'nothing'})")
    if not isinstance(group[key], h5py.Dataset):
        raise DatasetValidationError(f"{where}/{key} is a group, but only flat arrays (Box spaces) are supported")
    return group[key][()]


def _per_step(where: str, arrays: dict[str, np.ndarray], scalars: Sequence[str]) -> dict[str, np.ndarray]:
    """`arrays` with one row per action checked, and the per-step scalars (rewards, flags) made 1-D."""
    frames = len(arrays["actions"])
    for key, values in arrays.items():
        if values.shape[:1] != (frames,) or (key in scalars and values.shape not in ((frames,), (frames, 1))):
            raise DatasetValidationError(f"{where}/{key} has shape {values.shape} but there are {frames} actions")
    return {key: values.reshape(frames) if key in scalars else values for key, values in arrays.items()}


def read_d4rl(path: Path) -> Trajectories:
    """A D4RL-layout HDF5 file, split into episodes after each terminal or timeout (a tail is an episode too)."""
    with h5py.File(path, "r") as f:
        arrays = _per_step(str(path), {key: _h5_array(f, key, str(path)) for key in D4RL_KEYS}, D4RL_KEYS[2:])
    frames = len(arrays["actions"])
    terminated, truncated = arrays["terminals"].astype(bool), arrays["timeouts"].astype(bool)
    ends = np.flatnonzero(terminated | truncated) + 1
    if len(ends) == 0 or ends[-1] != frames:
        ends = np.append(ends, frames)
    lengths = np.diff(ends, prepend=0).astype(np.int64)
    return _close_open_episodes(
        Trajectories(arrays["observations"], arrays["actions"], arrays["rewards"], terminated, truncated, lengths)
    )


def read_minari(folder: Path) -> tuple[Trajectories, dict[str, Any]]:
    """A Minari HDF5 dataset folder (`data/main_data.hdf5` with `episode_<id>` groups) and its metadata.json ids."""
    metadata_files = [p for p in (folder / "data" / "metadata.json", folder / "metadata.json") if p.is_file()]
    metadata = read_json(metadata_files[0], DatasetValidationError) if metadata_files else {}
    if not isinstance(metadata, dict):
        raise DatasetValidationError(f"{metadata_files[0]} is not a JSON object")
    if metadata.get("data_format", "hdf5") != "hdf5":
        raise DatasetValidationError(f"{folder} is in Minari's '{metadata['data_format']}' format; only hdf5 is read")
    path = folder / "data" / "main_data.hdf5"
    if not path.is_file():
        raise DatasetValidationError(f"{folder} is not a Minari HDF5 dataset: {path} does not exist")
    episodes: list[dict[str, np.ndarray]] = []
    with h5py.File(path, "r") as f:
        names = sorted((n for n in f if n.startswith("episode_")), key=lambda n: int(n.removeprefix("episode_")))
        for name in names:
            where = f"{path}:{name}"
            arrays = {key: _h5_array(f[name], key, where) for key in MINARI_KEYS}
            steps = len(arrays["actions"])
            if len(arrays["observations"]) != steps + 1:
                rows = len(arrays["observations"])
                raise DatasetValidationError(f"{where}/observations has {rows} rows; {steps} actions need {steps + 1}")
            arrays["observations"] = arrays["observations"][:steps]  # the final observation is not stored
            episodes.append(_per_step(where, arrays, MINARI_KEYS[2:]))
    if not episodes:
        raise DatasetValidationError(f"{path} has no episode_<id> groups")
    info = {"dataset_id": metadata.get("dataset_id"), "env_id": _env_id(metadata.get("env_spec"), metadata_files),
            "episode_ids": [int(n.removeprefix("episode_")) for n in names]}  # Minari's ids, not list positions
    columns = {key: np.concatenate([episode[key] for episode in episodes]) for key in MINARI_KEYS}
    data = Trajectories(
        columns["observations"], columns["actions"], columns["rewards"], columns["terminations"].astype(bool),
        columns["truncations"].astype(bool), np.asarray([len(e["actions"]) for e in episodes], dtype=np.int64),
    )
    return _close_open_episodes(data), info


def _env_name(env_id: str) -> str:
    """A Gymnasium id without its namespace and version: 'mujoco/Hopper-v5' -> 'Hopper'."""
    return re.sub(r"-v\d+$", "", env_id.rsplit("/", 1)[-1])


def _env_id(env_spec: Any, metadata_files: list[Path]) -> str | None:
    """The env id in Minari's `env_spec` (a JSON string of gymnasium's EnvSpec), None when there is none."""
    if not env_spec:
        return None
    try:
        spec = json.loads(env_spec)
        return spec.get("id")
    except (json.JSONDecodeError, TypeError, AttributeError) as e:
        raise DatasetValidationError(f"{metadata_files[0]}: env_spec is not a JSON object ({e})") from None


def convert_dataset(
    source: str | Path,
    task: str,
    repo_id: str,
    root: str | Path,
    task_kwargs: TaskKwargs | None = None,
    keep_best: int | None = None,
    clip_actions: bool = False,
) -> Path:
    """Convert a D4RL HDF5 file or a Minari folder into a new expert dataset (optionally the best N episodes).

    Actions outside the task's bounds are an error, or with `clip_actions` clipped to them (the count is recorded)."""
    source = Path(source)
    check_new_root(Path(root))
    data_format(task, task_kwargs)  # an unknown task or bad kwargs: before the source is read
    if not source.exists():
        raise DatasetValidationError(f"source {source} does not exist")
    try:
        data, info = read_minari(source) if source.is_dir() else (read_d4rl(source), {})
    except OSError as e:
        raise DatasetValidationError(f"cannot read {source} as HDF5: {e}") from e
    recorded = info.get("env_id")
    # another version of the same env is allowed
    if isinstance(recorded, str) and recorded and _env_name(recorded) != _env_name(task):
        raise DatasetValidationError(f"{source} was recorded on {recorded} (its env_spec), not on {task}")
    ids = info.pop("episode_ids", None) or list(range(len(data.lengths)))  # the source's own episode numbers
    kept = list(range(len(data.lengths)))
    if keep_best is not None:
        if not 1 <= keep_best <= len(kept):
            raise DatasetValidationError(f"--keep-best {keep_best} but {source} has {len(kept)} episodes")
        kept = sorted(np.argsort(-np.asarray(data.returns), kind="stable")[:keep_best].tolist())
        data = data.select(kept)
    kept = [ids[i] for i in kept]
    clipped = None
    if clip_actions and np.asarray(data.actions).dtype.kind in "fiu" and np.ndim(data.actions) == 2:
        spaces = data_format(task, task_kwargs)
        if np.shape(data.actions)[1] == spaces.act_dim:
            actions = np.asarray(data.actions, dtype=np.float64)
            clipped = int((out_of_bounds(actions, spaces.low, spaces.high) > 0).any(axis=1).sum())
            data.actions = np.clip(actions, spaces.low, spaces.high).astype(np.float32)
    provenance = {
        "source": {"type": "minari" if source.is_dir() else "d4rl", "path": str(source), **info,
                   "episodes": kept},
        "seed": None,
        "keep_best": keep_best,
        "clipped_action_frames": clipped,
    }
    return write_expert_dataset(data, repo_id, root, task, task_kwargs, provenance, episode_ids=kept)
