"""Hub answers other than success with a token set (refused token, no rights, outage, time-out): one-line errors."""

import json
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import local_files
from hub_emulator import READ_TOKEN, HubEmulator
from hub_storage import Repo, StoredFile
from test_hub import hub_env, run

from lerobot_sd2ail.synthetic import PseudoExperts, write_pseudo_expert_dataset

CALLS = """
import json, sys
from pathlib import Path
from lerobot_sd2ail.errors import SD2AILError
from lerobot_sd2ail.hub import check_can_push, checkpoint_dir, download_dataset, push_dataset
push = lambda repo: push_dataset(Path(sys.argv[2]), repo)
check = lambda repo: check_can_push(f"--push-to-hub {repo}", repo)
calls = {"dataset": download_dataset, "model": checkpoint_dir, "push": push, "check": check}
errors = []
for kind, repo in json.loads(sys.argv[1]):
    try:
        calls[kind](repo)
        errors.append(None)
    except SD2AILError as e:
        errors.append(f"{type(e).__name__}: {e}")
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
    assert errors(faulty, tmp_path / "hf", calls, root) == [f"HubError: {e}" for e in [
        f"cannot download dataset user/expired: {url} refused the token (HTTP 401: Invalid credentials in "
        "Authorization header)",
        f"cannot download model user/model: {url} refused the token (HTTP 403: Access to model user/model is "
        "restricted)",
        f"cannot download dataset user/down: {url} answered HTTP 503: The Hub is under maintenance",
        f"cannot push dataset user/no-rights: {url} refused the token (HTTP 403: You don't have the rights to write "
        f"to this repo){intact}",
        f"cannot push dataset user/push-down: {url} answered HTTP 500: Internal Error{intact}",
    ]]
    assert local_files(root) == written
    assert [c.message for repo in ("user/no-rights", "user/push-down")
            for c in faulty.repo("dataset", repo).commits.values()] == ["initial commit"] * 2
    assert not (tmp_path / "hf" / "lerobot" / "user").exists()  # nothing half-downloaded


@pytest.mark.slow  # the client retries a timed-out request 5 times with backoff (~30 s)
def test_a_hub_that_does_not_answer_in_time_is_a_one_line_error(faulty, tmp_path):
    faulty.repos[("model", "user/model")].commit("main", {"config.json": StoredFile(b"{}", lfs=False)}, "config")
    faulty.stall("/user/model/resolve/", 3.0)
    assert errors(faulty, tmp_path / "hf", [("model", "user/model")], tmp_path, HF_HUB_ETAG_TIMEOUT="1") == [
        f"HubError: cannot download model user/model: {faulty.url} did not answer in time (ReadTimeout; "
        "HF_HUB_ETAG_TIMEOUT and HF_HUB_DOWNLOAD_TIMEOUT set the limits in seconds)"]


def test_a_push_is_checked_against_the_tokens_rights_before_any_work(faulty, tmp_path):
    """The token's user may write to its own namespace and its organisations' (not where its role is read); a read
    token, another namespace and a refused token are refused by `check_can_push` (which runs before training or
    sampling), and nothing is created."""
    writable = [("check", "user/mine"), ("check", "lab/shared"), ("check", "no-namespace"), ("check", "User/mine"),
                ("check", "LAB/shared")]  # namespaces compared ignoring case
    others = [("check", "someone/else"), ("check", "readers/x")]
    assert errors(faulty, tmp_path / "hf", [*writable, *others], tmp_path) == [None] * 5 + [
        f"InputError: --push-to-hub {repo}: the Hugging Face token is user's, which cannot write to the namespace "
        f"'{repo.split('/')[0]}' (it can write to 'user', 'lab')" for _, repo in others]
    assert errors(faulty, tmp_path / "hf", [("check", "user/mine")], tmp_path, HF_TOKEN=READ_TOKEN) == [
        "InputError: --push-to-hub user/mine: the Hugging Face token of user is read-only; pushing needs a write token"]
    assert errors(faulty, tmp_path / "hf", [("check", "user/mine")], tmp_path, HF_TOKEN="hf_expired") == [
        f"InputError: --push-to-hub user/mine: {faulty.url} refused the token (HTTP 401: Invalid credentials in "
        "Authorization header)"]
    assert set(faulty.repos) == {("model", "user/model")}


def test_a_hub_that_cannot_say_whose_token_it_is_does_not_stop_the_work(faulty, tmp_path):
    """whoami rate-limited (HTTP 429) or not answered in time: a warning, and the work goes on (the push at the end
    reports its own failure); whoami is asked once per process however many pushes are checked."""
    faulty.answer("/api/whoami-v2", 429, "You have been rate-limited")
    assert errors(faulty, tmp_path / "hf", [("check", "user/mine"), ("check", "lab/x")], tmp_path) == [None, None]
    faulty.faults.clear()
    assert errors(faulty, tmp_path / "hf", [("check", "user/mine"), ("check", "lab/x")], tmp_path) == [None, None]
    assert faulty.requests.count(("GET", "/api/whoami-v2")) == 1  # the answered process asked once for both checks
    faulty.stall("/api/whoami-v2", 3.0)  # no answer within HF_HUB_ETAG_TIMEOUT: a warning too, not a hang
    assert errors(faulty, tmp_path / "hf", [("check", "user/mine")], tmp_path, HF_HUB_ETAG_TIMEOUT="1") == [None]


def test_the_emulator_refuses_writes_the_hub_refuses(faulty, tmp_path):
    """What `check_can_push` predicts holds on the emulator: a read token cannot push; another namespace is refused,
    also where a repo of it exists (commits, tags, branches, deletion)."""
    root = local_dataset(tmp_path / "local")
    assert errors(faulty, tmp_path / "hf", [("push", "someone/else"), ("push", "lab/shared")], root) == [
        f"HubError: cannot push dataset someone/else: {faulty.url} refused the token (HTTP 403: You don't have the "
        f'rights to create a dataset under the namespace "someone"); the local files at {root} are intact', None]
    assert errors(faulty, tmp_path / "hf", [("push", "user/read")], root, HF_TOKEN=READ_TOKEN) == [
        f"HubError: cannot push dataset user/read: {faulty.url} refused the token (HTTP 403: Authorization error: "
        f"this token has read rights only); the local files at {root} are intact"]
    assert faulty.repo("dataset", "lab/shared") is not None and faulty.repo("dataset", "someone/else") is None
    faulty.repos[("model", "someone/open")] = Repo("model", "someone/open", private=False)
    before = faulty.repo("model", "someone/open").commit("main", {"x.txt": StoredFile(b"x", lfs=False)}, "x").oid
    faulty.repo("model", "someone/open").tags["v0"] = before
    code = """
from huggingface_hub import CommitOperationDelete, HfApi, constants
from huggingface_hub.errors import HfHubHTTPError
from huggingface_hub.utils import build_hf_headers, get_session, hf_raise_for_status
api, repo = HfApi(), "someone/open"
lfs = {"operation": "upload", "transfers": ["basic"], "objects": [{"oid": "0" * 64, "size": 1}]}
batch = f"{constants.ENDPOINT}/{repo}.git/info/lfs/objects/batch"
writes = {"upload": lambda: api.upload_file(path_or_fileobj=b"y", path_in_repo="y.txt", repo_id=repo),  # preupload
          "commit": lambda: api.create_commit(repo, [CommitOperationDelete("x.txt")], commit_message="rm"),
          "lfs": lambda: hf_raise_for_status(get_session().post(batch, headers=build_hf_headers(), json=lfs)),
          "tag": lambda: api.create_tag(repo, tag="v1"),
          "untag": lambda: api.delete_tag(repo, tag="v0"),
          "branch": lambda: api.create_branch(repo, branch="b"),
          "delete": lambda: api.delete_repo(repo)}
for name, write in writes.items():
    try:
        write()
        print(name, "written")
    except HfHubHTTPError as e:
        print(name, e.response.status_code)
"""
    result = run([sys.executable, "-c", code], hub_env(faulty, tmp_path / "hf"))
    assert result.stdout.split() == [w for name in ("upload", "commit", "lfs", "tag", "untag", "branch", "delete")
                                     for w in (name, "403")]
    stored = faulty.repo("model", "someone/open")  # another user's repo: no write reached it
    assert stored.branches == {"main": before} and stored.tags == {"v0": before}


def test_a_push_whose_files_cannot_be_staged_is_a_one_line_error(faulty, tmp_path):
    """The disk fills while the files are staged (injected: no hard links, as across file systems, and a copy that
    fails with ENOSPC): one line, nothing created on the Hub, no staging folder left."""
    root = local_dataset(tmp_path / "local")
    code = CALLS.split("calls = ")[0] + """
import errno, os, shutil
def no_link(src, dst, **_):
    raise OSError(errno.EXDEV, "Invalid cross-device link")
def full(src, dst, **_):
    raise OSError(errno.ENOSPC, "No space left on device")
os.link, shutil.copy2 = no_link, full
try:
    push("user/staging")
except HubError as e:
    print(e)
"""
    result = run([sys.executable, "-c", code.replace("import SD2AILError", "import HubError"), "[]", root],
                 hub_env(faulty, tmp_path / "hf"))
    assert result.stdout.strip().splitlines()[-1] == (
        "cannot push dataset user/staging: staging its files for the upload failed ([Errno 28] No space left on "
        f"device); the local files at {root} are intact")
    assert faulty.repo("dataset", "user/staging") is None
    assert [p.name for p in tmp_path.iterdir()] == ["local"]  # the staging folder beside root is gone


def test_a_push_stages_its_files_beside_the_dataset(faulty, tmp_path):
    """Staged on the dataset's own file system: every staged data file is a hard link to the dataset's."""
    root = local_dataset(tmp_path / "local")
    code = CALLS.split("calls = ")[0] + """
import os
from lerobot_sd2ail import hub
real_upload = hub.HfApi.upload_folder
def upload_folder(self, *, folder_path, **kwargs):
    staged = Path(folder_path)
    print(json.dumps([str(staged.parent.parent), all(os.path.samefile(f, Path(sys.argv[2]) / f.relative_to(staged))
                      for f in staged.rglob("*.parquet"))]))
    return real_upload(self, folder_path=folder_path, **kwargs)
hub.HfApi.upload_folder = upload_folder
push("user/linked")
"""
    result = run([sys.executable, "-c", code, "[]", root], hub_env(faulty, tmp_path / "hf"))
    assert json.loads(result.stdout.strip().splitlines()[0]) == [str(tmp_path), True]
    assert faulty.repo("dataset", "user/linked") is not None
