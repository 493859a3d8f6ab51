"""Hub answers other than success with a token set (refused token, no rights, outage, time-out): one-line errors."""

import json
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import local_files
from hub_emulator import HubEmulator
from hub_storage import Repo, StoredFile
from test_hub import hub_env, run

from lerobot_sd2ail.synthetic import PseudoExperts, write_pseudo_expert_dataset

CALLS = """
import json, sys
from pathlib import Path
from lerobot_sd2ail.hub import HubError, checkpoint_dir, download_dataset, push_dataset
push = lambda repo: push_dataset(Path(sys.argv[2]), repo)
calls = {"dataset": download_dataset, "model": checkpoint_dir, "push": push}
errors = []
for kind, repo in json.loads(sys.argv[1]):
    try:
        calls[kind](repo)
        errors.append(None)
    except HubError as e:
        errors.append(str(e))
print(json.dumps(errors))
"""


@pytest.fixture
def faulty() -> Iterator[HubEmulator]:
    """A Hub of its own (its faults must not reach other tests) holding one model repo."""
    emulator = HubEmulator().start()
    emulator.repos[("model", "user/model")] = Repo("model", "user/model", private=False)
    emulator.repos[("model", "user/model")].commit("main", {}, "initial commit")
    yield emulator
    emulator.stop()


def local_dataset(root: Path) -> Path:
    rng = np.random.default_rng(0)
    data = PseudoExperts(rng.normal(size=(20, 11)).astype(np.float32), rng.uniform(-1, 1, (20, 3)).astype(np.float32),
                         rng.uniform(0.5, 1, 20).astype(np.float32), np.zeros(20, np.int64))
    return write_pseudo_expert_dataset(data, "user/local", root, "Hopper-v5", {},
                                       {"generated_by": "the Hub error tests", "source": "random numbers"})


def errors(hub: HubEmulator, home: Path, calls: list[tuple[str, str]], root: Path, **env: str) -> list[str | None]:
    result = run([sys.executable, "-c", CALLS, json.dumps(calls), root], hub_env(hub, home) | env)
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_refused_tokens_missing_rights_and_outages_are_one_line_errors(faulty, tmp_path):
    root = local_dataset(tmp_path / "local")
    written = local_files(root)
    for repo_id in ("user/no-rights", "user/push-down"):  # existing repos: create_repo(exist_ok=True) passes
        faulty.repos[("dataset", repo_id)] = Repo("dataset", repo_id, private=False)
        faulty.repos[("dataset", repo_id)].commit("main", {}, "initial commit")
    faulty.answer("/user/expired", 401, "Invalid credentials in Authorization header")
    faulty.answer("/user/model", 403, "Access to model user/model is restricted")
    faulty.answer("/user/down", 503, "The Hub is under maintenance")
    faulty.answer("/user/no-rights/preupload", 403, "You don't have the rights to write to this repo")
    faulty.answer("/user/push-down/preupload", 500, "Internal Error")
    calls = [("dataset", "user/expired"), ("model", "user/model"), ("dataset", "user/down"),
             ("push", "user/no-rights"), ("push", "user/push-down")]
    url, intact = faulty.url, f"; the local files at {root} are intact"
    assert errors(faulty, tmp_path / "hf", calls, root) == [
        f"cannot download dataset user/expired: {url} refused the token (HTTP 401: Invalid credentials in "
        "Authorization header)",
        f"cannot download model user/model: {url} refused the token (HTTP 403: Access to model user/model is "
        "restricted)",
        f"cannot download dataset user/down: {url} answered HTTP 503: The Hub is under maintenance",
        f"cannot push dataset user/no-rights: {url} refused the token (HTTP 403: You don't have the rights to write "
        f"to this repo){intact}",
        f"cannot push dataset user/push-down: {url} answered HTTP 500: Internal Error{intact}",
    ]
    assert local_files(root) == written
    assert [c.message for repo in ("user/no-rights", "user/push-down")
            for c in faulty.repo("dataset", repo).commits.values()] == ["initial commit"] * 2
    assert not (tmp_path / "hf" / "lerobot" / "user").exists()  # nothing half-downloaded


@pytest.mark.slow  # the client retries a timed-out request 5 times with backoff (~30 s)
def test_a_hub_that_does_not_answer_in_time_is_a_one_line_error(faulty, tmp_path):
    faulty.repos[("model", "user/model")].commit("main", {"config.json": StoredFile(b"{}", lfs=False)}, "config")
    faulty.stall("/user/model/resolve/", 3.0)
    assert errors(faulty, tmp_path / "hf", [("model", "user/model")], tmp_path, HF_HUB_ETAG_TIMEOUT="1") == [
        f"cannot download model user/model: {faulty.url} did not answer in time (ReadTimeout; HF_HUB_ETAG_TIMEOUT "
        "and HF_HUB_DOWNLOAD_TIMEOUT set the limits in seconds)"]
