"""record / validate / load expert LeRobotDatasets and bad CLI input, through the real CLI and LeRobot API."""

import gc
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.policies.sac.configuration_sac import ActorNetworkConfig, CriticNetworkConfig, SACConfig
from lerobot.utils.random_utils import set_seed

from lerobot_sd2ail.cli import main
from lerobot_sd2ail.dataset_writing import write_expert_dataset
from lerobot_sd2ail.datasets import (
    DatasetValidationError,
    Trajectories,
    check_arrays,
    data_format,
    is_lerobot_dataset,
    load_expert_arrays,
    read_sd2ail_metadata,
    validate_expert_dataset,
)

TASK = "Hopper-v5"
REPO_ID = "test/hopper"
MAX_STEPS = 80
POLICY = f"{__name__}:tanh_policy"
EXPERTS = Path(__file__).parent.parent / "data" / "experts"


def tanh_policy(observation: np.ndarray) -> np.ndarray:
    """Deterministic; with a time limit of 80 it gives Hopper two terminated episodes and one truncated one."""
    return np.tanh(3.0 * observation[:3])


def noisy_policy(observation: np.ndarray, deterministic: bool = False) -> np.ndarray:
    """tanh_policy plus noise from the global numpy RNG unless deterministic (a stochastic expert's interface)."""
    noise = 0.0 if deterministic else np.random.normal(0.0, 0.1, 3)
    return tanh_policy(observation) + noise


def replay(policy, episodes: int, seed: int, max_steps: int) -> dict[str, np.ndarray]:
    """What the recorder sees: episode i reset with seed + i, frames (s_t, a_t, r_t, terminated_t, truncated_t)."""
    env = gym.make(TASK, max_episode_steps=max_steps)
    out = {"obs": [], "action": [], "reward": [], "done": [], "truncated": [], "lengths": []}
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        for step in range(1, max_steps + 1):  # noqa: B007 (the last step is the episode's length)
            action = np.asarray(policy(obs), dtype=np.float32).reshape(-1)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            for key, value in zip(out, (obs, action, reward, terminated, truncated), strict=False):  # not lengths
                out[key].append(value)
            obs = next_obs
            if terminated or truncated:
                break
        out["lengths"].append(step)
    env.close()
    return {key: np.asarray(value, dtype=np.float32 if key in ("obs", "action", "reward") else None)
            for key, value in out.items()}


def frames(root: Path) -> dict[str, np.ndarray]:
    """All columns of the dataset at `root`, read through LeRobotDataset."""
    return LeRobotDataset(REPO_ID, root=root).hf_dataset.with_format("numpy")[:]


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    code = main(argv)
    return code, capsys.readouterr().err


def output_args(root: Path, task: str = TASK) -> list[str]:
    return ["--task", task, "--repo-id", REPO_ID, "--root", str(root)]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("record") / "hopper"
    argv = ["record", "--policy.path", POLICY, "--episodes", "3", "--seed", "0", "--max-steps", str(MAX_STEPS)]
    assert main(argv + output_args(root)) == 0
    return root


def test_record_round_trip(recorded: Path):
    expected = replay(tanh_policy, episodes=3, seed=0, max_steps=MAX_STEPS)
    assert expected["done"].sum() == 2 and expected["truncated"].sum() == 1  # both episode ends are covered
    dataset = LeRobotDataset(REPO_ID, root=recorded)
    assert dataset.meta.total_episodes == 3 and dataset.fps == 125
    assert dataset.meta.tasks.index.tolist() == [TASK] and dataset[0]["task"] == TASK
    for key, dtype, shape in (("observation.state", "float32", (11,)), ("action", "float32", (3,)),
                              ("next.reward", "float32", (1,)), ("next.done", "bool", (1,)),
                              ("next.truncated", "bool", (1,))):
        assert (dataset.features[key]["dtype"], dataset.features[key]["shape"]) == (dtype, shape)
    data = frames(recorded)
    np.testing.assert_array_equal(data["observation.state"], expected["obs"])
    np.testing.assert_array_equal(data["action"], expected["action"])
    np.testing.assert_array_equal(data["next.reward"], expected["reward"])
    np.testing.assert_array_equal(data["next.done"], expected["done"])
    np.testing.assert_array_equal(data["next.truncated"], expected["truncated"])
    np.testing.assert_array_equal(np.bincount(data["episode_index"]), expected["lengths"])

    metadata = read_sd2ail_metadata(recorded)
    sums = [float(data["next.reward"][data["episode_index"] == i].astype(np.float64).sum()) for i in range(3)]
    assert metadata["episode_returns"] == pytest.approx(sums, rel=1e-12)
    assert metadata["episode_lengths"] == expected["lengths"].tolist()
    assert metadata["task"] == TASK and metadata["task_kwargs"] == {} and metadata["seed"] == 0
    assert metadata["source"] == {"type": "policy", "policy": POLICY, "deterministic": False}


def test_load_expert_arrays(recorded: Path):
    data = frames(recorded)
    arrays = load_expert_arrays(REPO_ID, recorded)
    np.testing.assert_array_equal(arrays.observations, data["observation.state"])
    np.testing.assert_array_equal(arrays.actions, data["action"])
    assert arrays.observations.dtype == np.float32 and arrays.episode_index.dtype == np.int64
    assert arrays.task == TASK
    lengths = np.bincount(data["episode_index"])
    subset = load_expert_arrays(REPO_ID, recorded, episodes=[2, 0])
    assert subset.episode_bounds == [(0, lengths[0]), (lengths[0], lengths[0] + lengths[2])]
    assert subset.episode_index.tolist() == [0] * lengths[0] + [2] * lengths[2]
    np.testing.assert_array_equal(subset.actions[lengths[0]:], data["action"][data["episode_index"] == 2])
    selected = validate_expert_dataset(LeRobotDataset(REPO_ID, root=recorded, episodes=[1]))
    assert selected.episode_bounds == [(0, lengths[1])] and set(selected.episode_index.tolist()) == {1}


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"episodes": [3]}, r"episode 3 does not exist: .* has 3 episodes \(0-2\)"),
        ({"task": "Walker2d-v5"}, "holds Hopper-v5 episodes but the task is Walker2d-v5"),  # before the dims
        ({"task_kwargs": {"exclude_current_positions_from_observation": False}},
         "observation.state has dim 11 but Hopper-v5 observations have dim 12"),
        ({"task": "Hopper-v4"}, "holds Hopper-v5 episodes but the task is Hopper-v4"),
    ],
)
def test_validate_expert_dataset_errors(recorded: Path, kwargs: dict, message: str):
    with pytest.raises(DatasetValidationError, match=message):
        validate_expert_dataset(recorded, **kwargs)


def test_record_deterministic(tmp_path: Path, capsys):
    argv = ["record", "--policy.path", f"{__name__}:noisy_policy", "--episodes", "1", "--max-steps", "10",
            "--deterministic"]
    code, _ = run_cli(argv + output_args(tmp_path / "ds"), capsys)
    assert code == 0
    np.testing.assert_array_equal(frames(tmp_path / "ds")["action"], replay(tanh_policy, 1, 0, 10)["action"])
    assert read_sd2ail_metadata(tmp_path / "ds")["source"]["deterministic"] is True


def torch_policy(observation: np.ndarray) -> torch.Tensor:
    """tanh_policy as a tensor that requires grad (a network called without torch.no_grad)."""
    return torch.tanh(3.0 * torch.as_tensor(observation[:3]).float().requires_grad_(True))


def test_record_takes_a_tensor_action_that_requires_grad(tmp_path: Path, capsys):
    argv = ["record", "--policy.path", f"{__name__}:torch_policy", "--episodes", "1", "--max-steps", "10"]
    code, _ = run_cli(argv + output_args(tmp_path / "ds"), capsys)
    assert code == 0
    expected = replay(lambda obs: torch_policy(obs).detach().numpy(), 1, 0, 10)["action"]
    np.testing.assert_array_equal(frames(tmp_path / "ds")["action"], expected)


def foreign_dataset(root: Path, features: dict) -> Path:
    """A LeRobotDataset written by LeRobot alone (no meta/sd2ail.json): one 3-frame Hopper-v5 episode."""
    dataset = LeRobotDataset.create(REPO_ID, 125, features, root=root, use_videos=False)
    for _ in range(3):
        dataset.add_frame({key: np.zeros(ft["shape"], ft["dtype"]) for key, ft in features.items()} | {"task": TASK})
    dataset.save_episode()
    dataset.finalize()
    return root


def test_a_truncated_data_file_is_one_error_naming_the_dataset(recorded: Path, tmp_path: Path):
    """A parquet file cut short (a copy gone wrong, a full disk): validation names the dataset in one line."""
    root = tmp_path / "cut"
    shutil.copytree(recorded, root)
    (data_file,) = (root / "data").glob("*/*.parquet")
    data_file.write_bytes(data_file.read_bytes()[: data_file.stat().st_size // 2])
    with pytest.raises(DatasetValidationError) as raised:
        validate_expert_dataset(root)
    message = str(raised.value)
    assert message.startswith(f"{root} has a data file that cannot be read (") and "\n" not in message


def test_validate_foreign_datasets(tmp_path: Path):
    state = {"dtype": "float32", "shape": (11,), "names": None}
    action = {"dtype": "float32", "shape": (3,), "names": None}
    plain = foreign_dataset(tmp_path / "plain", {"observation.state": state, "action": action})
    arrays = validate_expert_dataset(plain)
    assert arrays.task == TASK and arrays.episode_bounds == [(0, 3)]  # the task comes from meta/tasks.parquet
    with pytest.raises(DatasetValidationError, match=r"has no 'action' feature \(features: observation.state, "):
        validate_expert_dataset(foreign_dataset(tmp_path / "no-action", {"observation.state": state}))
    wide = {"observation.state": state, "action": action | {"dtype": "float64"}}
    with pytest.raises(DatasetValidationError, match="action has dtype float64 but expert actions must be float32"):
        validate_expert_dataset(foreign_dataset(tmp_path / "float64", wide))


def test_a_nan_is_located_by_the_datasets_own_episode_index(tmp_path: Path):
    """Episodes 1 and 2 selected, a NaN at frame 1 of episode 2: the error names episode 2, not the 2nd selected."""
    features = {"observation.state": {"dtype": "float32", "shape": (11,), "names": None},
                "action": {"dtype": "float32", "shape": (3,), "names": None}}
    dataset = LeRobotDataset.create(REPO_ID, 125, features, root=tmp_path / "nan", use_videos=False)
    for episode in range(3):
        for frame in range(3):
            state = np.full(11, np.nan if (episode, frame) == (2, 1) else 0.0, np.float32)
            dataset.add_frame({"observation.state": state, "action": np.zeros(3, np.float32), "task": TASK})
        dataset.save_episode()
    dataset.finalize()
    assert validate_expert_dataset(tmp_path / "nan", episodes=[0, 1]).episode_bounds == [(0, 3), (3, 6)]
    with pytest.raises(DatasetValidationError, match="observation.state has 1 frames with NaN/inf values, the first "
                                                     "at frame 1 of episode 2$"):
        validate_expert_dataset(tmp_path / "nan", episodes=[1, 2])


def test_validate_missing_dataset_creates_nothing(tmp_path: Path):
    with pytest.raises(DatasetValidationError, match="no LeRobotDataset at .*meta/info.json does not exist"):
        load_expert_arrays(REPO_ID, tmp_path / "absent")
    assert not (tmp_path / "absent").exists()


@pytest.mark.parametrize(
    "obs, actions, lengths, message",
    [
        (np.zeros((4, 11)), np.zeros((4, 2)), [4], "action has dim 2 but Hopper-v5 actions have dim 3"),
        (np.zeros((4, 11)), np.zeros((3, 3)), [4], "action has 3 frames but observation.state has 4"),
        (np.zeros(11), np.zeros((1, 3)), [1], r"observation.state has shape \(11,\) but .* need shape \(frames, 11\)"),
        (np.full((2, 11), "x"), np.zeros((2, 3)), [2], "observation.state has dtype <U1 but Hopper-v5 observations"),
        (np.zeros((4, 11)), np.zeros((4, 3)), [2, 1], "episode lengths sum to 3 but there are 4 frames"),
        (np.zeros((4, 11)), np.zeros((4, 3)), [4, 0], r"episode 1 is empty \(0 frames\)"),
        (np.zeros((4, 11)), np.array([[0, 0, 0]] * 3 + [[0, np.inf, 0]]), [2, 2],
         "action has 1 frames with NaN/inf values, the first at frame 1 of episode 1"),
    ],
)
def test_check_arrays_errors(obs, actions, lengths, message):
    with pytest.raises(DatasetValidationError, match=message):
        check_arrays(obs, actions, lengths, TASK, data_format(TASK), None)


def tiny_sac_checkpoint(path: Path) -> Path:
    """A real (untrained) LeRobot SAC checkpoint for Hopper: config, weights and processors."""
    identity = dict.fromkeys(("VISUAL", "STATE", "ENV", "ACTION"), NormalizationMode.IDENTITY)
    config = SACConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (11,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (3,))},
        device="cpu", normalization_mapping=identity,
        actor_network_kwargs=ActorNetworkConfig(hidden_dims=[16]),
        critic_network_kwargs=CriticNetworkConfig(hidden_dims=[16]),
    )
    preprocessor, postprocessor = make_pre_post_processors(config)
    for part in (get_policy_class("sac")(config), preprocessor, postprocessor):
        part.save_pretrained(path)
    return path


def test_record_from_a_lerobot_checkpoint(tmp_path: Path, capsys):
    checkpoint = tiny_sac_checkpoint(tmp_path / "checkpoint")
    argv = ["record", "--policy.path", str(checkpoint), "--episodes", "2", "--seed", "3", "--max-steps", "10"]
    code, _ = run_cli(argv + output_args(tmp_path / "ds"), capsys)
    assert code == 0
    policy = get_policy_class("sac").from_pretrained(checkpoint)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))

    @torch.inference_mode()
    def act(observation: np.ndarray) -> np.ndarray:
        batch = preprocessor({"observation.state": torch.from_numpy(observation.astype(np.float32))[None]})
        return postprocessor(policy.select_action(batch))[0].numpy()

    set_seed(3)  # the recorder seeds the global RNGs the stochastic actor samples from
    expected = replay(act, episodes=2, seed=3, max_steps=10)
    data = frames(tmp_path / "ds")
    np.testing.assert_array_equal(data["observation.state"], expected["obs"])
    np.testing.assert_array_equal(data["action"], expected["action"])
    assert read_sd2ail_metadata(tmp_path / "ds")["source"]["policy"] == str(checkpoint)


def test_record_from_an_sd2ail_checkpoint_without_processor_files(tmp_path: Path, capsys):
    """sd2ail's processors hold no state: a folder of config and weights alone records the same frames."""
    bare = tmp_path / "bare"
    shutil.copytree(EXPERTS / "hopper", bare, ignore=shutil.ignore_patterns("policy_*processor*"))
    for name, checkpoint in (("full", EXPERTS / "hopper"), ("bare", bare)):
        argv = ["record", "--policy.path", str(checkpoint), "--episodes", "1", "--max-steps", "20", "--deterministic"]
        assert run_cli(argv + output_args(tmp_path / f"ds_{name}"), capsys)[0] == 0
    full, from_bare = frames(tmp_path / "ds_full"), frames(tmp_path / "ds_bare")
    for key in ("observation.state", "action"):
        np.testing.assert_array_equal(from_bare[key], full[key])


def test_record_refuses_another_checkpoint_without_processor_files(tmp_path: Path, capsys):
    checkpoint = tiny_sac_checkpoint(tmp_path / "checkpoint")
    for path in checkpoint.glob("policy_*processor*"):
        path.unlink()
    argv = ["record", "--policy.path", str(checkpoint), "--episodes", "1", "--max-steps", "10"]
    code, err = run_cli(argv + output_args(tmp_path / "ds"), capsys)
    assert code == 2 and err.strip().splitlines()[-1] == (
        f"error: policy {checkpoint} has no policy_preprocessor.json: record from the pretrained_model folder of a "
        "lerobot-train checkpoint, which holds the processors")
    assert not (tmp_path / "ds").exists()


def test_existing_output_folder_is_refused_untouched(tmp_path: Path, capsys):
    root = tmp_path / "ds"
    root.mkdir()
    (root / "keep.txt").write_text("mine")
    argv = ["record", "--policy.path", POLICY, "--episodes", "1"] + output_args(root)
    code, err = run_cli(argv, capsys)
    assert code == 2 and err.strip() == f"error: output folder {root} already exists; choose a new --root"
    assert [p.name for p in root.iterdir()] == ["keep.txt"] and (root / "keep.txt").read_text() == "mine"


def test_an_output_link_to_nothing_is_refused_before_recording(tmp_path: Path, capsys):
    root = tmp_path / "ds"
    root.symlink_to(tmp_path / "unmounted" / "ds")
    code, err = run_cli(["record", "--policy.path", POLICY, "--episodes", "1"] + output_args(root), capsys)
    assert code == 2 and err.strip() == (f"error: output folder {root} is a link to {tmp_path / 'unmounted' / 'ds'}, "
                                         "which does not exist; choose a new --root")
    assert root.is_symlink() and [p.name for p in tmp_path.iterdir()] == ["ds"]  # nothing written, the link kept


def test_an_output_folder_that_cannot_be_created_is_refused_before_recording(tmp_path: Path, capsys):
    (tmp_path / "file").write_text("mine")
    for root, problem in ((tmp_path / "file" / "ds", f"{tmp_path / 'file'} is not a folder"),
                          (Path("/proc/no-such-dir/ds"), "in /proc (No such file or directory)")):
        code, err = run_cli(["record", "--policy.path", POLICY, "--episodes", "1"] + output_args(root), capsys)
        assert code == 2 and err.strip().startswith(f"error: output folder {root} cannot be created"), err
        assert err.strip().endswith(problem) and "Traceback" not in err
    assert [p.name for p in tmp_path.iterdir()] == ["file"] and (tmp_path / "file").read_text() == "mine"


def test_interrupted_write_removes_only_what_it_created(tmp_path: Path):
    """Ctrl-C while LeRobot writes 20 episodes: the new folders go, the existing parent stays as it was."""
    frames_, episodes = 3000, 20
    data = Trajectories(np.zeros((frames_, 11)), np.zeros((frames_, 3)), np.zeros(frames_), np.zeros(frames_, bool),
                        np.zeros(frames_, bool), np.full(episodes, frames_ // episodes))

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGALRM, interrupt)
    signal.setitimer(signal.ITIMER_REAL, 0.3)  # writing 3000 frames takes seconds
    try:
        with pytest.raises(KeyboardInterrupt):
            write_expert_dataset(data, REPO_ID, tmp_path / "new" / "deeper" / "ds", TASK)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    gc.collect()  # LeRobot's writers flush buffered metadata when collected
    assert list(tmp_path.iterdir()) == []


KILLED_WRITE = """
import os, signal, sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot_sd2ail.datasets import Trajectories
from lerobot_sd2ail.dataset_writing import write_expert_dataset

saved = LeRobotDataset.save_episode
def save_then_die(self, *args, **kwargs):
    saved(self, *args, **kwargs)
    if self.meta.total_episodes == 2:
        os.kill(os.getpid(), signal.SIGKILL)
LeRobotDataset.save_episode = save_then_die
n = 400
data = Trajectories(np.zeros((n, 11)), np.zeros((n, 3)), np.zeros(n), np.zeros(n, bool), np.zeros(n, bool),
                    np.full(4, n // 4))
write_expert_dataset(data, "local/killed", sys.argv[1], "Hopper-v5")
"""


def test_a_write_killed_midway_leaves_no_dataset_at_its_folder(tmp_path: Path):
    """SIGKILL after 2 of 4 episodes (no cleanup runs): the folder does not exist (the partial write is in a hidden
    folder beside it), and the same --root can be written afterwards; a complete write lands with every file."""
    root = tmp_path / "ds"
    killed = subprocess.run([sys.executable, "-c", KILLED_WRITE, str(root)], capture_output=True, text=True,
                            timeout=300, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    assert not root.exists()
    (staging,) = tmp_path.iterdir()  # the partial write, hidden beside the folder
    assert staging.name.startswith(".ds.partial-") and not is_lerobot_dataset(root)
    frames_ = 40
    data = Trajectories(np.zeros((frames_, 11)), np.zeros((frames_, 3)), np.zeros(frames_), np.zeros(frames_, bool),
                        np.zeros(frames_, bool), np.full(2, frames_ // 2))
    write_expert_dataset(data, REPO_ID, root, TASK)
    assert sorted(p.name for p in tmp_path.iterdir()) == [staging.name, "ds"]
    assert read_sd2ail_metadata(root)["episode_lengths"] == [20, 20]
    assert LeRobotDataset(REPO_ID, root=root).num_frames == frames_


def strong_noisy_policy(observation: np.ndarray) -> np.ndarray:
    """tanh_policy plus noise that leaves Hopper's (-1, 1) bounds (a stochastic expert's exploration)."""
    return tanh_policy(observation) + np.random.normal(0.0, 2.0, 3)


def test_record_clip_actions_steps_and_stores_the_clipped_action(tmp_path: Path, capsys):
    argv = ["record", "--policy.path", f"{__name__}:strong_noisy_policy", "--episodes", "1", "--max-steps", "10",
            "--clip-actions"]
    code, _ = run_cli(argv + output_args(tmp_path / "ds"), capsys)
    assert code == 0
    set_seed(0)  # the recorder seeds the global RNGs before the first episode
    expected = replay(lambda obs: np.clip(strong_noisy_policy(obs), -1.0, 1.0), episodes=1, seed=0, max_steps=10)
    data = frames(tmp_path / "ds")
    assert np.abs(expected["action"]).max() == 1.0  # some actions were clipped
    np.testing.assert_array_equal(data["action"], expected["action"])
    np.testing.assert_array_equal(data["observation.state"], expected["obs"])
    assert read_sd2ail_metadata(tmp_path / "ds")["clip_actions"] is True
