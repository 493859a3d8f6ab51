"""Writing new LeRobotDatasets: output-folder checks, expert datasets, and a `LeRobotDataset.create` that cleans up.

Nothing reaches disk before the arrays have passed `datasets.check_arrays`; a dataset is written beside its folder and
moved there when complete, and a failed write removes the folders it created.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_STATE
from lerobot.utils.utils import SuppressProgressBars
from tqdm import tqdm

from lerobot_sd2ail.datasets import (
    DONE,
    METADATA_PATH,
    REWARD,
    TRUNCATED,
    DatasetValidationError,
    Trajectories,
    check_arrays,
    data_format,
)
from lerobot_sd2ail.envs import TaskKwargs


def check_new_root(root: Path) -> None:
    """Refuse an output folder that already exists (datasets are never overwritten or merged), or one that cannot be
    created: its nearest existing parent must be a writable folder."""
    if root.exists():
        raise DatasetValidationError(f"output folder {root} already exists; choose a new --root")
    if root.is_symlink():  # a link to nothing (an unmounted drive): the dataset could not be moved there at the end
        raise DatasetValidationError(f"output folder {root} is a link to {os.readlink(root)}, which does not exist; "
                                     "choose a new --root")
    parent = Path(os.path.abspath(root)).parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise DatasetValidationError(f"output folder {root} cannot be created: {parent} is not a folder")
    try:  # a real probe: permissions, read-only and virtual file systems alike
        os.rmdir(tempfile.mkdtemp(prefix=".write-probe-", dir=parent))
    except OSError as e:
        raise DatasetValidationError(f"output folder {root} cannot be created in {parent} ({e.strerror})") from None


def _expert_features(obs_dim: int, act_dim: int) -> dict[str, dict]:
    types = {OBS_STATE: ("float32", obs_dim), ACTION: ("float32", act_dim), REWARD: ("float32", 1),
             DONE: ("bool", 1), TRUNCATED: ("bool", 1)}
    return {key: {"dtype": dtype, "shape": (dim,), "names": None} for key, (dtype, dim) in types.items()}


def write_expert_dataset(
    data: Trajectories,
    repo_id: str,
    root: str | Path,
    task: str,
    task_kwargs: TaskKwargs | None = None,
    provenance: dict[str, Any] | None = None,
    episode_ids: Sequence[int] | None = None,
) -> Path:
    """Validate `data` for `task`, then write it as a new LeRobotDataset at `root` with `meta/sd2ail.json`.

    `provenance` (source, seed, ...) is stored in the metadata file; `episode_ids` number the episodes in error
    messages (the source's own episode numbers; default 0, 1, ...). If writing fails, the folders
    this call created are removed.
    """
    root = Path(root)
    check_new_root(root)
    spaces = data_format(task, task_kwargs)
    obs_dim, act_dim, fps = spaces.obs_dim, spaces.act_dim, spaces.fps
    ids = None if episode_ids is None else np.asarray(episode_ids, dtype=np.int64)
    check_arrays(data.observations, data.actions, data.lengths, task, spaces, data.rewards, ids)
    frames = len(data.observations)
    for name, flags in ((DONE, data.terminated), (TRUNCATED, data.truncated)):
        if np.shape(flags) not in ((frames,), (frames, 1)):
            raise DatasetValidationError(f"{name} has shape {np.shape(flags)} but there are {frames} frames")
    metadata = {"task": task, "task_kwargs": dict(task_kwargs or {}), **(provenance or {}),
                "episode_returns": data.returns, "episode_lengths": [int(n) for n in data.lengths]}
    metadata_text = json.dumps(metadata, indent=2) + "\n"  # before writing anything: provenance must be JSON
    columns = {
        OBS_STATE: np.asarray(data.observations, dtype=np.float32),
        ACTION: np.asarray(data.actions, dtype=np.float32),
        REWARD: np.asarray(data.rewards, dtype=np.float32).reshape(-1, 1),
        DONE: np.asarray(data.terminated, dtype=bool).reshape(-1, 1),
        TRUNCATED: np.asarray(data.truncated, dtype=bool).reshape(-1, 1),
    }
    with new_lerobot_dataset(repo_id, fps, _expert_features(obs_dim, act_dim), root) as dataset:
        for start, end in tqdm(data.bounds, desc=f"write {root.name}", unit="episode", disable=None):
            for t in range(start, end):
                dataset.add_frame({key: values[t] for key, values in columns.items()} | {"task": task})
            dataset.save_episode()
        dataset.finalize()
        (dataset.root / METADATA_PATH).write_text(metadata_text)
    return root


@contextlib.contextmanager
def new_lerobot_dataset(repo_id: str, fps: int, features: dict[str, dict], root: Path) -> Iterator[LeRobotDataset]:
    """`LeRobotDataset.create` for the new folder `root`: the block writes into a hidden staging folder beside it
    (`dataset.root`), which becomes `root` once the block is done, so a write killed at any point leaves no `root`. If
    the block fails, the folders this created are removed.

    The block calls `finalize()` itself; LeRobot's progress bars and its stats warnings on bool / (1,) columns are off.
    """
    created = root
    while not created.parent.exists():
        created = created.parent
    dataset: LeRobotDataset | None = None
    staging: Path | None = None
    taken = False  # another writer made `root` meanwhile: keep the staged dataset
    try:
        root.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{root.name}.partial-", dir=root.parent))
        dataset = LeRobotDataset.create(repo_id, fps, features, root=staging / root.name, use_videos=False)
        with SuppressProgressBars(), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # LeRobot's stats: bool -> uint8 histograms
            warnings.filterwarnings("ignore", "Conversion of an array with ndim > 0", DeprecationWarning)  # (1,) cells
            yield dataset
        if root.exists():
            taken = True
            raise DatasetValidationError(f"output folder {root} appeared while writing; the dataset stays in {staging}")
        (staging / root.name).rename(root)
        staging.rmdir()
    except BaseException:
        if dataset is not None:
            with contextlib.suppress(Exception):
                dataset.finalize()  # LeRobot's buffered writers would re-create files when garbage-collected
        if not taken:
            shutil.rmtree(staging if created == root else created, ignore_errors=True)
        raise
