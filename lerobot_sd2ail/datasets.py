"""Expert LeRobotDatasets (v3.0): validate and load for training (writing: `dataset_writing.py`; converters:
`converters.py`).

Every dataset holds `observation.state`, `action`, `next.reward`, `next.done` (= terminated) and
`next.truncated` per frame, the Gymnasium task id as the frame's task, and `meta/sd2ail.json` (task, task kwargs,
source, seed, per-episode returns and lengths). Nothing reaches disk before `check_arrays` has passed.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pyarrow as pa
import pyarrow.dataset as pads
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.datasets.utils import load_info, load_tasks
from lerobot.utils.constants import ACTION, HF_LEROBOT_HOME, OBS_STATE

from lerobot_sd2ail.envs import TaskKwargs, TaskKwargsError, UnknownTaskError, task_spaces
from lerobot_sd2ail.errors import InputError

REWARD = "next.reward"
DONE = "next.done"
TRUNCATED = "next.truncated"
METADATA_PATH = "meta/sd2ail.json"
INFO_PATH = "meta/info.json"  # LeRobot's own metadata: its presence marks a LeRobotDataset root
MIN_EPISODE_FRAMES = 2  # an expert episode's fewest frames: the analyses fit Gaussians (n >= 2) to expert frames
BOUNDS_TOLERANCE = 1e-5  # of the action range: float32 round-off at a bound is not out of bounds


class DatasetValidationError(InputError):
    """Expert data that does not fit its task, or a bad input to record/convert; the message is one line."""


class ActionBoundsError(DatasetValidationError):
    """Actions outside the task's action space."""


@dataclass(frozen=True)
class DataFormat:
    """What expert data must fit: the dims of the task's spaces, its control frequency and its action bounds."""

    obs_dim: int
    act_dim: int
    fps: int
    low: np.ndarray  # (act_dim,) float64
    high: np.ndarray


@dataclass
class Trajectories:
    """Consecutive episodes as flat per-frame arrays (what record/convert write)."""

    observations: np.ndarray  # (N, obs_dim)
    actions: np.ndarray  # (N, act_dim)
    rewards: np.ndarray  # (N,)
    terminated: np.ndarray  # (N,) bool
    truncated: np.ndarray  # (N,) bool
    lengths: np.ndarray  # (episodes,) int64, summing to N

    @property
    def bounds(self) -> list[tuple[int, int]]:
        ends = np.cumsum(self.lengths)
        return [(int(end - n), int(end)) for n, end in zip(self.lengths, ends, strict=True)]

    @property
    def returns(self) -> list[float]:
        """Per-episode sums of the rewards as stored (float32)."""
        rewards = np.asarray(self.rewards, dtype=np.float32).astype(np.float64)
        return [float(rewards[s:e].sum()) for s, e in self.bounds]

    def select(self, episodes: Sequence[int]) -> Trajectories:
        """The given episodes, in the given order."""
        rows = np.concatenate([np.arange(*self.bounds[i]) for i in episodes]).astype(np.int64)
        return Trajectories(
            self.observations[rows], self.actions[rows], self.rewards[rows], self.terminated[rows],
            self.truncated[rows], self.lengths[list(episodes)],
        )


@dataclass
class ExpertArrays:
    """Selected episodes of an expert dataset, in memory, in dataset order."""

    observations: np.ndarray  # (N, obs_dim) float32
    actions: np.ndarray  # (N, act_dim) float32
    episode_index: np.ndarray  # (N,) int64: the dataset's episode index of each frame
    episode_bounds: list[tuple[int, int]]  # [start, end) of each selected episode in these arrays
    task: str | None


def data_format(task: str, task_kwargs: TaskKwargs | None = None) -> DataFormat:
    """The dims, fps and action bounds of `task`, read from the real env (built once per task and kwargs)."""
    try:
        spaces = task_spaces(task, task_kwargs)
    except (UnknownTaskError, TaskKwargsError) as e:
        raise DatasetValidationError(str(e)) from e
    for name, space in {"observations": spaces.observation, "actions": spaces.action}.items():
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise DatasetValidationError(f"{task} {name} are {space}, but expert datasets need 1-D Box spaces")
    low, high = (np.asarray(b, dtype=np.float64) for b in (spaces.action.low, spaces.action.high))
    return DataFormat(spaces.obs_dim, spaces.act_dim, spaces.fps, low, high)


def out_of_bounds(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(frames, act_dim) excess of each action value beyond its bound (0 inside, tolerance included)."""
    span = np.where(np.isfinite(high - low), high - low, 0.0)
    excess = np.maximum(actions - high, low - actions) - BOUNDS_TOLERANCE * span
    return np.clip(np.nan_to_num(excess, nan=0.0), 0.0, None)


def _bounds(low: float, high: float) -> str:
    return f"[{low:.6g}, {high:.6g}]"


def check_action_bounds(actions: np.ndarray, spaces: DataFormat, task: str, lengths: np.ndarray | None = None,
                        episode_ids: np.ndarray | None = None) -> None:
    """An ActionBoundsError naming the number of frames outside `task`'s action space and the worst value."""
    excess = out_of_bounds(np.asarray(actions, dtype=np.float64), spaces.low, spaces.high)
    bad = excess.max(axis=1) > 0 if excess.size else np.zeros(0, bool)
    if not bad.any():
        return
    frame, dim = np.unravel_index(int(np.argmax(excess)), excess.shape)
    where = f"frame {frame}"
    if lengths is not None:
        ends = np.cumsum(lengths)
        k = int(np.searchsorted(ends, frame, side="right"))
        episode = int(episode_ids[k]) if episode_ids is not None else k
        where = f"frame {frame - int(ends[k] - lengths[k])} of episode {episode}"
    value = float(np.asarray(actions)[frame, dim])
    raise ActionBoundsError(
        f"{ACTION} has {int(bad.sum())} frames outside the {task} action bounds, the worst at {where}: "
        f"{ACTION}[{dim}] = {value:.6g}, bounds {_bounds(spaces.low[dim], spaces.high[dim])}"
    )


def _check_matrix(name: str, values: np.ndarray, dim: int, task: str, what: str) -> None:
    if values.dtype.kind not in "fiu":
        raise DatasetValidationError(f"{name} has dtype {values.dtype} but {task} {what} are real numbers")
    if values.ndim != 2:
        raise DatasetValidationError(f"{name} has shape {values.shape} but {task} {what} need shape (frames, {dim})")
    if values.shape[1] != dim:
        raise DatasetValidationError(f"{name} has dim {values.shape[1]} but {task} {what} have dim {dim}")


def _check_finite(name: str, values: np.ndarray, lengths: np.ndarray, episode_ids: np.ndarray) -> None:
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if bad.any():
        frame = int(np.flatnonzero(bad)[0])
        ends = np.cumsum(lengths)
        k = int(np.searchsorted(ends, frame, side="right"))
        raise DatasetValidationError(f"{name} has {int(bad.sum())} frames with NaN/inf values, the first at frame "
                                     f"{frame - int(ends[k] - lengths[k])} of episode {int(episode_ids[k])}")


def check_arrays(
    observations: np.ndarray,
    actions: np.ndarray,
    episode_lengths: Sequence[int],
    task: str,
    spaces: DataFormat,
    rewards: np.ndarray | None,
    episode_ids: np.ndarray | None = None,
    min_length: int = MIN_EPISODE_FRAMES,
) -> None:
    """The one validator of expert frames: dims, dtypes, episode lengths (>= `min_length`), finite values, actions
    inside the task's bounds. `episode_ids`: the episode index of each length, for messages (default: 0, 1, ...)."""
    lengths = np.asarray(episode_lengths, dtype=np.int64)
    if len(lengths) == 0:
        raise DatasetValidationError(f"there are no episodes ({len(observations)} frames)")
    _check_matrix(OBS_STATE, observations, spaces.obs_dim, task, "observations")
    _check_matrix(ACTION, actions, spaces.act_dim, task, "actions")
    frames = len(observations)
    if len(actions) != frames:
        raise DatasetValidationError(f"{ACTION} has {len(actions)} frames but {OBS_STATE} has {frames}")
    if rewards is not None and rewards.shape not in ((frames,), (frames, 1)):
        raise DatasetValidationError(f"{REWARD} has shape {rewards.shape} but {OBS_STATE} has {frames} frames")
    if (lengths <= 0).any():
        raise DatasetValidationError(f"episode {int(np.flatnonzero(lengths <= 0)[0])} is empty (0 frames)")
    if lengths.sum() != frames:
        raise DatasetValidationError(f"episode lengths sum to {int(lengths.sum())} but there are {frames} frames")
    ids = np.arange(len(lengths)) if episode_ids is None else episode_ids
    short = np.flatnonzero(lengths < min_length)
    if len(short):
        k = int(short[0])
        raise DatasetValidationError(
            f"episode {int(ids[k])} has {int(lengths[k])} frame{'' if lengths[k] == 1 else 's'}; expert episodes need "
            f"at least {min_length} ({len(short)} episode{'' if len(short) == 1 else 's'} shorter)"
        )
    _check_finite(OBS_STATE, observations, lengths, ids)
    _check_finite(ACTION, actions, lengths, ids)
    if rewards is not None:
        _check_finite(REWARD, rewards, lengths, ids)
    check_action_bounds(actions, spaces, task, lengths, ids)


def read_sd2ail_metadata(root: str | Path) -> dict | None:
    """The `meta/sd2ail.json` of the dataset at `root`, or None if it has none."""
    path = Path(root) / METADATA_PATH
    return read_json(path, DatasetValidationError) if path.is_file() else None


def is_lerobot_dataset(root: Path) -> bool:
    """Whether `root` holds a LeRobotDataset (its meta/info.json)."""
    return (root / INFO_PATH).is_file()


def read_json(path: Path, error: type[InputError]) -> Any:
    """The JSON document in `path`; `error`, naming the file, if it is not valid JSON."""
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{path} is not valid JSON ({e})") from None


def table_column(table: pa.Table, key: str) -> np.ndarray:
    """One column of a parquet table as an array; (rows, width) for list columns."""
    column = table.column(key).combine_chunks()
    if pa.types.is_fixed_size_list(column.type) or pa.types.is_list(column.type):
        return np.array(column.flatten().to_numpy(zero_copy_only=False)).reshape(len(column), -1)
    return np.array(column.to_numpy(zero_copy_only=False))


def dataset_task(root: Path, recorded: dict | None) -> str | None:
    """The task id of the dataset at `root`: its `recorded` meta/sd2ail.json, else its single task string."""
    if recorded is not None:
        return recorded["task"]
    tasks = load_tasks(root).index.tolist() if (root / "meta" / "tasks.parquet").is_file() else []
    return tasks[0] if len(tasks) == 1 else None


def validate_expert_dataset(
    dataset: str | Path | LeRobotDataset | LeRobotDatasetMetadata,
    task: str | None = None,
    task_kwargs: TaskKwargs | None = None,
    episodes: Sequence[int] | None = None,
    min_length: int = MIN_EPISODE_FRAMES,
) -> ExpertArrays:
    """Check an expert dataset (a root folder or a loaded LeRobotDataset) against `task` and return its arrays.

    `task` defaults to the dataset's own task, `task_kwargs` to those it was recorded with, and `episodes` to the
    episodes the LeRobotDataset selected (else all). Selected episodes are read once, column-wise, with pyarrow.
    `min_length`: fewest frames per episode (1 for pseudo-expert datasets, whose episodes are storage chunks).
    """
    root = Path(dataset.root if isinstance(dataset, (LeRobotDataset, LeRobotDatasetMetadata)) else dataset)
    if episodes is None and isinstance(dataset, LeRobotDataset):
        episodes = dataset.episodes
    if not is_lerobot_dataset(root):
        raise DatasetValidationError(f"no LeRobotDataset at {root}: {root / INFO_PATH} does not exist")
    info = load_info(root)
    if info.get("codebase_version") != "v3.0":
        raise DatasetValidationError(f"{root} is a {info.get('codebase_version')} dataset; LeRobot 0.4.4 reads v3.0")
    recorded = read_sd2ail_metadata(root)
    recorded_task = dataset_task(root, recorded)
    if task is None and recorded_task is None:
        raise DatasetValidationError(f"{root} does not name a single Gymnasium task: pass the task explicitly")
    task = task or recorded_task
    if recorded is not None and task != recorded_task:
        raise DatasetValidationError(f"{root} holds {recorded_task} episodes but the task is {task}")
    if task_kwargs is None and recorded is not None and task == recorded_task:
        task_kwargs = recorded.get("task_kwargs", {})
    spaces = data_format(task, task_kwargs)
    for key, dim, what in ((OBS_STATE, spaces.obs_dim, "observations"), (ACTION, spaces.act_dim, "actions")):
        feature = info["features"].get(key)
        if feature is None:
            raise DatasetValidationError(f"{root} has no '{key}' feature (features: {', '.join(info['features'])})")
        if feature["dtype"] != "float32":
            raise DatasetValidationError(f"{key} has dtype {feature['dtype']} but expert {what} must be float32")
        if feature["shape"] != (dim,):
            shape = f"dim {feature['shape'][0]}" if len(feature["shape"]) == 1 else f"shape {feature['shape']}"
            raise DatasetValidationError(f"{key} has {shape} but {task} {what} have dim {dim}")
    total = info["total_episodes"]
    selected = sorted(set(range(total) if episodes is None else (int(e) for e in episodes)))
    missing = [e for e in selected if not 0 <= e < total]
    if missing:
        raise DatasetValidationError(f"episode {missing[0]} does not exist: {root} has {total} episodes (0-{total-1})")
    files = sorted(str(p) for p in (root / "data").glob("*/*.parquet"))
    if not files:
        raise DatasetValidationError(f"{root} has no data files (data/*/*.parquet)")
    try:
        table = pads.dataset(files, format="parquet").to_table(
            columns=[OBS_STATE, ACTION, "episode_index"], filter=pads.field("episode_index").isin(selected)
        )
    except (pa.ArrowException, OSError) as e:  # a truncated or corrupt parquet file
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DatasetValidationError(f"{root} has a data file that cannot be read ({reason})") from None
    episode_index = table_column(table, "episode_index").astype(np.int64)
    if np.any(np.diff(episode_index) < 0):
        raise DatasetValidationError(f"{root} frames are not ordered by episode")
    found, starts, lengths = np.unique(episode_index, return_index=True, return_counts=True)
    empty = sorted(set(selected) - set(found.tolist()))
    if empty:
        raise DatasetValidationError(f"episode {empty[0]} of {root} is empty (0 frames)")
    # LeRobot stores a 1-dim feature as a scalar column: (N,) -> (N, 1)
    observations, actions = (table_column(table, key).astype(np.float32).reshape(table.num_rows, -1)
                             for key in (OBS_STATE, ACTION))
    check_arrays(observations, actions, lengths, task, spaces, None, found, min_length)
    bounds = [(int(s), int(s + n)) for s, n in zip(starts, lengths, strict=True)]
    return ExpertArrays(observations, actions, episode_index, bounds, task)


def load_expert_arrays(
    repo_id: str,
    root: str | Path | None = None,
    episodes: Sequence[int] | None = None,
    task: str | None = None,
    task_kwargs: TaskKwargs | None = None,
) -> ExpertArrays:
    """The validated in-memory arrays of a local expert dataset (`root` defaults to $HF_LEROBOT_HOME/repo_id)."""
    return validate_expert_dataset(Path(root) if root else HF_LEROBOT_HOME / repo_id, task, task_kwargs, episodes)
