"""Real lerobot-train / lerobot-eval runs of sd2ail in subprocesses (no plugin flag): train, eval, probes, bundles,
resume errors (exact resume: test_resume.py)."""

import importlib.util
import json
import logging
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
from conftest import DEMO_REPO_ID, local_files
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.random_utils import set_seed
from safetensors.torch import load_file, save_file

from lerobot_sd2ail.analysis import frechet_distance
from lerobot_sd2ail.datasets import load_expert_arrays, read_sd2ail_metadata
from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy

BIN = Path(sys.executable).parent
PROBE = Path(__file__).parent.parent / "benchmarks" / "probe_discriminator.py"
BUNDLE = Path(__file__).parent.parent / "benchmarks" / "bundle_expert.py"
BUNDLE_SD2AIL = Path(__file__).parent.parent / "benchmarks" / "bundle_sd2ail.py"
FALLS = Path(__file__).parent.parent / "benchmarks" / "probe_falls.py"
ACTOR_EMA = Path(__file__).parent.parent / "benchmarks" / "probe_actor_ema.py"
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
TINY = [
    "--policy.type=sd2ail", "--policy.push_to_hub=false", "--policy.device=cpu", "--policy.warmup_steps=50",
    "--policy.agent_batch_size=32", "--policy.expert_batch_size=8", "--policy.num_generated_per_update=32",
    "--policy.disc_hidden_dim=32", "--policy.actor_hidden_dims=[32,32]", "--policy.critic_hidden_dims=[32,32]",
    "--policy.eta_anneal_steps=200", "--policy.log_freq=50", "--batch_size=1", "--num_workers=0", "--seed=3",
    "--env.type=mujoco", "--env.task=Hopper-v5", "--env.render_every=0", "--log_freq=50",
]


def train(args: list[str], check: bool = True) -> subprocess.CompletedProcess:
    out = subprocess.run([str(BIN / "lerobot-train"), *args], env=ENV, capture_output=True, text=True, timeout=600)
    if check and out.returncode != 0:
        raise AssertionError(out.stdout[-3000:] + out.stderr[-5000:])
    return out


def data_args(root: Path, episodes: str | None = "[0]") -> list[str]:
    args = [f"--dataset.repo_id={DEMO_REPO_ID}", f"--dataset.root={root}"]
    return args + ([f"--dataset.episodes={episodes}"] if episodes else [])


@pytest.fixture(scope="module")
def trained(hopper_demos, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("train") / "run"
    args = [*TINY, *data_args(hopper_demos), "--steps=200", "--save_freq=100", "--eval_freq=200",
            "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.actor_ema_tau=0.05", "--env.episode_length=20",
            f"--output_dir={out}"]
    result = train(args)
    log = result.stdout + result.stderr
    assert "1 expert trajectories" in log  # --dataset.episodes=[0] is what PEDR sees
    assert "avg_sum_reward" in log  # lerobot-train's own eval ran on the mujoco env
    assert "pseudo_buffer=" in log and "d_real=" in log  # the policy's own metrics line
    return out


@pytest.mark.slow
def test_train_writes_checkpoints_with_buffers(trained: Path, hopper_demos: Path):
    last = trained / "checkpoints" / "last"
    model = last / "pretrained_model"
    assert (model / "model.safetensors").is_file() and (model / "config.json").is_file()
    config = json.loads((model / "config.json").read_text())
    assert config["type"] == "sd2ail" and config["env_task"] == "Hopper-v5"
    state = load_file(str(last / "sd2ail_state" / "buffers.safetensors"))
    assert state["agent.obs"].shape == (200, 11) and "expert0.priority" in state and "expert1.priority" not in state
    assert not list(model.glob("*buffers*"))  # nothing from the buffers is in what gets pushed
    # the expert buffer is episode 0 in the model's space: z = (s - mean) / std with episode 0's own statistics
    episode = load_expert_arrays(DEMO_REPO_ID, hopper_demos, episodes=[0])
    obs = torch.from_numpy(episode.observations).double()
    weights = load_file(str(model / "model.safetensors"))
    assert torch.allclose(weights["obs_mean"].double(), obs.mean(0), atol=1e-6)
    assert torch.allclose(weights["obs_std"].double(), obs.std(0, correction=0).clamp(min=0.01), atol=1e-6)
    z = (obs - obs.mean(0)) / obs.std(0, correction=0).clamp(min=0.01)
    x = torch.cat([z, torch.from_numpy(episode.actions).double()], 1)  # Hopper's actions are already in [-1, 1]
    assert torch.allclose(state["expert0.data"].double(), x, atol=1e-4)
    priority = state["expert0.priority"]  # p^zeta with p = min(|1 - D| + eps, 1): refreshed by the updates
    assert ((priority > 0) & (priority <= 1)).all() and (priority < 1).any()
    # agent transitions chain: s'_t = s_{t+1} except where an episode ended and the env was reset
    scalars = json.loads((last / "sd2ail_state" / "state.json").read_text())
    breaks = (state["agent.next_obs"][:-1] != state["agent.obs"][1:]).any(1).nonzero().flatten()
    assert scalars["env.episodes"] - 1 <= len(breaks) <= scalars["env.episodes"]
    # --env.episode_length=20 ends the training episodes too: some at 20 steps, none later (without it, some run longer)
    lengths = torch.diff(breaks, prepend=torch.tensor([-1]))
    assert lengths.max() == 20 and scalars["env.episode_length"] <= 20


def assert_eval_matches_plain_gym(model: Path, out: Path, episodes: int = 2) -> None:
    """lerobot-eval on the CPU with --seed=7, one env at a time (episode i from seed 7 + i), returns per episode what
    the checkpoint's deterministic policy, loaded on the CPU, earns in a plain gym Hopper-v5 reset with that seed."""
    from lerobot.configs.policies import PreTrainedConfig

    done = subprocess.run(
        [str(BIN / "lerobot-eval"), f"--policy.path={model}", "--env.type=mujoco", "--env.task=Hopper-v5",
         "--env.render_every=0", f"--eval.n_episodes={episodes}", "--eval.batch_size=1", "--seed=7",
         "--policy.device=cpu", f"--output_dir={out}"],
        env=ENV, capture_output=True, text=True, timeout=600,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    info = json.loads((out / "eval_info.json").read_text())
    rewards = info["per_task"][0]["metrics"]["sum_rewards"]
    assert info["overall"]["n_episodes"] == episodes and len(rewards) == episodes
    config = PreTrainedConfig.from_pretrained(model)
    config.device = "cpu"
    policy = SD2AILPolicy.from_pretrained(model, config=config)
    assert rewards == pytest.approx([plain_episode(policy, seed=7 + i)[0] for i in range(episodes)], rel=1e-5)


def plain_episode(policy: SD2AILPolicy, seed: int) -> tuple[float, int, bool, np.ndarray]:
    """(return, steps, terminated, last observation) of one deterministic episode in a plain gym Hopper-v5."""
    env = gym.make("Hopper-v5")
    obs, _ = env.reset(seed=seed)
    total, steps, terminated, truncated = 0.0, 0, False, False
    while not (terminated or truncated):
        with torch.no_grad():
            action = policy.select_action({"observation.state": torch.as_tensor(obs, dtype=torch.float32)[None]})
        obs, reward, terminated, truncated, _ = env.step(action[0].numpy())
        total, steps = total + float(reward), steps + 1
    return total, steps, terminated, obs


@pytest.mark.slow
def test_probe_falls_scores_what_an_episode_with_terminations_returns(trained: Path, tmp_path: Path):
    """benchmarks/probe_falls.py: the return up to the first unhealthy step, and that step, are those of the same
    seeded deterministic episode run with the env's terminations; the failed checks name why it ended."""
    model = trained / "checkpoints" / "last" / "pretrained_model"
    out = subprocess.run([sys.executable, str(FALLS), "--checkpoints", str(model), "--episodes", "2", "--seed", "7",
                          "--out", str(tmp_path / "falls.json")], env=ENV, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-4000:]
    report = json.loads((tmp_path / "falls.json").read_text())
    assert report["machine"]["cpu"] and report["date"]
    policy = SD2AILPolicy.from_pretrained(model)
    for i, probed in enumerate(report["checkpoints"][0]["episodes"]):
        total, steps, terminated, obs = plain_episode(policy, seed=7 + i)
        assert probed["return_with_termination"] == pytest.approx(total, rel=1e-9)
        assert probed["terminated_at"] == (steps if terminated else None)
        assert bool(probed["failed_checks"]) == terminated and probed["steps"] == 1000
        if terminated:  # the last observation of the terminated episode is the probe's first unhealthy one
            assert probed["z_and_angle_there"] == pytest.approx(obs[:2].tolist())
        after = 1000 - probed["terminated_at"] if terminated else 0
        assert 0 <= probed["healthy_steps_after"] <= after


@pytest.mark.slow
def test_probe_actor_ema_scores_each_actor_of_the_checkpoint_on_the_same_episodes(trained: Path, tmp_path: Path):
    """benchmarks/probe_actor_ema.py: per actor, the returns of the seeded deterministic episodes that actor plays
    in a plain gym Hopper-v5 (the average by default, the online actor with eval_actor=online)."""
    from lerobot.configs.policies import PreTrainedConfig

    model = trained / "checkpoints" / "last" / "pretrained_model"
    steps = sorted((trained / "checkpoints").glob("*/pretrained_model"))  # 000100, 000200 and last (-> 000200)
    out = subprocess.run([sys.executable, str(ACTOR_EMA), "--checkpoints", *map(str, steps), "--episodes", "2",
                          "--seed", "7", "--out", str(tmp_path / "ema.json")],
                         env=ENV, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-4000:]
    report = json.loads((tmp_path / "ema.json").read_text())["checkpoints"]
    assert [r["step"] for r in report] == [100, 200]
    obs = {"observation.state": torch.randn(8, 11)}
    actions = {}
    for actor in ("ema", "online"):
        config = PreTrainedConfig.from_pretrained(model, cli_overrides=[f"--eval_actor={actor}"])
        policy = SD2AILPolicy.from_pretrained(model, config=config)
        expected = [plain_episode(policy, seed=7 + i)[0] for i in range(2)]
        assert report[1][actor]["returns"] == pytest.approx(expected, rel=1e-9), actor
        actions[actor] = policy.select_action(obs)
    assert not torch.allclose(actions["ema"], actions["online"], atol=1e-4)  # two actors, not one scored twice
    bad = subprocess.run([sys.executable, str(ACTOR_EMA), "--checkpoints", str(model / "missing"), "--out",
                          str(tmp_path / "x.json")], env=ENV, capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "is not a checkpoint folder (no config.json)" in bad.stderr
    assert not (tmp_path / "x.json").exists()


@pytest.mark.slow
def test_fine_tuning_from_a_checkpoint_keeps_its_observation_statistics(trained: Path, hopper_demos: Path,
                                                                         tmp_path: Path):
    """lerobot-train --policy.path=<checkpoint> on another expert episode starts from the checkpoint's weights in the
    input space they were trained in: the observation mean and std are the checkpoint's, not refitted to episode 1."""
    model = trained / "checkpoints" / "last" / "pretrained_model"
    out = tmp_path / "tuned"
    train([f"--policy.path={model}", *data_args(hopper_demos, "[1]"), "--env.type=mujoco", "--env.task=Hopper-v5",
           "--env.render_every=0", "--batch_size=1", "--num_workers=0", "--steps=60", "--save_freq=60",
           "--eval_freq=0", f"--output_dir={out}"])
    before = load_file(str(model / "model.safetensors"))
    after = load_file(str(out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"))
    refit = load_expert_arrays(DEMO_REPO_ID, hopper_demos, episodes=[1]).observations.mean(axis=0)
    assert not np.allclose(before["obs_mean"].numpy(), refit, atol=1e-3)  # episode 1 alone would move it
    for key in ("obs_mean", "obs_std"):
        assert torch.equal(after[key], before[key]), key


@pytest.mark.slow
def test_lerobot_eval_on_the_checkpoint_scores_what_a_plain_gym_rollout_scores(trained: Path, tmp_path: Path):
    """lerobot-eval --seed=7 (one env at a time: episode i from seed 7 + i) returns, per episode, what the
    checkpoint's deterministic policy earns in a plain gym Hopper-v5 reset with the same seed."""
    assert_eval_matches_plain_gym(trained / "checkpoints" / "last" / "pretrained_model", tmp_path / "eval")


@pytest.mark.slow
def test_record_from_the_checkpoint(trained: Path, tmp_path: Path):
    """`record --deterministic` replays tanh(mean) actions; without it the recorder samples a ~ pi(.|s)."""
    model = trained / "checkpoints" / "last" / "pretrained_model"
    policy = SD2AILPolicy.from_pretrained(model)
    columns = {}
    for name, flag in (("deterministic", ["--deterministic"]), ("sampled", [])):
        root = tmp_path / name
        out = subprocess.run(
            [str(BIN / "lerobot-sd2ail"), "record", "--policy.path", str(model), "--task", "Hopper-v5",
             "--episodes", "1", "--max-steps", "20", "--seed", "5", "--repo-id", "local/recorded",
             "--root", str(root), *flag],
            env=ENV, capture_output=True, text=True, timeout=600,
        )
        assert out.returncode == 0, out.stderr[-4000:]
        columns[name] = LeRobotDataset("local/recorded", root=root).hf_dataset.with_format("torch")[:]
        assert read_sd2ail_metadata(root)["source"]["deterministic"] is bool(flag)
    det = columns["deterministic"]
    expected = policy.select_action({"observation.state": det["observation.state"]})
    torch.testing.assert_close(det["action"], expected, rtol=0, atol=1e-6)
    sampled = columns["sampled"]
    assert not torch.allclose(sampled["action"][0], det["action"][0])  # same reset seed, same first observation
    torch.testing.assert_close(sampled["observation.state"][0], det["observation.state"][0], rtol=0, atol=0)
    set_seed(5)  # the recorder seeds the global RNGs the actor samples from: one draw a frame, in order
    obs = sampled["observation.state"]
    drawn = torch.cat([policy.select_action({"observation.state": obs[i : i + 1]}, deterministic=False)
                       for i in range(len(obs))])
    torch.testing.assert_close(sampled["action"], drawn, rtol=0, atol=1e-6)


@pytest.mark.slow
def test_probe_discriminator_on_the_checkpoint(trained: Path, hopper_demos: Path, tmp_path: Path):
    """benchmarks/probe_discriminator.py reads the checkpoint, its replay and pseudo buffer; 'healthy' is the env's own
    is_healthy; the synthesis probe's tau is the expert frames' mean all-T D."""
    model = trained / "checkpoints" / "last" / "pretrained_model"
    out = subprocess.run(
        [sys.executable, str(PROBE), "--checkpoint", str(model), "--dataset", str(hopper_demos),
         "--candidates", "64", "--out", str(tmp_path / "probe.json")],
        env=ENV, capture_output=True, text=True, timeout=600,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    probe = json.loads((tmp_path / "probe.json").read_text())
    assert probe["expert"]["frames"] == 60 and len(probe["expert"]["d_segments"]) == 1
    rollout, replay = probe["rollout"], probe["replay"]
    assert 1 <= rollout["length"] <= 1000 and len(rollout["d_segments"]) == -(-rollout["length"] // 100)
    assert replay["transitions"] == 200 and all(0 < d < 1 for d in replay["d"] + rollout["d_segments"])
    state = load_file(str(trained / "checkpoints" / "last" / "sd2ail_state" / "buffers.safetensors"))
    obs = state["agent.obs"]
    shares = [float(np.mean(h)) for h in np.array_split(hopper_is_healthy(obs.double().numpy()), 10)]
    assert replay["healthy"] == pytest.approx(shares)  # wiring: every row is used (20 a tenth); all healthy here
    synthesis, info = probe["synthesis"], state["pseudo.info"].double()
    tau, candidates, pseudo = synthesis["tau"], synthesis["candidates"], synthesis["pseudo_buffer"]
    assert tau == pytest.approx(probe["expert"]["d_mean"])
    d = candidates["d"]
    assert 0 < d["q50"] <= d["q99"] <= d["max"] < 1 and (candidates["admitted_share"] > 0) == (d["max"] > tau)
    assert (pseudo["share_above_tau_now"] > 0) == (pseudo["d_now"]["max"] > tau)
    assert pseudo["count"] == len(info) > 0
    assert pseudo["d_at_admission"]["mean"] == pytest.approx(float(info[:, 0].mean()))
    made = pseudo["generated_at_step"]
    assert 50 <= made["q50"] <= made["max"] <= 200  # generated after the 50-step warm-up, within the 200-step run
    policy = SD2AILPolicy.from_pretrained(model)
    frames = load_expert_arrays(DEMO_REPO_ID, hopper_demos, [0], policy.config.env_task)
    with torch.no_grad():
        x_expert = torch.cat([policy.normalize_obs(torch.as_tensor(frames.observations)),
                              policy.from_env_action(torch.as_tensor(frames.actions))], -1)
    assert pseudo["fd_to_expert"] == pytest.approx(frechet_distance(state["pseudo.data"], x_expert))
    clamped = (state["pseudo.data"][:, policy.config.obs_dim :].abs() > 0.999).double().mean()
    assert pseudo["actions_clamped"] == pytest.approx(float(clamped))
    with torch.no_grad():
        q1, q2 = policy.sac.critic(x_expert[:, : policy.config.obs_dim], x_expert[:, policy.config.obs_dim :])
        q_replay = torch.minimum(*policy.sac.critic(policy.normalize_obs(obs), state["agent.action"]))
    assert probe["expert"]["q_mean"] == pytest.approx(float(torch.minimum(q1, q2).mean()), rel=1e-5)
    assert replay["q_fallen"] == [None] * 10  # every replay state is healthy here
    assert replay["q_healthy"] == pytest.approx([float(q.mean()) for q in q_replay.chunk(10)], rel=1e-5)
    assert len(rollout["q_segments"]) == len(rollout["d_segments"])

    spec = importlib.util.spec_from_file_location("probe", PROBE)
    probe_module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe_module)
    expected = {"mean": 50.0, "q50": 50.0, "q90": 90.0, "q99": 99.0, "max": 100.0}
    assert probe_module.quantiles(torch.arange(101.0)) == pytest.approx(expected)
    perturbed = np.repeat(obs[:1].double().numpy(), 4, axis=0)
    perturbed[1, 0], perturbed[2, 1], perturbed[3, 7] = 0.5, 0.3, 150.0  # z too low, torso tilted, state out of range
    healthy = probe_module.healthy("Hopper-v5", {}, perturbed)
    assert healthy.tolist() == hopper_is_healthy(perturbed) == [True, False, False, False]


@pytest.mark.slow
def test_bundle_expert_keeps_the_best_candidate_and_records_its_demos(trained: Path, tmp_path: Path):
    """bundle_expert.py keeps the best candidate by eval mean, copied byte for byte; its stored eval reproduces."""
    env = {**ENV, "PATH": f"{BIN}{os.pathsep}{ENV['PATH']}"}
    data = tmp_path / "data"
    bundle = [sys.executable, str(BUNDLE), "--task", "Hopper-v5", "--name", "tiny", "--train-dir", str(trained),
              "--steps", "100", "200", "--selection", "test", "--data", str(data), "--eval-episodes", "2",
              "--demo-episodes", "2"]
    out = subprocess.run(bundle, env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]
    meta = json.loads((data / "experts" / "tiny" / "expert.json").read_text())
    (rejected,) = meta["rejected"]
    assert {meta["checkpoint_step"], rejected["checkpoint_step"]} == {100, 200}
    assert meta["eval"]["mean"] >= rejected["eval_mean"] and len(meta["eval"]["returns"]) == 2
    (source,) = [d / "pretrained_model" for d in (trained / "checkpoints").iterdir()
                 if d.name.isdigit() and int(d.name) == meta["checkpoint_step"]]
    expert = data / "experts" / "tiny"
    assert {f.name for f in expert.iterdir()} == {f.name for f in source.iterdir()} - {"train_config.json"} | {
        "expert.json"}
    assert (expert / "model.safetensors").read_bytes() == (source / "model.safetensors").read_bytes()
    assert json.loads((expert / "config.json").read_text())["pretrained_path"] is None
    SD2AILPolicy.from_pretrained(expert)

    rerun = subprocess.run([*meta["eval"]["command"].split(), f"--output_dir={tmp_path / 'eval'}"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-4000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["per_task"][0]["metrics"]["sum_rewards"] == pytest.approx(meta["eval"]["returns"])
    assert meta["eval"]["machine"]["torch"] == torch.__version__ and len(meta["eval"]["date"]) == 10  # YYYY-MM-DD

    demos = data / "tiny_expert"
    assert LeRobotDataset("local/tiny_expert", root=demos).num_episodes == 2
    recorded = read_sd2ail_metadata(demos)
    assert len(recorded["episode_returns"]) == 2 and recorded["source"]["deterministic"] is True

    again = subprocess.run(bundle, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode != 0 and "already exists" in again.stderr
    assert (expert / "expert.json").read_text() == json.dumps(meta, indent=2) + "\n"  # nothing overwritten


@pytest.mark.slow
def test_bundle_sd2ail_keeps_the_best_candidate_with_its_card(trained: Path, tmp_path: Path):
    """bundle_sd2ail.py keeps the best candidate by eval mean, byte for byte with its run summary, and writes a card
    that carries the run's counters, tau and the kept evaluation; a second bundle of the same name is refused."""
    env = {**ENV, "PATH": f"{BIN}{os.pathsep}{ENV['PATH']}"}
    data = tmp_path / "data"
    runs = ["--train-dir", str(trained), "--steps", "100", "--train-dir", str(trained), "--steps", "200"]  # two "runs"
    bundle = [sys.executable, str(BUNDLE_SD2AIL), "--task", "Hopper-v5", "--name", "tiny", *runs, "--selection",
              "test", "--command", "lerobot-train ...", "--data", str(data), "--eval-episodes", "2",
              "--dataset-repo-id", DEMO_REPO_ID]
    unpaired = [*bundle[:6], *runs[:2], *runs[4:], *bundle[6 + len(runs):]]  # --train-dir T --train-dir T --steps 200
    unpaired = subprocess.run(unpaired, env=env, capture_output=True, text=True)
    assert unpaired.returncode == 2 and "2 --train-dir but 1 --steps: give each run its own --steps" in unpaired.stderr
    assert not data.exists()
    out = subprocess.run(bundle, env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]
    kept = data / "sd2ail" / "tiny"
    meta = json.loads((kept / "bundle.json").read_text())
    (rejected,) = meta["rejected"]
    assert {meta["checkpoint_step"], rejected["checkpoint_step"]} == {100, 200}
    assert meta["run"] == rejected["run"] == str(trained)
    assert meta["eval"]["mean"] >= rejected["eval_mean"] and len(meta["eval"]["returns"]) == 2
    assert meta["eval"]["mean"] == pytest.approx(np.mean(meta["eval"]["returns"]))
    (source,) = [d / "pretrained_model" for d in (trained / "checkpoints").iterdir()
                 if d.name.isdigit() and int(d.name) == meta["checkpoint_step"]]
    assert {f.name for f in kept.iterdir()} == {f.name for f in source.iterdir()} - {"train_config.json"} | {
        "bundle.json", "README.md"}
    for name in ("model.safetensors", "sd2ail_summary.json"):
        assert (kept / name).read_bytes() == (source / name).read_bytes(), name
    SD2AILPolicy.from_pretrained(kept)
    run = json.loads((kept / "sd2ail_summary.json").read_text())
    card = (kept / "README.md").read_text()
    assert f"{run['step']} lerobot-train steps: {run['env_steps']} env steps" in card
    assert f"{run['tau']:.6g} over {run['tau_frames']} frames" in card
    assert f"**{meta['eval']['mean']:.2f}**" in card and meta["eval"]["command"] in card
    assert f"{meta['eval']['machine']['cpu']}, {meta['eval']['date']}" in card  # the evaluation names its CPU and date
    umask = os.umask(0)
    os.umask(umask)
    assert {f.stat().st_mode & 0o777 for f in kept.iterdir()} == {0o666 & ~umask}  # not lerobot's private 0600
    assert meta["eval"]["machine"]["torch"] == torch.__version__
    assert 'SD2AILPolicy.from_pretrained("data/sd2ail/tiny")' in card and DEMO_REPO_ID in card
    assert "| `--policy.actor_ema_tau` | `0.05` |" in card and "| `--policy.eval_actor` | `ema` |" in card

    again = subprocess.run(bundle, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode != 0 and "already exists" in again.stderr
    assert (kept / "bundle.json").read_text() == json.dumps(meta, indent=2) + "\n"  # nothing overwritten


def hopper_is_healthy(observations: np.ndarray) -> list[bool]:
    """Gymnasium's Hopper-v5 is_healthy of each observation, by setting the simulator to it (x position 0)."""
    env = gym.make("Hopper-v5").unwrapped
    env.reset(seed=0)
    flags = []
    for o in observations:
        env.set_state(np.concatenate([[0.0], o[:5]]), o[5:])
        flags.append(bool(env.is_healthy))
    return flags


@pytest.mark.slow
@pytest.mark.parametrize("tamper, message", [
    (lambda t: t.__setitem__("expert0.data", torch.cat([t["expert0.data"]] * 2)),
     "the saved expert buffer 'expert0' holds 120 frames that are not the 60 of the selected expert trajectory 0: "
     "resume with the checkpoint's --dataset.episodes / --policy.expert_episodes"),
    (lambda t: t["expert0.data"][5].add_(0.5), "the saved expert buffer 'expert0' holds 60 frames that are not the 60"),
    (lambda t: t.pop("rng_state"), "does not fit this run (KeyError: 'rng_state')"),
])
def test_resuming_from_a_mismatched_training_state_fails_clearly_and_keeps_it(trained: Path, tmp_path: Path, tamper,
                                                                              message: str):
    run = tmp_path / "run"
    shutil.copytree(trained, run, symlinks=True)
    state = run / "checkpoints" / "last" / "sd2ail_state" / "buffers.safetensors"
    tensors = load_file(str(state))
    tamper(tensors)
    save_file(tensors, str(state))
    before = local_files(run)
    config = run / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    out = train([f"--config_path={config}", "--resume=true", "--steps=220", f"--output_dir={run}"], check=False)
    assert out.returncode != 0 and message in out.stdout + out.stderr, (out.stdout + out.stderr)[-3000:]
    assert local_files(run) == before


@pytest.mark.slow
def test_resuming_without_the_training_state_fails_before_the_run_starts_and_keeps_the_checkpoint(trained: Path,
                                                                                                   tmp_path: Path):
    run = tmp_path / "run"
    shutil.copytree(trained, run, symlinks=True)
    state = run / "checkpoints" / "last" / "sd2ail_state"
    (state / "state.json").unlink()
    before = local_files(run)
    config = run / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    out = train([f"--config_path={config}", "--resume=true", "--steps=220", f"--output_dir={run}"], check=False)
    log = out.stdout + out.stderr
    assert out.returncode != 0, log[-3000:]
    assert f"error: cannot resume exactly: {state} lacks buffers.safetensors/state.json" in log, log[-3000:]
    assert "expert trajectories" not in log  # the run (experts, buffers, env) was never built
    assert local_files(run) == before


@pytest.mark.slow
def test_a_signal_at_the_step_of_the_last_checkpoint_keeps_it_as_written(trained: Path, tmp_path: Path, caplog):
    """Right after a save (or a resume) the state is that checkpoint's: a signal then must not rewrite it in place."""
    from types import SimpleNamespace

    from lerobot_sd2ail.context import TrainContext
    from lerobot_sd2ail.signals import SignalCheckpointer, is_complete_checkpoint

    run = tmp_path / "run"
    shutil.copytree(trained, run, symlinks=True)
    last = (run / "checkpoints" / "last").resolve()
    step = int(last.name)
    assert step == 200 and is_complete_checkpoint(last, step) and not is_complete_checkpoint(last, step + 1)
    assert not is_complete_checkpoint(run / "checkpoints" / "000100", 100)  # written, but not the one `last` names
    written = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in last.rglob("*") if p.is_file()}
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        context = TrainContext(step, 3, [0], "mujoco", "Hopper-v5", {}, None, 1, 0,
                               SimpleNamespace(output_dir=run, steps=step))
        checkpointer = SignalCheckpointer(context)
        checkpointer._request(signal.SIGTERM, None)
        optimizer = preprocessor = postprocessor = None  # the locals of lerobot-train's loop that the saver reads
        with caplog.at_level(logging.WARNING, "lerobot_sd2ail.signals"), pytest.raises(SystemExit) as exited:
            checkpointer.checkpoint_if_requested(policy=None)  # a save would fail on these None parts
        del optimizer, preprocessor, postprocessor
        assert exited.value.code == 128 + signal.SIGTERM
        assert f"keeping written checkpoint {run / 'checkpoints' / last.name} before exiting" in caplog.text
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    assert {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in last.rglob("*") if p.is_file()} == written
    assert (run / "checkpoints" / "last").resolve() == last
