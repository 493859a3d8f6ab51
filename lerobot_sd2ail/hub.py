"""Hugging Face Hub: checkpoints by Hub id, dataset push/pull, the push check, one-line errors.

Nothing here talks to huggingface.co directly: every call goes through `huggingface_hub` to the configured endpoint
(`HF_ENDPOINT`), and cards are validated by that endpoint when they are committed (`RepoCard.validate()`, which
posts to huggingface.co whatever the endpoint, is never called).
"""

from __future__ import annotations

import functools
import logging
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import requests
from draccus.utils import DraccusException
from huggingface_hub import HfApi, constants, get_token, snapshot_download
from huggingface_hub.errors import (
    EntryNotFoundError,
    GatedRepoError,
    HfHubHTTPError,
    HFValidationError,
    LocalEntryNotFoundError,
    OfflineModeIsEnabled,
    RepositoryNotFoundError,
    RevisionNotFoundError,
)
from huggingface_hub.utils import build_hf_headers, get_session, hf_raise_for_status, validate_repo_id
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION
from lerobot.utils.constants import HF_LEROBOT_HOME

from lerobot_sd2ail import internals, synthetic
from lerobot_sd2ail.checkpoint_extras import checkpoint_summary, export_pseudo_experts
from lerobot_sd2ail.datasets import INFO_PATH, DatasetValidationError, is_lerobot_dataset, read_json
from lerobot_sd2ail.errors import CheckpointError, HubError, InputError, plugin_error_in_chain

if TYPE_CHECKING:
    from lerobot_sd2ail.protocols import TrainedPolicy

logger = logging.getLogger(__name__)


def _reason(e: BaseException, endpoint: str) -> str:
    """Why a Hub call failed, in words (the client wraps a failed request of a download in LocalEntryNotFoundError)."""
    if isinstance(e, LocalEntryNotFoundError) and e.__cause__ is not None:
        return _reason(e.__cause__, endpoint)
    if isinstance(e, HfHubHTTPError) and not isinstance(e, LocalEntryNotFoundError):
        status = e.response.status_code if e.response is not None else None
        server = (e.server_message or "").strip().replace("\n", " ")
        if isinstance(e, RepositoryNotFoundError) and not isinstance(e, GatedRepoError) and not get_token():
            # the Hub's 401 to a missing or private repo
            return (f"the repository does not exist on {endpoint}, or it is private and there is no Hugging Face token "
                    "(check the id; set HF_TOKEN or run `hf auth login`)")
        if status in (401, 403) and not get_token():
            return "no Hugging Face token (set HF_TOKEN or run `hf auth login`)"
        if status in (401, 403):
            return f"{endpoint} refused the token (HTTP {status}: {server})"
        if isinstance(e, RepositoryNotFoundError):
            return f"the repository does not exist on {endpoint} (check the id; a private repo needs a token)"
        if isinstance(e, RevisionNotFoundError):
            return f"the revision does not exist on {endpoint}"
        if isinstance(e, EntryNotFoundError):
            return f"the file does not exist on {endpoint}"
        return f"{endpoint} answered HTTP {status}: {server or e}"
    if isinstance(e, OfflineModeIsEnabled):
        return "HF_HUB_OFFLINE is set"
    if isinstance(e, requests.Timeout):
        return (f"{endpoint} did not answer in time ({type(e).__name__}; HF_HUB_ETAG_TIMEOUT and "
                "HF_HUB_DOWNLOAD_TIMEOUT set the limits in seconds)")
    if isinstance(e, requests.ConnectionError):
        return f"lost the connection to {endpoint} ({type(e).__name__})"
    return str(e).splitlines()[0]


@contextmanager
def hub_errors(action: str, local: Path | str | None = None) -> Iterator[None]:
    """Re-raise Hub and connection failures of `action` (e.g. "push dataset user/x") as a one-line HubError."""
    endpoint = constants.ENDPOINT
    intact = f"; the local files at {local} are intact" if local is not None else ""
    try:
        yield
    except (HfHubHTTPError, OfflineModeIsEnabled, requests.ConnectionError, requests.Timeout) as e:
        raise HubError(f"cannot {action}: {_reason(e, endpoint)}{intact}") from e


# ---------------------------------------------------------------- checkpoints
def checkpoint_dir(spec: str) -> tuple[Path, str]:
    """(local pretrained_model folder, a description) for a local checkpoint folder or a Hub model id; its config.json
    is read (and checked) by `read_policy_config`."""
    path = Path(spec)
    if path.is_dir():
        path = internals.policy_dir(path)
        return path, str(path)  # as given, never made absolute (it goes into what is pushed)
    try:
        with hub_errors(f"download model {spec}"):
            local = Path(snapshot_download(spec, repo_type="model", allow_patterns=["*.json", "*.safetensors", "*.md"]))
    except HFValidationError as e:
        raise CheckpointError(f"--policy.path {spec} is neither a local checkpoint folder nor a Hub model id") from e
    return local, f"{spec}@{local.name}"


def read_policy_config(directory: Path, spec: str | Path) -> PreTrainedConfig:
    """The LeRobot policy config of `directory` (a CheckpointError naming `spec` when config.json is not one)."""
    path = directory / "config.json"
    if not path.is_file():
        raise CheckpointError(f"--policy.path {spec} has no config.json (pass a pretrained_model folder)")
    raw = read_json(path, CheckpointError)
    if not isinstance(raw, dict) or "type" not in raw:
        raise CheckpointError(f"--policy.path {spec}: its config.json is not a LeRobot policy config (no 'type')")
    try:
        return PreTrainedConfig.from_pretrained(directory)
    except DraccusException as e:
        plugin_error = plugin_error_in_chain(e)
        if plugin_error is not None:
            raise plugin_error from None
        problem = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise CheckpointError(f"--policy.path {spec}: its config.json is not a policy config this lerobot reads "
                              f"({problem})") from None


def push_pseudo_export(policy: TrainedPolicy, output_dir: Path) -> None:
    """At the end of training (with push_to_hub): export the final buffer to <output_dir>/pseudo_experts and push it."""
    repo_id = policy.config.pseudo_export_repo_id
    if repo_id is None:
        return
    source = f"`{policy.config.repo_id}` (lerobot-train output `{output_dir}`)"
    root = export_pseudo_experts(policy, Path(output_dir) / synthetic.EXPORT_DIR, source, checkpoint_summary(policy))
    if root is None:
        logger.warning("sd2ail: the pseudo-expert buffer is empty: nothing pushed to %s", repo_id)
        return
    push_dataset(root, repo_id, policy.config.private)


# ---------------------------------------------------------------- datasets
def check_can_push(what: str, repo_id: str | None, private_dataset: bool = False) -> None:
    """Before work whose result is to be pushed to `repo_id` (`what` names the option): the Hub is online, a token is
    set, and the Hub says it may write to the repo's namespace (its user's, or an organisation's where the user's role
    is not read; a fine-grained token's scopes are left to the Hub); with `private_dataset`, the dataset repo is new or
    private. A Hub that does not answer whoami (a rate limit, an outage) is only a warning: the push at the end reports
    its own failure."""
    if constants.HF_HUB_OFFLINE:
        raise InputError(f"{what}: HF_HUB_OFFLINE is set, so nothing can be pushed")
    token = get_token()
    if not token:
        raise InputError(f"{what}: no Hugging Face token (set HF_TOKEN or run `hf auth login`)")
    try:
        me = _whoami(constants.ENDPOINT, token)
    except HfHubHTTPError as e:
        if e.response is not None and e.response.status_code == 401:
            raise InputError(f"{what}: {_reason(e, constants.ENDPOINT)}") from e
        logger.warning("sd2ail: cannot check the Hugging Face token for %s (%s); going on", what,
                       _reason(e, constants.ENDPOINT))
        return
    except (requests.RequestException, OfflineModeIsEnabled, ValueError) as e:  # no answer, or no JSON
        logger.warning("sd2ail: cannot check the Hugging Face token for %s (%s); going on", what, type(e).__name__)
        return
    user = me.get("name", "?")
    if me.get("auth", {}).get("accessToken", {}).get("role") == "read":
        raise InputError(f"{what}: the Hugging Face token of {user} is read-only; pushing needs a write token")
    orgs = [org for org in me.get("orgs", []) if org.get("name") and org.get("roleInOrg") != "read"]
    namespaces = [user, *(org["name"] for org in orgs)]
    namespace = repo_id.split("/")[0] if repo_id and "/" in repo_id else user  # no namespace: the user's own
    if namespace.casefold() not in {n.casefold() for n in namespaces}:  # ignoring case: a wrong refusal costs a run
        raise InputError(f"{what}: the Hugging Face token is {user}'s, which cannot write to the namespace "
                         f"{namespace!r} (it can write to {', '.join(map(repr, namespaces))})")
    if private_dataset and repo_id:
        with hub_errors(f"check the dataset repo {repo_id}"):
            _refuse_public(HfApi(), repo_id, what)


def _refuse_public(api: HfApi, repo_id: str, what: str) -> None:
    """An InputError if the dataset repo exists and is public (a private push must not land in it)."""
    try:
        public = not api.repo_info(repo_id, repo_type="dataset").private
    except RepositoryNotFoundError:
        return
    if public:
        raise InputError(f"{what}: the dataset repo {repo_id} exists and is public, and --private asks for a private "
                         "one; nothing was uploaded (make it private on the Hub first, or push without --private)")


@functools.lru_cache(maxsize=4)
def _whoami(endpoint: str, token: str) -> dict[str, Any]:
    """The Hub's whoami-v2 answer for `token`, asked once per process (the Hub rate-limits it) and, unlike
    `HfApi.whoami`, with a time limit (HF_HUB_ETAG_TIMEOUT)."""
    answer = get_session().get(f"{endpoint}/api/whoami-v2", headers=build_hf_headers(token=token),
                               timeout=constants.HF_HUB_ETAG_TIMEOUT)
    hf_raise_for_status(answer)
    return answer.json()


def push_dataset(root: Path, repo_id: str, private: bool | None = None) -> str:
    """Upload a local pseudo-expert LeRobotDataset, its card rendered for `repo_id`, and tag LeRobot's codebase version.

    Like `LeRobotDataset.push_to_hub`, minus its `RepoCard.validate()` call, and with the tag on this upload's commit;
    stale remote data/meta files are deleted. A repo this call created is deleted again if the upload fails, so a
    failed first push leaves no empty repo (unless the Hub is unreachable by then; a warning says so).
    """
    with hub_errors(f"push dataset {repo_id}", local=root), _staged_with_card(root, repo_id) as staged:
        api = HfApi()
        created = _create_dataset_repo(api, repo_id, private)
        if private and not created:
            _refuse_public(api, repo_id, f"push dataset {repo_id}")
        try:
            commit = api.upload_folder(repo_id=repo_id, repo_type="dataset", folder_path=staged,
                                       commit_message="Upload SD2AIL pseudo-expert dataset",
                                       delete_patterns=["data/*", "meta/*"])
        except BaseException:
            if created:
                _delete_new_repo(api, repo_id)
            raise
        with suppress(RevisionNotFoundError):
            api.delete_tag(repo_id, tag=CODEBASE_VERSION, repo_type="dataset")
        api.create_tag(repo_id, tag=CODEBASE_VERSION, revision=commit.oid, repo_type="dataset")
    logger.info("sd2ail: pushed %s to %s", root, commit.commit_url)
    return commit.oid


@contextmanager
def _staged_with_card(root: Path, repo_id: str) -> Iterator[Path]:
    """The dataset's files (hard links where the file system allows, else copies; no images/) beside a README.md
    card naming `repo_id`, in a temporary folder (`_staging_folder`); `root` itself is left as it is."""
    def link_or_copy(src: str, dst: str) -> None:
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)

    card = str(synthetic.dataset_card_for(root, repo_id))
    def failed(e: OSError) -> HubError:
        reason = str(e.args[0][0][2]) if isinstance(e, shutil.Error) else str(e)  # copytree's first failure
        return HubError(f"cannot push dataset {repo_id}: staging its files for the upload failed ({reason}); the "
                        f"local files at {root} are intact")

    try:
        folder = _staging_folder(root)
    except OSError as e:
        raise failed(e) from e
    with folder as tmp:
        staged = Path(tmp) / "dataset"  # not root.name: "" for `--root .`
        try:
            shutil.copytree(root, staged, copy_function=link_or_copy, ignore=shutil.ignore_patterns("images"))
            (staged / "README.md").unlink(missing_ok=True)  # a link: writing through it would change root's card
            (staged / "README.md").write_text(card, encoding="utf-8")
        except OSError as e:
            raise failed(e) from e
        yield staged


def _staging_folder(root: Path) -> tempfile.TemporaryDirectory:
    """A hidden temporary folder beside `root` (on its file system, so hard links work), or the system's where root's
    parent cannot hold one."""
    try:
        return tempfile.TemporaryDirectory(prefix=f".{root.resolve().name}.push-", dir=root.resolve().parent,
                                           ignore_cleanup_errors=True)
    except OSError:
        return tempfile.TemporaryDirectory(prefix="sd2ail-push-", ignore_cleanup_errors=True)


def _create_dataset_repo(api: HfApi, repo_id: str, private: bool | None) -> bool:
    """Create the dataset repo; False if it already existed."""
    try:
        api.create_repo(repo_id, repo_type="dataset", private=private, exist_ok=False)
    except HfHubHTTPError as e:
        if e.response is None or e.response.status_code != 409:
            raise
        return False
    return True


def _delete_new_repo(api: HfApi, repo_id: str) -> None:
    try:
        api.delete_repo(repo_id, repo_type="dataset")
    except (HfHubHTTPError, requests.ConnectionError, requests.Timeout) as e:
        logger.warning("sd2ail: could not delete the dataset repo %s this failed push created (%s)", repo_id,
                        type(e).__name__)


def compatible_revision(repo_id: str) -> str:
    """LeRobot's `get_safe_version` for this codebase version; a repo without a codebase-version tag, or tagged only
    with formats this lerobot cannot read, is a one-line HubError naming its tags."""
    from lerobot.datasets.backward_compatibility import CompatibilityError, ForwardCompatibilityError
    from lerobot.datasets.utils import get_repo_versions, get_safe_version

    try:
        return get_safe_version(repo_id, CODEBASE_VERSION)
    except RevisionNotFoundError as e:  # lerobot's "must be tagged with a codebase version", with no HTTP response
        raise HubError(f"cannot download dataset {repo_id}: it has no codebase-version tag (LeRobot datasets are "
                       f"tagged with the version they are written in, e.g. {CODEBASE_VERSION})") from e
    except (CompatibilityError, NotImplementedError) as e:  # NotImplementedError: lerobot's message for pre-v2.1 tags
        versions = sorted(set(get_repo_versions(repo_id)))  # branches and tags
        if isinstance(e, ForwardCompatibilityError):
            fix = "upgrade lerobot"
        elif any((v.major, v.minor) == (2, 1) for v in versions):
            fix = f"convert it: python -m lerobot.datasets.v30.convert_dataset_v21_to_v30 --repo-id={repo_id}"
        else:
            fix = "this lerobot has no converter from it; convert it to v2.1 with an older lerobot first"
        formats = "a format" if len(versions) == 1 else "formats"
        raise HubError(f"cannot download dataset {repo_id}: it is tagged {', '.join(f'v{v}' for v in versions)}, "
                       f"{formats} this lerobot (codebase {CODEBASE_VERSION}) cannot read; {fix}") from e


def download_dataset(repo_id: str) -> Path:
    """$HF_LEROBOT_HOME/<repo_id>: the local copy if one is there, else the Hub repo at LeRobot's codebase-version tag,
    downloaded into a temporary folder beside it and then moved into place (an existing folder is never written to)."""
    try:
        validate_repo_id(repo_id)
    except HFValidationError as e:
        raise DatasetValidationError(f"dataset {repo_id} is neither a local folder nor a Hub dataset id") from e
    root = HF_LEROBOT_HOME / repo_id
    if is_lerobot_dataset(root):
        return root
    if root.exists():
        raise DatasetValidationError(f"{root} exists but is not a LeRobotDataset (no {INFO_PATH}); move it away "
                                     f"to download {repo_id} there")
    with hub_errors(f"download dataset {repo_id}"):
        revision = compatible_revision(repo_id)
        root.parent.mkdir(parents=True, exist_ok=True)
        partial = Path(tempfile.mkdtemp(prefix=f".{root.name}.download-", dir=root.parent))
        try:
            snapshot_download(repo_id, repo_type="dataset", revision=revision, local_dir=partial)
            partial.rename(root)
        finally:
            shutil.rmtree(partial, ignore_errors=True)
    return root


def dataset_root(spec: str) -> Path:
    """The folder of a dataset given as a local folder or as a Hub dataset id (`download_dataset`)."""
    return Path(spec) if Path(spec).is_dir() else download_dataset(spec)


def load_pseudo_seed(policy: TrainedPolicy) -> synthetic.PseudoExperts | None:
    """The dataset of `--policy.pseudo_seed_dataset` (local folder or Hub id), validated against the policy's task.

    Seeded samples keep their confidence; their generating step belongs to another run, so it becomes UNKNOWN_STEP.
    """
    spec = policy.config.pseudo_seed_dataset
    if spec is None:
        return None
    root = dataset_root(spec)
    data = synthetic.read_pseudo_expert_dataset(root, policy.config.env_task, policy.config.env_task_kwargs)
    data.generated_at_step = np.full(len(data), synthetic.UNKNOWN_STEP, dtype=np.int64)
    return data
