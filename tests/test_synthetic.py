"""Pseudo-expert datasets on disk: validated before anything is written, written like LeRobot's own writer, checked
against the task when they seed a run."""

import contextlib
import json
import os
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from conftest import DEMO_REPO_ID, local_files
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy

from lerobot_sd2ail import internals, synthetic
from lerobot_sd2ail.cli import main
from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig
from lerobot_sd2ail.datasets import DatasetValidationError, validate_expert_dataset
from lerobot_sd2ail.synthetic import PseudoExperts, read_pseudo_expert_dataset, write_pseudo_expert_dataset


@pytest.mark.parametrize("change, message", [
    (lambda d: d.confidence.__setitem__(3, np.nan), "'confidence' has 1 NaN/inf values"),
    (lambda d: setattr(d, "confidence", d.confidence[:7]), r"'confidence' has shape \(7,\) but there are 8 samples"),
    (lambda d: setattr(d, "confidence", d.confidence.reshape(8, 1)), r"'confidence' has shape \(8, 1\) but there"),
    (lambda d: setattr(d, "generated_at_step", d.generated_at_step[:5]),
     r"'generated_at_step' has shape \(5,\) but there are 8 samples"),
])
def test_bad_pseudo_experts_are_refused_before_anything_is_written(tmp_path: Path, change, message: str):
    rng = np.random.default_rng(0)
    data = PseudoExperts(rng.normal(size=(8, 11)).astype(np.float32), rng.uniform(-1, 1, (8, 3)).astype(np.float32),
                         np.full(8, 0.5, np.float32), np.zeros(8, np.int64))
    change(data)
    with pytest.raises(DatasetValidationError, match=message):
        write_pseudo_expert_dataset(data, "local/bad", tmp_path / "bad", "Hopper-v5", {}, {"generated_by": "a test"})
    assert not (tmp_path / "bad").exists()


def test_seed_dataset_is_validated_against_the_task(hopper_demos, tmp_path):
    rng = np.random.default_rng(0)
    walker = PseudoExperts(rng.normal(size=(8, 17)).astype(np.float32), rng.uniform(-1, 1, (8, 6)).astype(np.float32),
                           np.full(8, 0.5, np.float32), np.zeros(8, np.int64))
    provenance = {"generated_by": "a test", "source": "random numbers"}
    write_pseudo_expert_dataset(walker, "local/walker", tmp_path / "walker", "Walker2d-v5", {}, provenance)
    meta = LeRobotDatasetMetadata(DEMO_REPO_ID, root=hopper_demos)
    for seed, message in ((tmp_path / "walker", "walker holds Walker2d-v5 episodes but the task is Hopper-v5"),
                          (hopper_demos, "is not an SD2AIL pseudo-expert dataset")):
        config = SD2AILConfig(device="cpu", env_task="Hopper-v5", pseudo_seed_dataset=str(seed))
        with pytest.raises(DatasetValidationError, match=message):
            make_policy(config, ds_meta=meta)


def test_state_only_writes_give_the_files_of_lerobots_own_writer(tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    data = PseudoExperts(rng.normal(size=(1200, 11)).astype(np.float32), rng.uniform(-1, 1, (1200, 3)).astype(
        np.float32), rng.uniform(0.5, 1, 1200).astype(np.float32), rng.integers(0, 99, 1200))
    monkeypatch.setattr(synthetic, "FRAMES_PER_EPISODE", 500)  # three storage episodes
    provenance = {"generated_by": "a test", "source": "random numbers"}
    write_pseudo_expert_dataset(data, "local/fast", tmp_path / "fast", "Hopper-v5", {}, provenance)
    monkeypatch.setattr(internals, "without_image_embedding", contextlib.nullcontext)  # lerobot embeds each frame
    write_pseudo_expert_dataset(data, "local/fast", tmp_path / "stock", "Hopper-v5", {}, provenance)
    fast, stock = local_files(tmp_path / "fast"), local_files(tmp_path / "stock")
    parquet = "data/chunk-000/file-000.parquet"
    assert fast.keys() == stock.keys() and all(fast[k] == stock[k] for k in fast if k != parquet)
    tables = [pq.read_table(tmp_path / name / parquet) for name in ("fast", "stock")]
    assert tables[0].equals(tables[1]) and tables[0].schema.remove_metadata() == tables[1].schema.remove_metadata()
    info = [json.loads(t.schema.metadata[b"huggingface"]) for t in tables]
    assert "fingerprint" not in info[0] and info[0]["info"] == info[1]["info"]  # stock adds a random cache fingerprint
    assert LeRobotDataset("local/fast", root=tmp_path / "fast").meta.total_episodes == 3
    loaded = read_pseudo_expert_dataset(tmp_path / "fast", "Hopper-v5")
    for field in ("observations", "actions", "confidence", "generated_at_step"):
        np.testing.assert_array_equal(getattr(loaded, field), getattr(data, field))


def test_synthesize_reports_the_admission_rate_of_the_scored_candidates(hopper_demos, tmp_path, capsys):
    """tau = 1e-6: every scored candidate passes (D > 0), so the rate is 100 % though only 10 of 64 are written."""
    from lerobot_sd2ail.cli import main

    meta = LeRobotDatasetMetadata(DEMO_REPO_ID, root=hopper_demos)
    config = SD2AILConfig(device="cpu", disc_hidden_dim=32, actor_hidden_dims=[32], critic_hidden_dims=[32])
    make_policy(config, ds_meta=meta).save_pretrained(tmp_path / "model")
    argv = ["synthesize", "--policy.path", str(tmp_path / "model"), "--num-samples", "10", "--batch-size", "64",
            "--tau", "1e-6", "--repo-id", "local/s", "--root", str(tmp_path / "s")]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "64 candidates scored, 64 (100.0%) with D > tau = 1e-06" in out
    rates = re.search(r"; (\d+) candidates/min, (\d+) admitted/min", out)
    assert rates and int(rates.group(1)) == int(rates.group(2)) > 0  # every candidate passed
    recorded = json.loads((tmp_path / "s" / "meta" / "sd2ail.json").read_text())
    assert (recorded["frames"], recorded["candidates"], recorded["passed"]) == (10, 64, 64)
    assert "64 → 10 (100.0% of the candidates had D > tau)" in (tmp_path / "s" / "README.md").read_text()


def test_synthesize_writes_exactly_the_candidates_whose_d_beats_tau(hopper_demos, tmp_path, capsys):
    """The same seed scores the same 64 candidates: with tau at their median D, the second run admits the 32 above
    it and writes the first 10 of those, in order, each with its D."""
    meta = LeRobotDatasetMetadata(DEMO_REPO_ID, root=hopper_demos)
    config = SD2AILConfig(device="cpu", disc_hidden_dim=32, actor_hidden_dims=[32], critic_hidden_dims=[32])
    make_policy(config, ds_meta=meta).save_pretrained(tmp_path / "model")

    def synthesize(name: str, samples: int, tau: float) -> str:
        argv = ["synthesize", "--policy.path", str(tmp_path / "model"), "--num-samples", str(samples),
                "--batch-size", "64", "--tau", repr(tau), "--repo-id", f"local/{name}", "--root", str(tmp_path / name)]
        assert main(argv) == 0
        return capsys.readouterr().out

    synthesize("all", 64, 1e-6)  # every candidate passes: all 64 with their D
    everything = read_pseudo_expert_dataset(tmp_path / "all", "Hopper-v5")
    tau = float(np.median(everything.confidence))
    out = synthesize("filtered", 10, tau)
    above = everything.confidence > tau
    assert above.sum() == 32 and f"64 candidates scored, 32 (50.0%) with D > tau = {tau:.6g}" in out
    kept = read_pseudo_expert_dataset(tmp_path / "filtered", "Hopper-v5")
    for field in ("observations", "actions", "confidence"):
        np.testing.assert_array_equal(getattr(kept, field), getattr(everything, field)[above][:10])
    recorded = json.loads((tmp_path / "filtered" / "meta" / "sd2ail.json").read_text())
    assert (recorded["frames"], recorded["candidates"], recorded["passed"]) == (10, 64, 32)


@pytest.mark.parametrize("task, problem", [
    ("Walker2d-v5", "--policy.path {path} was trained with observation.state dim 11 and action dim 3, but its task "
                    "Walker2d-v5 has 17 and 6"),
    ("Hopperr-v5", "unknown task 'Hopperr-v5': not a registered Gymnasium environment"),
])
def test_a_checkpoint_whose_task_cannot_take_its_samples_is_refused_before_sampling(hopper_demos, tmp_path, capsys,
                                                                                     task: str, problem: str):
    meta = LeRobotDatasetMetadata(DEMO_REPO_ID, root=hopper_demos)
    config = SD2AILConfig(device="cpu", disc_hidden_dim=32, actor_hidden_dims=[32], critic_hidden_dims=[32])
    make_policy(config, ds_meta=meta).save_pretrained(tmp_path / "model")
    saved = json.loads((tmp_path / "model" / "config.json").read_text())
    (tmp_path / "model" / "config.json").write_text(json.dumps({**saved, "env_task": task}))
    argv = ["synthesize", "--policy.path", str(tmp_path / "model"), "--num-samples", "10", "--tau", "1e-6",
            "--repo-id", "local/s", "--root", str(tmp_path / "s")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1].startswith("error: " + problem.format(path=tmp_path / "model"))
    assert "synthesize:" not in err and not (tmp_path / "s").exists()  # no candidate was sampled


def test_synthesize_scores_no_more_candidates_than_max_candidates(hopper_demos, tmp_path, capsys):
    meta = LeRobotDatasetMetadata(DEMO_REPO_ID, root=hopper_demos)
    config = SD2AILConfig(device="cpu", disc_hidden_dim=32, actor_hidden_dims=[32], critic_hidden_dims=[32])
    make_policy(config, ds_meta=meta).save_pretrained(tmp_path / "model")
    argv = ["synthesize", "--policy.path", str(tmp_path / "model"), "--num-samples", "5", "--batch-size", "64",
            "--max-candidates", "100", "--tau", "0.999999", "--repo-id", "local/s", "--root", str(tmp_path / "s")]
    assert main(argv) == 2  # 64 + 36 candidates, not 2 x 64
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "error: only 0 of 5 samples had D > tau = 0.999999 after 100 candidates (0.00% admitted): lower --tau or "
        "raise --max-candidates")
    assert not (tmp_path / "s").exists()


def test_sampled_pseudo_experts_keep_a_generating_step_past_float32s_integers(hopper_demos):
    meta = LeRobotDatasetMetadata(DEMO_REPO_ID, root=hopper_demos)
    config = SD2AILConfig(device="cpu", disc_hidden_dim=32, actor_hidden_dims=[32], critic_hidden_dims=[32])
    step = 2**24 + 1  # float32 holds every integer only up to 2^24
    data, _, _ = synthetic.sample_checkpoint(make_policy(config, ds_meta=meta), 4, 1e-6, step, batch_size=8)
    assert data.generated_at_step.dtype == np.int64 and data.generated_at_step.tolist() == [step] * 4


@pytest.mark.slow
def test_without_expert_dataset_synthesize_starts_from_the_checkpoints_own_expert_data(tmp_path):
    """The bundled checkpoint records its expert data (local/hopper_expert, episode 0): found under $HF_LEROBOT_HOME,
    its chains start from those frames, as with --expert-dataset (a folder, or that repo id) and --expert-episodes
    given; absent (and the Hub offline), a one-line error names it."""
    import shutil
    import subprocess
    import sys

    bundled = Path(__file__).parent.parent / "data"
    home = tmp_path / "home"
    env = {**os.environ, "HF_LEROBOT_HOME": str(home), "HF_HUB_OFFLINE": "1"}

    def synthesize(name: str, *extra: str) -> subprocess.CompletedProcess:
        argv = [str(Path(sys.executable).parent / "lerobot-sd2ail"), "synthesize", "--policy.path",
                str(bundled / "sd2ail" / "hopper"), "--num-samples", "50", "--batch-size", "64", "--repo-id",
                f"local/{name}", "--root", str(tmp_path / name), *extra]
        return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)

    absent = synthesize("absent")
    assert absent.returncode == 2 and not (tmp_path / "absent").exists()
    assert absent.stderr == (f"error: {bundled / 'sd2ail' / 'hopper'} was trained with synthesis_start=experts on "
                             f"local/hopper_expert, which is not a dataset in {home} (cannot download dataset "
                             "local/hopper_expert: HF_HUB_OFFLINE is set): pass --expert-dataset ROOT (the expert "
                             "frames to noise), or --start noise\n")
    shutil.copytree(bundled / "hopper_expert", home / "local" / "hopper_expert")
    assert synthesize("own").returncode == 0
    given = synthesize("given", "--expert-dataset", str(bundled / "hopper_expert"), "--expert-episodes", "0")
    assert given.returncode == 0, given.stderr[-2000:]
    by_id = synthesize("by_id", "--expert-dataset", "local/hopper_expert", "--expert-episodes", "0")
    assert by_id.returncode == 0, by_id.stderr[-2000:]
    start = json.loads((tmp_path / "own" / "meta" / "sd2ail.json").read_text())["start"]
    assert start == f"1000 expert frames of {home / 'local' / 'hopper_expert'} (episodes [0]) noised to step T"
    own = read_pseudo_expert_dataset(tmp_path / "own", "Hopper-v5")
    for name in ("given", "by_id"):
        explicit = read_pseudo_expert_dataset(tmp_path / name, "Hopper-v5")
        assert np.array_equal(own.observations, explicit.observations)
        assert np.array_equal(own.actions, explicit.actions)


def test_synthesize_starts_where_the_checkpoint_was_trained_to_start(hopper_demos, tmp_path, capsys):
    """A checkpoint trained with synthesis_start=experts: synthesize asks for the expert frames, then its reverse
    chains start from them noised to step T, so its samples lie far nearer those frames than N(0, I) chains' do."""
    meta = LeRobotDatasetMetadata(DEMO_REPO_ID, root=hopper_demos)
    config = SD2AILConfig(device="cpu", disc_hidden_dim=32, actor_hidden_dims=[32], critic_hidden_dims=[32],
                          synthesis_start="experts")
    policy = make_policy(config, ds_meta=meta)
    policy.save_pretrained(tmp_path / "model")
    before = local_files(hopper_demos)

    def argv(name: str, *extra: str) -> list[str]:
        return ["synthesize", "--policy.path", str(tmp_path / "model"), "--num-samples", "200", "--batch-size",
                "200", "--tau", "1e-6", "--repo-id", f"local/{name}", "--root", str(tmp_path / name), *extra]

    assert main(argv("none")) == 2
    err = capsys.readouterr().err
    assert "was trained with synthesis_start=experts: pass --expert-dataset ROOT" in err and err.count("\n") == 1
    assert main(argv("stray", "--start", "noise", "--expert-dataset", str(hopper_demos))) == 2
    assert "--expert-dataset and --expert-episodes are only used with --start experts" in capsys.readouterr().err
    assert main(argv("stray", "--start", "noise", "--expert-episodes", "0")) == 2
    assert "are only used with --start experts" in capsys.readouterr().err
    missing = ["synthesize", "--policy.path", str(tmp_path / "missing"), "--num-samples", "1", "--repo-id", "local/m",
               "--root", str(tmp_path / "m"), "--start", "noise", "--expert-episodes", "0"]
    assert main(missing) == 2  # told before any checkpoint is looked for
    assert "are only used with --start experts" in capsys.readouterr().err
    assert not (tmp_path / "none").exists() and not (tmp_path / "stray").exists()

    assert main(argv("experts", "--expert-dataset", str(hopper_demos), "--expert-episodes", "1")) == 0
    assert main(argv("noise", "--start", "noise")) == 0
    assert local_files(hopper_demos) == before  # the expert dataset is only read
    expert = validate_expert_dataset(hopper_demos, "Hopper-v5", None, [1])
    x_e = policy.model_input(expert.observations, expert.actions)

    def distance_to_experts(name: str) -> float:
        data = read_pseudo_expert_dataset(tmp_path / name, "Hopper-v5")
        return float(torch.cdist(synthetic.to_model_space(policy, data)[0], x_e).min(dim=1).values.median())

    near, far = distance_to_experts("experts"), distance_to_experts("noise")
    assert near < 0.5 * far, (near, far)
    recorded = json.loads((tmp_path / "experts" / "meta" / "sd2ail.json").read_text())
    assert recorded["start"] == f"{len(x_e)} expert frames of {hopper_demos} (episodes [1]) noised to step T"
    for name, start in (("experts", recorded["start"]), ("noise", "N(0, I)")):  # the card names the start too
        assert f"| Reverse chains start from | {start} |" in (tmp_path / name / "README.md").read_text()


def test_a_seed_dataset_with_actions_out_of_bounds_is_refused(hopper_demos, tmp_path):
    """A pseudo-expert file changed after it was written (actions 5x Hopper's bounds): refused when the run is built."""
    rng = np.random.default_rng(0)
    data = PseudoExperts(rng.normal(size=(8, 11)).astype(np.float32), np.full((8, 3), 0.5, np.float32),
                         np.full(8, 0.5, np.float32), np.zeros(8, np.int64))
    root = write_pseudo_expert_dataset(data, "local/seed", tmp_path / "seed", "Hopper-v5", {},
                                       {"generated_by": "a test", "source": "random numbers"})
    parquet = root / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(parquet)
    actions = np.asarray(table.column("action").to_pylist(), np.float32)
    actions[3, 2] = 2.5
    column = table.schema.get_field_index("action")
    field = table.schema.field(column)
    changed = table.set_column(column, field, pa.array(actions.tolist(), type=field.type))
    pq.write_table(changed.replace_schema_metadata(table.schema.metadata), parquet)
    before = local_files(root)
    config = SD2AILConfig(device="cpu", env_task="Hopper-v5", pseudo_seed_dataset=str(root))
    message = (r"^action has 1 frames outside the Hopper-v5 action bounds, the worst at frame 3 of episode 0: "
               r"action\[2\] = 2.5, bounds \[-1, 1\]$")
    with pytest.raises(DatasetValidationError, match=message):
        make_policy(config, ds_meta=LeRobotDatasetMetadata(DEMO_REPO_ID, root=hopper_demos))
    assert local_files(root) == before


def test_a_policy_path_that_is_no_checkpoint_is_bad_input_not_a_hub_failure(tmp_path: Path, capsys):
    (tmp_path / "empty").mkdir()
    argv = ["synthesize", "--policy.path", str(tmp_path / "empty"), "--num-samples", "10", "--repo-id", "user/x",
            "--root", str(tmp_path / "out")]
    assert main(argv) == 2  # bad input; 1 is a failed Hub transfer
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"error: --policy.path {tmp_path / 'empty'} has no config.json (pass a pretrained_model folder)")
    assert not (tmp_path / "out").exists()


NOT_A_POLICY = [  # {path}: the --policy.path folder
    ('{"type": "sd2ail",', "{path}/config.json is not valid JSON (Expecting property name enclosed in double quotes: "
                           "line 1 column 19 (char 18))"),
    ('{"model_type": "bert"}', "--policy.path {path}: its config.json is not a LeRobot policy config (no 'type')"),
    ('{"type": "bert"}', "--policy.path {path}: its config.json is not a policy config this lerobot reads (Couldn't "
                         "find a choice class for 'bert' in <class 'lerobot.configs.policies.PreTrainedConfig'>)"),
    ('{"type": "sd2ail", "old_field": 1}', "--policy.path {path}: its config.json is not a policy config this lerobot "
                                           "reads (The fields `old_field` are not valid for SD2AILConfig)"),
    ('{"type": "sd2ail", "discount": 2.0}', "discount must be a finite number in [0, 1], got 2.0"),
]


@pytest.mark.parametrize("config, problem", NOT_A_POLICY, ids=["json", "no-type", "unknown-type", "field", "range"])
def test_a_config_json_that_is_not_a_policy_config_is_one_line(tmp_path: Path, capsys, config: str, problem: str):
    folder = tmp_path / "ckpt"
    folder.mkdir()
    (folder / "config.json").write_text(config)
    argv = ["synthesize", "--policy.path", str(folder), "--num-samples", "10", "--repo-id", "user/x",
            "--root", str(tmp_path / "out")]
    assert main(argv) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == "error: " + problem.format(path=folder)
    assert not (tmp_path / "out").exists()


def test_an_invalid_repo_id_is_refused_before_any_work(tmp_path: Path, capsys):
    argv = ["synthesize", "--policy.path", str(tmp_path / "none"), "--num-samples", "10", "--repo-id",
            "user/my experts", "--root", str(tmp_path / "out"), "--push-to-hub"]
    with pytest.raises(SystemExit) as exited:
        main(argv)
    assert exited.value.code == 2 and not (tmp_path / "out").exists()
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith(
        "error: argument --repo-id: Repo id must use alphanumeric chars or '-', '_', '.', '--' and '..' are forbidden, "
        "'-' and '.' cannot start or end the name, max length is 96: 'user/my experts'.")


@pytest.mark.slow
def test_the_synthesis_benchmark_measures_the_checkpoints_own_start(tmp_path):
    """benchmarks/bench_synthesize.py on the bundled checkpoint (noised-expert start): it needs the expert frames,
    and its record's rates are candidates x admission over the measured seconds."""
    import subprocess
    import sys

    repo = Path(__file__).parent.parent
    script = [sys.executable, str(repo / "benchmarks" / "bench_synthesize.py"), "--policy.path", "data/sd2ail/hopper",
              "--candidates", "2048", "--num-samples", "100", "--out", str(tmp_path / "synthesize.json")]
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    refused = subprocess.run(script, cwd=repo, env=env, capture_output=True, text=True, timeout=300)
    assert refused.returncode == 1 and refused.stderr.endswith(
        "data/sd2ail/hopper was trained with synthesis_start=experts: pass --expert-dataset ROOT (the frames to "
        "noise)\n"), refused.stderr[-2000:]
    done = subprocess.run([*script, "--expert-dataset", "data/hopper_expert", "--expert-episodes", "0"], cwd=repo,
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((tmp_path / "synthesize.json").read_text())
    assert report["start"] == "experts: data/hopper_expert --expert-episodes 0" and report["checkpoint_step"] == 40000
    assert report["machine"]["cpu"] and re.fullmatch(r"\d{4}-\d{2}-\d{2}", report["date"])
    for rate in [*report["sampling"], report["sampling_2_threads"]]:
        assert rate["candidates"] >= 2048 and 0.2 < rate["admission_rate"] < 1.0  # the bundle admits ~2/3
        assert rate["candidates_per_min"] == pytest.approx(rate["candidates"] / rate["seconds"] * 60)
        assert rate["admitted_per_min"] == pytest.approx(rate["candidates_per_min"] * rate["admission_rate"])
    assert "--expert-dataset data/hopper_expert --expert-episodes 0" in report["end_to_end"]["command"]
    assert "wrote 100 pseudo-experts" in report["end_to_end"]["report"]
