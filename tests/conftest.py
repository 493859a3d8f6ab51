"""Test setup: offline Hugging Face Hub with a Hugging Face home of its own, headless MuJoCo, one torch thread, no
internet (netguard), a Hub emulator; under pytest-xdist, the tests sharing a module-scoped fixture run on one worker.

Each process that imports this file (each xdist worker, and the xdist controller) gets its own netguard log and its
own empty Hugging Face home, removed at exit; the processes a test starts inherit both through the environment."""

import atexit
import os
import shutil
import sys
import tempfile

os.environ["HF_HUB_OFFLINE"] = "1"  # before huggingface_hub is imported: a missing local file fails loudly
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["HF_HUB_DISABLE_TELEMETRY"] = "1"
# LeRobotDataset loads go through the `datasets` cache: one of our own, so parallel workers and other checkouts
# do not share one cache, and no run leaves its tmp-path datasets' cache entries behind in ~/.cache
HF_HOME = tempfile.mkdtemp(prefix="sd2ail-hf-home-")
atexit.register(shutil.rmtree, HF_HOME, ignore_errors=True)
os.environ["HF_HOME"] = HF_HOME
for _name in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE", "HF_DATASETS_CACHE", "HF_LEROBOT_HOME", "HF_TOKEN_PATH"):
    os.environ.pop(_name, None)  # each of these would win over HF_HOME
_STARTUP = os.path.join(os.path.dirname(__file__), "startup")  # sitecustomize of every process the tests start
NETGUARD_LOG = tempfile.mkstemp(prefix="sd2ail-netguard-", suffix=".log")[1]
atexit.register(os.remove, NETGUARD_LOG)
os.environ["SD2AIL_NETGUARD_LOG"] = NETGUARD_LOG  # every process the tests start guards its sockets
_PATHS = os.environ.get("PYTHONPATH", "").split(os.pathsep)
os.environ["PYTHONPATH"] = os.pathsep.join([_STARTUP, *(p for p in _PATHS if p and p != _STARTUP)])
sys.path.insert(0, _STARTUP)
import netguard  # noqa: E402  (this process may have started before PYTHONPATH named the folder)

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


@pytest.fixture(scope="package")  # one for all of tests/ (one per xdist worker)
def hub() -> Iterator[HubEmulator]:
    """An in-memory Hub on 127.0.0.1 (random port) shared by the Hub tests of a worker (each worker has its own)."""
    emulator = HubEmulator().start()
    yield emulator
    emulator.stop()


@pytest.fixture(scope="package")  # one for all of tests/ (one per xdist worker)
def hopper_demos(tmp_path_factory) -> Path:
    """A real 4-episode Hopper-v5 LeRobotDataset recorded with `lerobot-sd2ail record`."""
    from lerobot_sd2ail.cli import main

    root = tmp_path_factory.mktemp("demos") / "hopper"
    argv = ["record", "--policy.path", "expert_policies:hopper_tanh", "--task", "Hopper-v5", "--episodes", "4",
            "--seed", "0", "--max-steps", "60", "--repo-id", DEMO_REPO_ID, "--root", str(root)]
    assert main(argv) == 0
    return root


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int | None:
    """`-n auto` (pyproject.toml) runs in this one process when only single tests (`file::test` ids) are asked
    for, so one test does not wait for workers to start; otherwise xdist's own count (one worker per core)."""
    return 0 if config.args and all("::" in arg for arg in config.args) else None


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Put the tests of a module that use one of its module-scoped fixtures (a real training run, a bench, a Hub
    push, ...) into one xdist group: with `--dist loadgroup` (pyproject.toml) they run on one worker, one after
    another, so each such fixture is built once per run instead of once per worker that runs one of its tests."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info is not None and any(defs[-1].scope == "module" for defs in info.name2fixturedefs.values()):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
