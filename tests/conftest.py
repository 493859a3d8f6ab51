"""Test setup: offline Hugging Face Hub, headless MuJoCo, one torch thread, no internet (netguard), a Hub emulator."""

import atexit
import os
import sys
import tempfile

os.environ["HF_HUB_OFFLINE"] = "1"  # before huggingface_hub is imported: a missing local file fails loudly
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["HF_HUB_DISABLE_TELEMETRY"] = "1"
_NETGUARD = os.path.join(os.path.dirname(__file__), "netguard")
NETGUARD_LOG = tempfile.mkstemp(prefix="sd2ail-netguard-", suffix=".log")[1]
atexit.register(os.remove, NETGUARD_LOG)
os.environ["SD2AIL_NETGUARD_LOG"] = NETGUARD_LOG  # every process the tests start guards its sockets (sitecustomize)
os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (_NETGUARD, os.environ.get("PYTHONPATH")) if p)
sys.path.insert(0, _NETGUARD)
import sitecustomize as netguard  # noqa: E402  (this process started before PYTHONPATH named it)

netguard.install()

import torch  # noqa: E402

torch.set_num_threads(1)

from collections.abc import Iterator  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
from hub_emulator import HubEmulator  # noqa: E402

DEMO_REPO_ID = "test/hopper_demos"


def local_files(root: Path) -> dict[str, bytes]:
    """Every file under `root`, by relative path, with its bytes."""
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.fixture(autouse=True)
def no_internet() -> Iterator[None]:
    """Fail the test if it, or any process it started, tried to resolve or reach a non-loopback address."""
    before = os.path.getsize(NETGUARD_LOG)
    yield
    with open(NETGUARD_LOG) as f:
        f.seek(before)
        attempts = f.read()
    if attempts:
        pytest.fail(f"the test tried to reach the network:\n{attempts}", pytrace=False)


@pytest.fixture(scope="package")  # one for all of tests/
def hub() -> Iterator[HubEmulator]:
    """An in-memory Hub on 127.0.0.1 (random port) shared by every Hub test."""
    emulator = HubEmulator().start()
    yield emulator
    emulator.stop()


@pytest.fixture(scope="package")  # one for all of tests/
def hopper_demos(tmp_path_factory) -> Path:
    """A real 4-episode Hopper-v5 LeRobotDataset recorded with `lerobot-sd2ail record`."""
    from lerobot_sd2ail.cli import main

    root = tmp_path_factory.mktemp("demos") / "hopper"
    argv = ["record", "--policy.path", "expert_policies:hopper_tanh", "--task", "Hopper-v5", "--episodes", "4",
            "--seed", "0", "--max-steps", "60", "--repo-id", DEMO_REPO_ID, "--root", str(root)]
    assert main(argv) == 0
    return root
