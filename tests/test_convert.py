"""`lerobot-sd2ail convert`: D4RL HDF5 files and Minari datasets to expert LeRobotDatasets, read back with LeRobot."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from source_files import d4rl_arrays, minari_episode, write_h5, write_minari
from test_datasets import TASK, frames, output_args, run_cli

from lerobot_sd2ail.datasets import read_sd2ail_metadata


def test_convert_d4rl(tmp_path: Path, capsys, monkeypatch):
    arrays = d4rl_arrays()
    write_h5(tmp_path / "hopper.hdf5", arrays)
    monkeypatch.chdir(tmp_path)
    source = Path("hopper.hdf5")  # recorded as given: no absolute local path in what may be pushed
    code, _ = run_cli(["convert", "--source", str(source)] + output_args(tmp_path / "ds"), capsys)
    assert code == 0
    data = frames(tmp_path / "ds")
    assert np.bincount(data["episode_index"]).tolist() == [7, 8, 10]
    np.testing.assert_array_equal(data["observation.state"], arrays["observations"].astype(np.float32))
    np.testing.assert_array_equal(data["action"], arrays["actions"])
    np.testing.assert_array_equal(data["next.reward"], arrays["rewards"])
    assert np.flatnonzero(data["next.done"]).tolist() == [6]
    assert np.flatnonzero(data["next.truncated"]).tolist() == [14, 24]  # the tail's last frame is truncated
    metadata = read_sd2ail_metadata(tmp_path / "ds")
    assert metadata["source"] == {"type": "d4rl", "path": "hopper.hdf5", "episodes": [0, 1, 2]}
    assert metadata["episode_lengths"] == [7, 8, 10]
    assert metadata["episode_returns"] == pytest.approx(
        [arrays["rewards"][s:e].astype(np.float64).sum() for s, e in ((0, 7), (7, 15), (15, 25))], rel=1e-12
    )


@pytest.mark.slow
def test_convert_keep_best_as_a_subprocess(tmp_path: Path):
    arrays = d4rl_arrays()
    source = write_h5(tmp_path / "hopper.hdf5", arrays)
    returns = [arrays["rewards"][s:e].sum() for s, e in ((0, 7), (7, 15), (15, 25))]
    best = sorted(np.argsort(returns)[::-1][:2].tolist())
    cli = Path(sys.executable).parent / "lerobot-sd2ail"
    argv = [str(cli), "convert", "--source", str(source), "--keep-best", "2"] + output_args(tmp_path / "ds")
    result = subprocess.run(argv, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "wrote 2 episodes" in result.stdout
    assert read_sd2ail_metadata(tmp_path / "ds")["source"]["episodes"] == best
    bounds = [(0, 7), (7, 15), (15, 25)]
    kept = np.concatenate([arrays["actions"][slice(*bounds[i])] for i in best])
    np.testing.assert_array_equal(frames(tmp_path / "ds")["action"], kept)


def test_convert_minari(tmp_path: Path, capsys):
    episodes = [minari_episode(5, 0, terminated=True), minari_episode(6, 1, truncated=True), minari_episode(4, 2)]
    source = write_minari(tmp_path / "hopper-test-v0", episodes)
    code, _ = run_cli(["convert", "--source", str(source)] + output_args(tmp_path / "ds"), capsys)
    assert code == 0
    data = frames(tmp_path / "ds")
    assert np.bincount(data["episode_index"]).tolist() == [5, 6, 4]
    expected_obs = np.concatenate([e["observations"][:-1] for e in episodes]).astype(np.float32)
    np.testing.assert_array_equal(data["observation.state"], expected_obs)
    np.testing.assert_array_equal(data["action"], np.concatenate([e["actions"] for e in episodes]).astype(np.float32))
    assert np.flatnonzero(data["next.done"]).tolist() == [4]
    assert np.flatnonzero(data["next.truncated"]).tolist() == [10, 14]
    source_info = read_sd2ail_metadata(tmp_path / "ds")["source"]
    assert source_info["type"] == "minari" and source_info["env_id"] == TASK
    assert source_info["dataset_id"] == "mujoco/hopper/test-v0"


def test_a_minari_conversion_names_minaris_own_episode_ids(tmp_path: Path, capsys):
    episodes = [minari_episode(5, 0), minari_episode(6, 1), minari_episode(4, 2)]
    source = write_minari(tmp_path / "hopper-test-v0", episodes, ids=[0, 2, 10])
    assert run_cli(["convert", "--source", str(source)] + output_args(tmp_path / "all"), capsys)[0] == 0
    assert read_sd2ail_metadata(tmp_path / "all")["source"]["episodes"] == [0, 2, 10]
    best = int(np.argmax([e["rewards"].sum() for e in episodes]))
    argv = ["convert", "--source", str(source), "--keep-best", "1"] + output_args(tmp_path / "best")
    assert run_cli(argv, capsys)[0] == 0
    assert read_sd2ail_metadata(tmp_path / "best")["source"]["episodes"] == [[0, 2, 10][best]]


def test_convert_minari_of_another_version_of_the_task(tmp_path: Path, capsys):
    """A Minari dataset recorded on Hopper-v4 converts for Hopper-v5 (same env, other version); its id is kept."""
    source = write_minari(tmp_path / "hopper-v4", [minari_episode(5, 0), minari_episode(4, 1)])
    meta_file = source / "data" / "metadata.json"
    meta = json.loads(meta_file.read_text())
    meta["env_spec"] = json.dumps({"id": "Hopper-v4"})
    meta_file.write_text(json.dumps(meta))
    code, _ = run_cli(["convert", "--source", str(source)] + output_args(tmp_path / "ds"), capsys)
    assert code == 0
    assert read_sd2ail_metadata(tmp_path / "ds")["source"]["env_id"] == "Hopper-v4"


def test_convert_clips_out_of_bounds_actions_only_when_asked(tmp_path: Path, capsys):
    arrays = d4rl_arrays()
    arrays["actions"] = arrays["actions"] * 5.0
    source = write_h5(tmp_path / "strong.hdf5", arrays)
    code, _ = run_cli(["convert", "--source", str(source), "--clip-actions"] + output_args(tmp_path / "ds"), capsys)
    assert code == 0
    np.testing.assert_array_equal(frames(tmp_path / "ds")["action"], np.clip(arrays["actions"], -1.0, 1.0))
    assert read_sd2ail_metadata(tmp_path / "ds")["clipped_action_frames"] == int(
        (np.abs(arrays["actions"]) > 1.0).any(axis=1).sum())
