"""Hub round trips over real HTTP: the real huggingface_hub client, in real lerobot-train / lerobot-eval /
lerobot-sd2ail processes, against the in-memory Hub of tests/hub_emulator.py. Checkpoints pushed by lerobot-train,
synthetic pseudo-expert datasets out and back in, and the failures a user meets (unknown repo, no token, a server that
dies mid-upload). Each download goes to a fresh, empty Hugging Face cache."""

import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import DEMO_REPO_ID, NETGUARD_LOG, local_files
from hub_emulator import TOKEN, HubEmulator
from hub_storage import Repo
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from safetensors.torch import load_file, save_file
from test_train import TINY

from lerobot_sd2ail.cli import main
from lerobot_sd2ail.datasets import load_expert_arrays
from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy
from lerobot_sd2ail.synthetic import (
    UNKNOWN_STEP,
    PseudoExperts,
    dataset_card_for,
    read_pseudo_expert_dataset,
    write_pseudo_expert_dataset,
)

BIN = Path(sys.executable).parent
MODEL, BUFFER, SYNTH, SEEDED = "user/sd2ail-hopper", "user/hopper-buffer", "user/hopper-synth", "user/seeded"
TRAIN = [a for a in TINY if "push_to_hub" not in a] + ["--policy.push_to_hub=true", "--dataset.episodes=[0]"]
EVAL_LENGTH = "--env.episode_length=100"  # the same short evaluation in lerobot-train and lerobot-eval
FRAME_KEYS = ("observation.state", "action", "confidence", "generated_at_step", "timestamp", "frame_index",
              "episode_index", "index", "task_index")


def hub_env(hub: HubEmulator, home: Path, token: bool = True) -> dict[str, str]:
    """A process environment that talks to `hub`, with its own empty Hugging Face cache under `home`."""
    env = {k: v for k, v in os.environ.items() if k not in ("HF_HUB_OFFLINE", "HF_TOKEN", "HF_LEROBOT_HOME")}
    env |= {"HF_ENDPOINT": hub.url, "HF_HOME": str(home), "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    return env | ({"HF_TOKEN": TOKEN} if token else {})


def run(args: list, env: dict[str, str], check: bool = True) -> subprocess.CompletedProcess:
    out = subprocess.run([str(a) for a in args], env=env, capture_output=True, text=True, timeout=600)
    if check and out.returncode != 0:
        raise AssertionError(out.stdout[-3000:] + out.stderr[-5000:])
    return out


def error_line(result: subprocess.CompletedProcess) -> str:
    """The one error line a failing lerobot-sd2ail prints last (after its progress bar), with no traceback."""
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    return result.stderr.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def pushed(hopper_demos, hub, tmp_path_factory) -> tuple[Path, str]:
    """A tiny real lerobot-train run with --policy.push_to_hub=true and the pseudo-expert export: (output dir, log)."""
    out = tmp_path_factory.mktemp("push") / "run"
    args = [*TRAIN, f"--dataset.repo_id={DEMO_REPO_ID}", f"--dataset.root={hopper_demos}", "--steps=80",
            "--save_freq=80", "--eval_freq=80", "--eval.n_episodes=1", "--eval.batch_size=1", EVAL_LENGTH,
            f"--output_dir={out}", f"--policy.repo_id={MODEL}", "--policy.pseudo_export=true",
            f"--policy.pseudo_export_repo_id={BUFFER}"]
    result = run([BIN / "lerobot-train", *args], hub_env(hub, tmp_path_factory.mktemp("hf")))
    return out, result.stdout + result.stderr


@pytest.fixture(scope="module")
def synthesized(pushed, hub, tmp_path_factory) -> Path:
    """`lerobot-sd2ail synthesize` from the pushed Hub id, pushed back as a dataset: the local dataset root."""
    root = tmp_path_factory.mktemp("synth") / "hopper-synth"
    run([BIN / "lerobot-sd2ail", "synthesize", f"--policy.path={MODEL}", "--num-samples", "300", "--repo-id", SYNTH,
         "--root", root, "--seed", "1", "--push-to-hub"], hub_env(hub, tmp_path_factory.mktemp("hf")))
    return root


DOWNLOAD = f"""
import json, sys, torch
from pathlib import Path
from huggingface_hub import hf_hub_download
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from safetensors.torch import load_file, save_file
from lerobot_sd2ail import SD2AILPolicy

out = Path(sys.argv[1])
policy = SD2AILPolicy.from_pretrained({MODEL!r})
save_file({{"action": policy.select_action({{"observation.state": load_file(sys.argv[2])["obs"]}})}}, out / "act")
ds = LeRobotDataset({SYNTH!r})
frames = [ds[i] for i in range(len(ds))]
save_file({{k: torch.stack([f[k] for f in frames]) for k in {FRAME_KEYS!r}}}, out / "frames")
files = {{"model_file": hf_hub_download({MODEL!r}, "model.safetensors"), "dataset_root": str(ds.root),
          "actions": str(out / "act"), "frames": str(out / "frames")}}
(out / "files.json").write_text(json.dumps(files))
"""


@pytest.fixture(scope="module")
def downloaded(synthesized, hub, hopper_demos, tmp_path_factory) -> tuple[dict[str, str], Path]:
    """One anonymous process with an empty cache: SD2AILPolicy.from_pretrained(MODEL) acting on 32 expert
    observations, and every frame of LeRobotDataset(SYNTH). Returns (paths it wrote, its cache folder)."""
    out, cache = tmp_path_factory.mktemp("download"), tmp_path_factory.mktemp("hf")
    obs = torch.from_numpy(load_expert_arrays(DEMO_REPO_ID, hopper_demos).observations[:32])
    save_file({"obs": obs}, str(out / "obs"))
    run([sys.executable, "-c", DOWNLOAD, out, out / "obs"], hub_env(hub, cache, token=False))
    return json.loads((out / "files.json").read_text()), cache


@pytest.fixture(scope="module")
def seeded_run(hopper_demos, hub, synthesized, tmp_path_factory):
    """A run that seeds its pseudo buffer from SYNTH on a Hub that dies while the final model push commits."""
    dying = HubEmulator().start()
    dying.repos[("dataset", SYNTH)] = hub.repo("dataset", SYNTH)
    dying.die_during("POST", f"/api/models/{SEEDED}/commit/")
    out = tmp_path_factory.mktemp("seeded") / "run"
    args = [*TRAIN, f"--dataset.repo_id={DEMO_REPO_ID}", f"--dataset.root={hopper_demos}", "--steps=60",
            "--save_freq=60", "--eval_freq=0", f"--output_dir={out}", f"--policy.repo_id={SEEDED}",
            f"--policy.pseudo_seed_dataset={SYNTH}", "--policy.pseudo_export=true"]
    result = run([BIN / "lerobot-train", *args], hub_env(dying, tmp_path_factory.mktemp("hf")), check=False)
    yield out, result, dying
    dying.stop()


@pytest.mark.slow
def test_lerobot_train_pushes_weights_processors_and_a_rendered_card(pushed, hub):
    out, log = pushed
    local = out / "checkpoints" / "last" / "pretrained_model"
    remote = hub.files("model", MODEL)
    assert set(remote) == set(local_files(local)) | {"README.md", ".gitattributes"}
    assert all(remote[name] == content for name, content in local_files(local).items())  # byte-identical
    buffers = (out / "checkpoints" / "last" / "sd2ail_state" / "buffers.safetensors").read_bytes()
    stored = [path for repo in hub.repos.values() for commit in repo.commits.values() for path in commit.files]
    assert not [p for p in stored if "sd2ail_state" in p or "training_state" in p or "buffers" in p]
    assert buffers not in hub.lfs_objects.values()
    card = remote["README.md"].decode()
    assert "{{" not in card and "{%" not in card and "}}" not in card
    summary = json.loads(remote["sd2ail_summary.json"])
    avg = float(re.search(r"Suite overall aggregated: \{'avg_sum_reward': ([-0-9.e]+)", log).group(1))
    frames = summary["expert"]["frames"]
    for text in ("library_name: lerobot", f"datasets:\n- {DEMO_REPO_ID}", "# SD2AIL policy for Hopper-v5",
                 "Li et al., 2025", f"`{DEMO_REPO_ID}`: 1 trajectory ({frames} frames; episodes [0])",
                 "80 of 80 lerobot-train steps: 80 env steps", f"{summary['tau']:.6g} over {frames} frames",
                 f"Average return **{avg:.2f}** over 1 episode (", "evaluation at step 80", "seed 3 + i",
                 "| `--policy.use_pseudo_experts` | `true` |", "| `--policy.discriminator_type` | `diffusion` |",
                 f'SD2AILPolicy.from_pretrained("{MODEL}")', f"lerobot-eval --policy.path={MODEL}", f"`{BUFFER}`"):
        assert text in card, text
    assert "eval_actor" not in card  # no weight average: the online actor is the only one
    assert ("POST", "/api/validate-yaml") in hub.requests  # the card was validated by the endpoint, not huggingface.co


@pytest.mark.slow
def test_clean_download_gives_identical_weights_and_actions(pushed, downloaded, hopper_demos):
    local = pushed[0] / "checkpoints" / "last" / "pretrained_model"
    files, cache = downloaded
    model_file = Path(files["model_file"])
    assert model_file.is_relative_to(cache) and model_file.read_bytes() == (local / "model.safetensors").read_bytes()
    obs = torch.from_numpy(load_expert_arrays(DEMO_REPO_ID, hopper_demos).observations[:32])
    expected = SD2AILPolicy.from_pretrained(local).select_action({"observation.state": obs})
    assert torch.equal(load_file(files["actions"])["action"], expected)


@pytest.mark.slow
def test_lerobot_eval_of_the_hub_id_reproduces_the_training_eval(pushed, hub, tmp_path):
    run([BIN / "lerobot-eval", f"--policy.path={MODEL}", "--env.type=mujoco", "--env.task=Hopper-v5",
         "--env.render_every=0", EVAL_LENGTH, "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu",
         "--seed=3", f"--output_dir={tmp_path / 'eval'}"], hub_env(hub, tmp_path / "hf", token=False))
    assert (tmp_path / "hf" / "hub" / f"models--{MODEL.replace('/', '--')}").is_dir()  # downloaded, not local
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    train_avg = float(re.search(r"Suite overall aggregated: \{'avg_sum_reward': ([-0-9.e]+)", pushed[1]).group(1))
    assert info["overall"]["n_episodes"] == 1
    assert info["overall"]["avg_sum_reward"] == pytest.approx(train_avg, rel=1e-6)  # same seed, same weights


@pytest.mark.slow
def test_pseudo_experts_exported_at_checkpoints_and_pushed(pushed, hub):
    out = pushed[0]
    final, at_checkpoint = out / "pseudo_experts", out / "checkpoints" / "last" / "pseudo_experts"
    remote = hub.files("dataset", BUFFER)
    assert remote.pop(".gitattributes") and remote == local_files(final)
    assert hub.repo("dataset", BUFFER).tags == {"v3.0": hub.repo("dataset", BUFFER).branches["main"]}
    data = read_pseudo_expert_dataset(final, "Hopper-v5")
    state = load_file(str(out / "checkpoints" / "last" / "sd2ail_state" / "buffers.safetensors"))
    model = load_file(str(out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"))
    x, info = state["pseudo.data"], state["pseudo.info"]  # by hand: s = z std + mean, a = low + (u + 1)(high - low)/2
    low, high = model["action_low"], model["action_high"]
    expected = {"observations": x[:, :11] * model["obs_std"] + model["obs_mean"],
                "actions": low + (x[:, 11:] + 1) / 2 * (high - low),
                "confidence": info[:, 0].float(), "generated_at_step": info[:, 1].long()}
    assert len(data) == x.shape[0] > 0
    for field, values in expected.items():
        np.testing.assert_allclose(getattr(data, field), values.numpy(), rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(getattr(read_pseudo_expert_dataset(at_checkpoint, "Hopper-v5"), field),
                                      getattr(data, field))
    assert 50 <= data.generated_at_step.min() <= data.generated_at_step.max() <= 80  # updates start at step 50
    card = (final / "README.md").read_text()
    assert "not time series" in card and "{{" not in card and f"| Frames | {len(data)} in 1 storage chunk |" in card
    assert "| Reverse chains start from | N(0, I) |" in card


@pytest.mark.slow
def test_synthesize_from_a_hub_id_and_push(synthesized, hub):
    meta = json.loads((synthesized / "meta" / "sd2ail.json").read_text())
    summary = json.loads(hub.files("model", MODEL)["sd2ail_summary.json"])
    assert meta["source"] == f"`{MODEL}@{hub.repo('model', MODEL).branches['main']}`"
    assert meta["tau"] == summary["tau"] and meta["frames"] == 300 and meta["candidates"] >= 300
    data = read_pseudo_expert_dataset(synthesized, "Hopper-v5")
    assert len(data) == 300 and (data.confidence > meta["tau"]).all() and (data.generated_at_step == 80).all()
    remote = hub.files("dataset", SYNTH)
    assert {k: v for k, v in remote.items() if k != ".gitattributes"} == local_files(synthesized)
    assert hub.repo("dataset", SYNTH).tags == {"v3.0": hub.repo("dataset", SYNTH).branches["main"]}
    card = remote["README.md"].decode()
    for text in ("independent diffusion samples, not time series", f"{meta['tau']:.6g} (mean D of the checkpoint's",
                 f"{meta['candidates']} → 300", "| `generated_at_step` (min – max) | 80 – 80 |", f'("{SYNTH}")'):
        assert text in card, text
    assert "{{" not in card


@pytest.mark.slow
def test_push_under_another_repo_id_uploads_a_card_that_names_it(synthesized, hub, tmp_path):
    """`push --root . --repo-id` of a dataset written as another id: the card on the Hub names the pushed id (how to
    load it, how to seed a run with it); every other file is the local one, and the local card is untouched."""
    local_card = (synthesized / "README.md").read_bytes()
    pushed = subprocess.run([str(BIN / "lerobot-sd2ail"), "push", "--root", ".", "--repo-id", "user/renamed"],
                            env=hub_env(hub, tmp_path), cwd=synthesized, capture_output=True, text=True, timeout=600)
    assert pushed.returncode == 0, pushed.stderr[-3000:]
    remote = hub.files("dataset", "user/renamed")
    card = remote.pop("README.md").decode()
    assert '("user/renamed")' in card and SYNTH not in card
    local = local_files(synthesized)
    assert local.pop("README.md") == local_card and remote.pop(".gitattributes") and remote == local
    assert card == str(dataset_card_for(synthesized, "user/renamed"))


@pytest.mark.slow
def test_lerobot_dataset_loads_identical_frames_from_the_hub(synthesized, downloaded):
    files, cache = downloaded
    assert Path(files["dataset_root"]).is_relative_to(cache)
    remote = load_file(files["frames"])
    ds = LeRobotDataset(SYNTH, root=synthesized)
    frames = [ds[i] for i in range(len(ds))]
    assert len(frames) == 300
    for key in FRAME_KEYS:
        assert torch.equal(remote[key], torch.stack([f[key] for f in frames])), key


@pytest.mark.slow
def test_synthesize_from_a_local_checkpoint(pushed, synthesized, tmp_path, capsys):
    checkpoint = pushed[0] / "checkpoints" / "last"
    root = tmp_path / "local-synth"
    argv = ["synthesize", "--policy.path", str(checkpoint), "--num-samples", "50", "--repo-id", "local/s",
            "--seed", "1"]
    assert main([*argv, "--root", str(root)]) == 0
    local, from_hub = (read_pseudo_expert_dataset(r, "Hopper-v5") for r in (root, synthesized))
    for field in ("observations", "actions", "confidence"):  # same weights, seed and batches: the same samples
        np.testing.assert_array_equal(getattr(local, field), getattr(from_hub, field)[:50])
    source = json.loads((root / "meta" / "sd2ail.json").read_text())["source"]
    assert source == f"`{checkpoint / 'pretrained_model'}`"  # the path as given
    capsys.readouterr()
    assert main([*argv, "--root", str(tmp_path / "none"), "--tau", "0.999999", "--max-candidates", "1500"]) == 2
    assert "error: only 0 of 50 samples had D > tau = 0.999999 after 1500 candidates" in capsys.readouterr().err
    assert not (tmp_path / "none").exists()


@pytest.mark.slow
def test_a_run_seeds_its_pseudo_buffer_from_a_hub_dataset(seeded_run, synthesized):
    out, result, _ = seeded_run
    assert f"seeded 300 pseudo-experts from {SYNTH}" in result.stdout + result.stderr
    exported = read_pseudo_expert_dataset(out / "checkpoints" / "last" / "pseudo_experts", "Hopper-v5")
    source = read_pseudo_expert_dataset(synthesized, "Hopper-v5")
    assert len(exported) > 300 and (exported.generated_at_step[:300] == UNKNOWN_STEP).all()
    assert (exported.generated_at_step[300:] >= 50).all()
    np.testing.assert_array_equal(exported.confidence[:300], source.confidence)
    np.testing.assert_allclose(exported.observations[:300], source.observations, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(exported.actions[:300], source.actions, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_server_dying_mid_upload_is_a_clear_error_and_keeps_local_files(seeded_run):
    out, result, dying = seeded_run
    assert result.returncode != 0 and dying.dead
    last = result.stderr.strip().splitlines()[-1]
    assert re.fullmatch(rf"error: cannot push model {SEEDED}: lost the connection to "
                        rf"{re.escape(dying.url)} \(ConnectionError\); the local files at {re.escape(str(out))} are "
                        r"intact", last), last
    assert [c.message for c in dying.repo("model", SEEDED).commits.values()] == ["initial commit"]
    model = out / "checkpoints" / "last" / "pretrained_model"
    weights = (model / "model.safetensors").read_bytes()
    assert weights in dying.lfs_objects.values()  # byte for byte what reached the server before it died
    assert load_file(str(model / "model.safetensors")) and SD2AILPolicy.from_pretrained(model) is not None


@pytest.mark.slow
@pytest.mark.parametrize(("token", "problem"), [
    (True, "(check the id; a private repo needs a token)"),
    (False, "or it is private and there is no Hugging Face token (check the id; set HF_TOKEN or run `hf auth login`)"),
])
def test_unknown_repo_is_a_clear_error(hub, tmp_path, token: bool, problem: str):
    result = run([BIN / "lerobot-sd2ail", "synthesize", "--policy.path=user/no-such-model", "--num-samples", "10",
                  "--repo-id", "user/x", "--root", tmp_path / "x"], hub_env(hub, tmp_path / "hf", token), check=False)
    assert result.returncode == 1
    assert error_line(result) == (f"error: cannot download model user/no-such-model: the repository does not exist "
                                  f"on {hub.url}{' ' if token else ', '}{problem}")
    assert not (tmp_path / "x").exists()


DOWNLOAD_ONLY = """
import sys
from lerobot_sd2ail.errors import SD2AILError
from lerobot_sd2ail.hub import download_dataset
try:
    print(download_dataset(sys.argv[1]))
except SD2AILError as e:
    sys.exit(f"error: {e}")
"""


@pytest.mark.slow
def test_a_dataset_download_uses_a_local_copy_and_never_writes_into_a_folder(synthesized, hub, hopper_demos,
                                                                             tmp_path):
    """$HF_LEROBOT_HOME/<id> is also synthesize's and record's default --root: a dataset there is used as it is (also
    offline), a folder there that is no dataset is refused, and a download lands there whole."""
    env, home = hub_env(hub, tmp_path / "hf"), tmp_path / "hf" / "lerobot"
    fresh = run([sys.executable, "-c", DOWNLOAD_ONLY, SYNTH], env)
    assert fresh.stdout.strip() == str(home / SYNTH)
    downloaded = {k: v for k, v in local_files(home / SYNTH).items() if not k.startswith(".cache")}
    assert downloaded.pop(".gitattributes") and downloaded == local_files(synthesized)
    assert os.listdir(home / "user") == ["hopper-synth"]  # no partial download left beside it
    kept = home / "user" / "kept"  # a local dataset under an id whose Hub copy differs
    hub.repos[("dataset", "user/kept")] = hub.repo("dataset", SYNTH)
    shutil.copytree(hopper_demos, kept)
    before = local_files(kept)
    for offline in ({}, {"HF_HUB_OFFLINE": "1"}):
        assert run([sys.executable, "-c", DOWNLOAD_ONLY, "user/kept"], env | offline).stdout.strip() == str(kept)
    assert local_files(kept) == before
    (home / "user" / "other").mkdir()
    (home / "user" / "other" / "notes.txt").write_text("mine")
    hub.repos[("dataset", "user/other")] = hub.repo("dataset", SYNTH)
    refused = run([sys.executable, "-c", DOWNLOAD_ONLY, "user/other"], env, check=False)
    assert refused.returncode == 1 and error_line(refused) == (
        f"error: {home / 'user' / 'other'} exists but is not a LeRobotDataset (no meta/info.json); move it away to "
        "download user/other there")
    assert local_files(home / "user" / "other") == {"notes.txt": b"mine"}


V21_FIX = "convert it: python -m lerobot.datasets.v30.convert_dataset_v21_to_v30 --repo-id={repo}"


@pytest.mark.slow
@pytest.mark.parametrize("tags, problem", [
    (["v4.0"], "it is tagged v4.0, a format this lerobot (codebase v3.0) cannot read; upgrade lerobot"),
    (["v2.0", "v2.1"], f"it is tagged v2.0, v2.1, formats this lerobot (codebase v3.0) cannot read; {V21_FIX}"),
    (["v1.6"], "it is tagged v1.6, a format this lerobot (codebase v3.0) cannot read; this lerobot has no converter "
               "from it; convert it to v2.1 with an older lerobot first"),
    ([], "it has no codebase-version tag (LeRobot datasets are tagged with the version they are written in, e.g. "
         "v3.0)"),
])
def test_a_dataset_in_an_unreadable_format_is_a_clear_error(hub, tmp_path, tags, problem):
    repo_id = f"user/format-{'-'.join(tags) or 'untagged'}"
    stored = hub.repos[("dataset", repo_id)] = Repo("dataset", repo_id, private=False)
    oid = stored.commit("main", {}, "initial commit").oid
    stored.tags.update(dict.fromkeys(tags, oid))
    result = run([sys.executable, "-c", DOWNLOAD_ONLY, repo_id], hub_env(hub, tmp_path / "hf"), check=False)
    assert result.returncode == 1
    assert error_line(result) == f"error: cannot download dataset {repo_id}: {problem.format(repo=repo_id)}"
    assert not (tmp_path / "hf" / "lerobot" / repo_id).exists()


@pytest.mark.slow
@pytest.mark.parametrize(("repo_id", "token", "problem"), [
    ("user/no-token", False, "no Hugging Face token (set HF_TOKEN or run `hf auth login`)"),
    ("someone/else", True, "the Hugging Face token is user's, which cannot write to the namespace 'someone' (it can "
                           "write to 'user', 'lab')"),
])
def test_synthesize_refuses_a_push_it_cannot_make_before_it_samples(pushed, hub, tmp_path, repo_id, token, problem):
    root = tmp_path / "never"
    result = run([BIN / "lerobot-sd2ail", "synthesize", f"--policy.path={pushed[0] / 'checkpoints' / 'last'}",
                  "--num-samples", "20", "--repo-id", repo_id, "--root", root, "--push-to-hub"],
                 hub_env(hub, tmp_path / "hf", token=token), check=False)
    assert result.returncode == 2
    assert error_line(result) == f"error: --push-to-hub {repo_id}: {problem}"
    assert not root.exists() and hub.repo("dataset", repo_id) is None


@pytest.mark.slow
def test_lerobot_train_refuses_a_pseudo_export_it_cannot_push_before_it_trains(hopper_demos, hub, tmp_path):
    out = tmp_path / "run"
    args = [*TRAIN, f"--dataset.repo_id={DEMO_REPO_ID}", f"--dataset.root={hopper_demos}", "--steps=80",
            f"--output_dir={out}", "--policy.repo_id=user/never-trained", "--policy.pseudo_export=true",
            "--policy.pseudo_export_repo_id=someone/buffer"]
    result = run([BIN / "lerobot-train", *args], hub_env(hub, tmp_path / "hf"), check=False)
    assert result.returncode == 1
    assert error_line(result) == ("error: --policy.pseudo_export_repo_id=someone/buffer pushes the pseudo-experts at "
                                  "the end of training: the Hugging Face token is user's, which cannot write to the "
                                  "namespace 'someone' (it can write to 'user', 'lab')")
    assert not (out / "checkpoints").exists() and "Training:" not in result.stderr


@pytest.mark.slow
def test_a_private_push_into_an_existing_public_repo_is_refused_before_any_work(pushed, synthesized, hub, tmp_path):
    """synthesize --push-to-hub --private refuses before it samples, push before it uploads."""
    repo_id, env = "user/public-already", hub_env(hub, tmp_path / "hf")
    stored = hub.repos[("dataset", repo_id)] = Repo("dataset", repo_id, private=False)
    head = stored.commit("main", {"README.md": b"mine"}, "initial commit").oid
    problem = (f"the dataset repo {repo_id} exists and is public, and --private asks for a private one; nothing was "
               "uploaded (make it private on the Hub first, or push without --private)")
    root = tmp_path / "never"
    result = run([BIN / "lerobot-sd2ail", "synthesize", f"--policy.path={pushed[0] / 'checkpoints' / 'last'}",
                  "--num-samples", "20", "--repo-id", repo_id, "--root", root, "--push-to-hub", "--private"], env,
                 check=False)
    assert result.returncode == 2 and error_line(result) == f"error: --push-to-hub {repo_id}: {problem}"
    assert not root.exists()
    result = run([BIN / "lerobot-sd2ail", "push", "--root", synthesized, "--repo-id", repo_id, "--private"], env,
                 check=False)
    assert result.returncode == 2 and error_line(result) == f"error: push dataset {repo_id}: {problem}"
    assert stored.branches["main"] == head and not stored.private


@pytest.mark.slow
def test_a_failed_first_push_leaves_no_repo_and_push_retries_it(pushed, hub, tmp_path):
    """The commit fails (HTTP 500): the new repo is deleted again, the dataset is kept, and `push` uploads it."""
    root, repo_id = tmp_path / "my retry", "user/retry"  # a space the retry command must quote
    hub.fail_once("POST", f"/api/datasets/{repo_id}/commit/", 500)
    env = hub_env(hub, tmp_path / "hf")
    result = run([BIN / "lerobot-sd2ail", "synthesize", f"--policy.path={pushed[0] / 'checkpoints' / 'last'}",
                  "--num-samples", "20", "--repo-id", repo_id, "--root", root, "--push-to-hub", "--private"], env,
                 check=False)
    assert result.returncode == 1
    assert error_line(result) == (f"error: cannot push dataset {repo_id}: {hub.url} answered HTTP 500: emulated "
                                  f"failure of POST /api/datasets/{repo_id}/commit/main; the local files at {root} are "
                                  f"intact; retry the upload with `lerobot-sd2ail push --root '{root}' --repo-id "
                                  f"{repo_id} --private`")
    assert hub.repo("dataset", repo_id) is None and ("DELETE", "/api/repos/delete") in hub.requests
    written = local_files(root)
    hint = shlex.split(error_line(result).split("`")[1])  # the retry command exactly as printed
    retry = run([BIN / hint[0], *hint[1:]], env)
    assert f"pushed 20 pseudo-experts of Hopper-v5 from {root} to the dataset {repo_id}" in retry.stdout
    remote = hub.files("dataset", repo_id)
    assert remote.pop(".gitattributes") and remote == written == local_files(root)
    assert hub.repo("dataset", repo_id).private
    assert hub.repo("dataset", repo_id).tags == {"v3.0": hub.repo("dataset", repo_id).branches["main"]}


def test_the_network_guard_blocks_and_reports_non_local_hosts():
    before = os.path.getsize(NETGUARD_LOG)
    try:
        with pytest.raises(OSError, match="network guard: resolving 'huggingface.co' blocked"):
            socket.getaddrinfo("huggingface.co", 443)
        with socket.socket() as sock, pytest.raises(OSError, match=r"network guard: connecting to \('192.0.2.1'"):
            sock.connect(("192.0.2.1", 443))
        code = "import urllib.request\nurllib.request.urlopen('https://huggingface.co/api/models', timeout=5)"
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        assert result.returncode != 0 and "network guard: resolving 'huggingface.co' blocked" in result.stderr
        with open(NETGUARD_LOG) as f:
            f.seek(before)
            attempts = f.read().splitlines()
        assert len(attempts) == 3 and len({line.split(":")[0] for line in attempts}) == 2  # this process and the child
    finally:
        with open(NETGUARD_LOG, "r+") as f:
            f.truncate(before)  # these attempts were on purpose: the per-test check must not fail this test


LIVE_REPO = os.environ.get("SD2AIL_LIVE_HUB_REPO")  # opt-in: a dataset repo id this test creates, checks and deletes


@pytest.mark.skipif(not (LIVE_REPO and os.environ.get("HF_TOKEN")),
                    reason="live Hub test: needs network, HF_TOKEN and SD2AIL_LIVE_HUB_REPO=<you>/<new dataset id>")
def test_live_hub_dataset_round_trip(tmp_path):
    """The same push and LeRobotDataset download against the real Hub (Xet-enabled repos: what offline tests miss)."""
    rng = np.random.default_rng(2)
    data = PseudoExperts(rng.normal(size=(50, 11)).astype(np.float32), rng.uniform(-1, 1, (50, 3)).astype(np.float32),
                         rng.uniform(0.5, 1, 50).astype(np.float32), np.zeros(50, np.int64))
    root = write_pseudo_expert_dataset(data, LIVE_REPO, tmp_path / "live", "Hopper-v5", {},
                                       {"generated_by": "the live Hub test", "source": "random numbers"})
    code = (
        "import sys, numpy as np\nfrom pathlib import Path\nfrom huggingface_hub import HfApi\n"
        "from lerobot.datasets.lerobot_dataset import LeRobotDataset\nfrom lerobot_sd2ail.hub import push_dataset\n"
        f"repo = {LIVE_REPO!r}\npush_dataset(Path(sys.argv[1]), repo, private=True)\n"
        "try:\n    ds = LeRobotDataset(repo)\n"
        "    np.save(sys.argv[2], np.stack([ds[i]['observation.state'].numpy() for i in range(len(ds))]))\n"
        "finally:\n    HfApi().delete_repo(repo, repo_type='dataset')\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("HF_HUB_OFFLINE", "HF_ENDPOINT", "SD2AIL_NETGUARD_LOG")}
    run([sys.executable, "-c", code, root, tmp_path / "obs.npy"], env | {"HF_HOME": str(tmp_path / "hf")})
    np.testing.assert_array_equal(np.load(tmp_path / "obs.npy"), data.observations)
