"""Test setup: offline Hugging Face Hub, headless MuJoCo, one torch thread."""

import os

os.environ["HF_HUB_OFFLINE"] = "1"  # before huggingface_hub is imported: a missing local file fails loudly
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(1)

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

DEMO_REPO_ID = "test/hopper_demos"


@pytest.fixture(scope="session")
def hopper_demos(tmp_path_factory) -> Path:
    """A real 4-episode Hopper-v5 LeRobotDataset recorded with `lerobot-sd2ail record`."""
    from lerobot_sd2ail.cli import main

    root = tmp_path_factory.mktemp("demos") / "hopper"
    argv = ["record", "--policy", "expert_policies:hopper_tanh", "--task", "Hopper-v5", "--episodes", "4",
            "--seed", "0", "--max-steps", "60", "--repo-id", DEMO_REPO_ID, "--root", str(root)]
    assert main(argv) == 0
    return root
