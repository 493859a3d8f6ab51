"""Source files for `lerobot-sd2ail convert` in tests: small D4RL-style HDF5 files and Minari dataset folders."""

import json
from pathlib import Path

import h5py
import numpy as np

TASK = "Hopper-v5"


def d4rl_arrays(n: int = 25) -> dict[str, np.ndarray]:
    """A terminal at frame 6, a timeout at frame 14, then an unterminated 10-frame tail."""
    rng = np.random.default_rng(0)
    arrays = {
        "observations": rng.standard_normal((n, 11)),
        "actions": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        "rewards": rng.uniform(0, 3, n).astype(np.float32),
        "terminals": np.zeros(n, dtype=bool),
        "timeouts": np.zeros(n, dtype=bool),
    }
    arrays["terminals"][6] = arrays["timeouts"][14] = True
    arrays["next_observations"] = np.roll(arrays["observations"], -1, axis=0)
    return arrays


def write_h5(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
    return path


def write_minari(folder: Path, episodes: list[dict[str, np.ndarray]], ids: list[int] | None = None) -> Path:
    """A Minari HDF5 dataset of `episodes` in groups episode_<id> (ids 0, 1, ... unless given)."""
    (folder / "data").mkdir(parents=True)
    with h5py.File(folder / "data" / "main_data.hdf5", "w") as f:
        for i, episode in zip(ids or range(len(episodes)), episodes, strict=True):
            group = f.create_group(f"episode_{i}")
            for key, value in episode.items():
                group.create_dataset(key, data=value)
            group.create_group("infos").create_dataset("x", data=np.zeros(len(episode["actions"])))
    metadata = {"dataset_id": "mujoco/hopper/test-v0", "data_format": "hdf5", "total_episodes": len(episodes),
                "env_spec": json.dumps({"id": TASK, "max_episode_steps": 1000})}
    (folder / "data" / "metadata.json").write_text(json.dumps(metadata))
    return folder


def minari_episode(steps: int, seed: int, terminated: bool = False, truncated: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    ends = np.zeros(steps, dtype=bool)
    return {
        "observations": rng.standard_normal((steps + 1, 11)),
        "actions": rng.uniform(-1, 1, (steps, 3)),
        "rewards": rng.uniform(0, 1, steps),
        "terminations": np.concatenate([ends[:-1], [terminated]]) if steps else ends,
        "truncations": np.concatenate([ends[:-1], [truncated]]) if steps else ends,
    }
