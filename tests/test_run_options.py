"""Run options of the sd2ail policy, in process: the eta schedule, `disc_updates_every`, `env_steps_per_update`,
action bounds other than [-1, 1] (InvertedPendulum-v5: [-3, 3]) and `predict_action_chunk`."""

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import DEMO_REPO_ID
from expert_policies import pendulum_push
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_sd2ail.cli import main
from lerobot_sd2ail.collector import Collector
from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig
from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy
from lerobot_sd2ail.replay import AgentReplay

PENDULUM, PENDULUM_TASK = "test/pendulum_demos", "InvertedPendulum-v5"


def make(root: Path, repo_id: str = DEMO_REPO_ID, **overrides) -> SD2AILPolicy:
    settings = {"device": "cpu", "warmup_steps": 20, "agent_batch_size": 32, "expert_batch_size": 8,
                "num_generated_per_update": 32, "replay_capacity": 1000, "disc_hidden_dim": 32,
                "actor_hidden_dims": [32, 32], "critic_hidden_dims": [32, 32]}
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    return make_policy(SD2AILConfig(**{**settings, **overrides}), ds_meta=meta)


class Trainer:
    """lerobot-train's loop around the policy: forward, backward, one Adam step, update()."""

    def __init__(self, policy: SD2AILPolicy):
        self.policy, self.optimizer = policy, torch.optim.Adam(policy.get_optim_params())

    def step(self) -> dict:
        loss, metrics = self.policy.forward({})
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.policy.update()
        return metrics


def record_etas(buffer, etas: list[float]) -> None:
    """Note the eta of every `buffer.sample` call (then sample as usual)."""
    sample = buffer.sample

    def noted(batch_size: int, eta: float):
        etas.append(eta)
        return sample(batch_size, eta)

    buffer.sample = noted


def test_eta_anneals_linearly_from_eta_start_to_eta_end(hopper_demos):
    policy = make(hopper_demos, eta_start=0.2, eta_end=1.0, eta_anneal_steps=6)
    trainer = Trainer(policy)
    trainer.step()  # builds the run (warm-up: no update)
    expert_etas, pseudo_etas, reported = [], [], []
    record_etas(policy.online_run.experts, expert_etas)
    record_etas(policy.online_run.pseudo, pseudo_etas)
    for _ in range(29):
        reported += [m["eta"] for m in [trainer.step()] if "eta" in m]
    expected = [0.2 + 0.8 * min(1.0, k / 6) for k in range(11)]  # updates 0..10 after 20 warm-up steps
    assert reported == pytest.approx(expected) and expert_etas == pytest.approx(expected)
    assert pseudo_etas == pytest.approx(expected[1:])  # the pseudo buffer is empty at the first update
    assert policy.learner.eta() == 1.0


def test_the_discriminator_and_synthesis_run_every_disc_updates_every_updates(hopper_demos):
    policy = make(hopper_demos, disc_updates_every=3)
    trainer = Trainer(policy)
    done = []
    for _ in range(19 + 9):  # 19 warm-up steps, then 9 updates
        before = [p.detach().clone() for p in policy.discriminator.parameters()]
        tau = policy.online_run.tau_conf if policy.online_run else None
        metrics = trainer.step()
        if policy.online_run.did_update:
            moved = any(not torch.equal(a, b) for a, b in zip(before, policy.discriminator.parameters(), strict=True))
            done.append(("loss_discriminator" in metrics, moved, policy.online_run.tau_conf != tau))
    assert done == [(k % 3 == 0,) * 3 for k in range(9)]  # D loss, D weights, synthesis (tau from its real batch)
    assert all("loss_critic" in m for m in [trainer.step()])  # SAC updates every time
    from lerobot_sd2ail.checkpoint_extras import checkpoint_summary

    assert checkpoint_summary(policy)["switches"]["disc_updates_every"] == 3  # the model card lists the deviation


def test_each_update_collects_env_steps_per_update_env_steps(hopper_demos):
    policy = make(hopper_demos, env_steps_per_update=3, num_generated_per_update=256)
    trainer = Trainer(policy)
    for step in range(1, 13):
        metrics = trainer.step()
        run = policy.online_run
        assert metrics["env_steps"] == 3 * step == len(run.replay) and run.lerobot_steps(3) == step
    assert run.updates == 6  # steps 7..12: the first with more than the 20 warm-up env steps is step 7
    generated_at = run.pseudo.info[: len(run.pseudo), 1]
    assert len(run.pseudo) > 0 and set(generated_at.tolist()) <= set(range(7, 13))  # lerobot-train steps



def test_warm_up_actions_are_uniform_in_the_unit_box(hopper_demos):
    """fd_random_real's baseline and the replay's first transitions are U[-1, 1]^d actions, not the policy's."""
    policy = make(hopper_demos, warmup_steps=300, env_steps_per_update=30)
    trainer = Trainer(policy)
    for _ in range(10):
        trainer.step()
    actions = policy.online_run.replay.storage["action"][:300].double()
    assert actions.shape == (300, 3) and actions.abs().max() <= 1.0
    assert actions.mean().abs() < 0.1 and abs(actions.var() - 1 / 3) < 0.05  # U[-1, 1]: mean 0, variance 1/3
    assert abs(torch.corrcoef(actions.T)[0, 1]) < 0.2  # independent dims

# ------------------------------------------------------------------------------------------ action bounds
@pytest.fixture(scope="module")
def pendulum_demos(tmp_path_factory) -> Path:
    """3 recorded InvertedPendulum-v5 episodes of 40 steps whose env-scale actions are +-2."""
    root = tmp_path_factory.mktemp("pendulum") / "demos"
    argv = ["record", "--policy.path", "expert_policies:pendulum_push", "--task", PENDULUM_TASK, "--episodes", "3",
            "--seed", "0", "--max-steps", "40", "--repo-id", PENDULUM, "--root", str(root)]
    assert main(argv) == 0
    return root


def recorded(root: Path) -> tuple[np.ndarray, np.ndarray]:
    frames = LeRobotDataset(PENDULUM, root=root).hf_dataset.with_format("numpy")
    observations, actions = np.asarray(frames[OBS_STATE]), np.asarray(frames[ACTION])
    return observations.reshape(len(observations), 4), actions.reshape(len(actions), 1)


def test_recorded_actions_keep_the_env_scale(pendulum_demos):
    observations, actions = recorded(pendulum_demos)
    assert len(actions) == 120 and (np.abs(actions) == 2.0).all() and (actions > 0).any() and (actions < 0).any()
    np.testing.assert_allclose(actions, np.stack([pendulum_push(o) for o in observations]), rtol=1e-6)


def test_policy_actions_map_onto_the_env_bounds(pendulum_demos):
    space = gym.make(PENDULUM_TASK).action_space
    policy = make(pendulum_demos, PENDULUM)
    assert (space.low.tolist(), space.high.tolist()) == ([-3.0], [3.0])
    assert (policy.action_low.tolist(), policy.action_high.tolist()) == ([-3.0], [3.0])
    unit = torch.linspace(-1, 1, 9)[:, None]
    env_scale = policy.to_env_action(unit)
    torch.testing.assert_close(env_scale, 3.0 * unit)  # low + (u + 1) / 2 (high - low) with low, high = -3, 3
    torch.testing.assert_close(policy.from_env_action(env_scale), unit)
    assert policy.from_env_action(torch.tensor([[4.5], [-7.0]])).tolist() == [[1.0], [-1.0]]  # outside: clamped
    Trainer(policy).step()  # builds the expert buffers
    _, actions = recorded(pendulum_demos)
    in_buffer = torch.cat([b.data[: b.count, 4:] for b in policy.online_run.experts.buffers])
    np.testing.assert_allclose(in_buffer.numpy(), actions / 3.0, rtol=1e-6)


def test_the_collector_steps_the_env_at_its_scale():
    collector = Collector(PENDULUM_TASK, {}, seed=0, ignore_terminations=False)
    replay = AgentReplay(10, 4, 1)
    unit = [0.5, -0.9, 0.25]
    for a in unit:
        collector.step(np.array([a]), replay)
    scaled, unscaled = gym.make(PENDULUM_TASK), gym.make(PENDULUM_TASK)
    scaled.reset(seed=0)
    unscaled.reset(seed=0)
    expected = np.stack([scaled.step(np.array([3.0 * a]))[0] for a in unit])
    wrong = np.stack([unscaled.step(np.array([a]))[0] for a in unit])
    assert replay.storage["action"][:3, 0].tolist() == pytest.approx(unit)  # the replay keeps [-1, 1]
    np.testing.assert_allclose(replay.storage["next_obs"][:3].numpy(), expected, rtol=1e-6, atol=1e-7)
    assert not np.allclose(expected, wrong, atol=1e-4)  # the two scales are told apart


@pytest.mark.parametrize(("env_task", "limit"), [("Hopper-v5", 30), ("Walker2d-v5", 1000)])
def test_training_episodes_end_at_env_episode_length_on_the_task_lerobot_train_evaluates(hopper_demos, env_task,
                                                                                          limit):
    """--env.episode_length=30 cuts every training episode at 30 env steps (truncated, bootstrapped); an --env.task
    other than the trained one leaves the task's own 1000 (zero actions keep Hopper up past 65 steps)."""
    from types import SimpleNamespace

    from lerobot_sd2ail.context import TrainContext
    from lerobot_sd2ail.online import OnlineRun

    policy = make(hopper_demos)
    x = policy.model_input(np.zeros((5, policy.config.obs_dim)), np.zeros((5, policy.config.action_dim)))
    context = TrainContext(50, 0, None, "mujoco", env_task, {}, None, 1, 0, SimpleNamespace(), episode_length=30)
    collector = OnlineRun.start(policy.config, context, [x]).collector
    replay = AgentReplay(100, policy.config.obs_dim, policy.config.action_dim)
    for _ in range(65):
        collector.step(np.zeros(policy.config.action_dim), replay)
    assert collector.env.spec.max_episode_steps == limit
    assert collector.episodes == 65 // limit and collector.episode_length == 65 % limit
    assert not replay.storage["terminated"][:65].any()  # a time limit is bootstrapped
    resets = (replay.storage["next_obs"][:64] != replay.storage["obs"][1:65]).any(1)
    assert resets.nonzero().flatten().tolist() == list(range(limit - 1, 64, limit))


def test_predict_action_chunk_is_one_deterministic_env_scale_action(pendulum_demos):
    policy = make(pendulum_demos, PENDULUM)
    obs = torch.randn(5, 4)
    chunk = policy.predict_action_chunk({OBS_STATE: obs})
    mean, _ = policy.sac.actor.distribution((obs - policy.obs_mean) / policy.obs_std)
    assert chunk.shape == (5, 1, 1)
    torch.testing.assert_close(chunk[:, 0], 3.0 * torch.tanh(mean))
    assert torch.equal(policy.predict_action_chunk({OBS_STATE: obs}), chunk)


@pytest.mark.parametrize("on_signal", [True, False])
def test_checkpoint_on_signal_decides_whether_the_run_takes_sigint_and_sigterm(hopper_demos, on_signal: bool):
    import signal
    from types import SimpleNamespace

    from lerobot_sd2ail.context import TrainContext
    from lerobot_sd2ail.online import OnlineRun

    policy = make(hopper_demos, checkpoint_on_signal=on_signal)
    x = policy.model_input(np.zeros((5, policy.config.obs_dim)), np.zeros((5, policy.config.action_dim)))
    context = TrainContext(50, 0, None, None, None, {}, None, 1, 0, SimpleNamespace())
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        run = OnlineRun.start(policy.config, context, [x])
        taken = [signal.getsignal(s) != handlers[s] for s in handlers]
        assert (run.signals is not None) is on_signal and taken == [on_signal, on_signal]
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def test_the_runs_signal_handlers_hold_through_the_last_update_and_go_back_after_it(hopper_demos):
    """A SIGTERM during the last update's backward, step or synthesis is noted (the run finishes and lerobot-train
    saves), not the default kill; after the last `update()` a first signal lets lerobot-train's save, eval and push
    finish, and gives the handlers back."""
    import signal
    from types import SimpleNamespace

    from lerobot_sd2ail.context import TrainContext

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        policy = make(hopper_demos, warmup_steps=20)
        policy.train_context = TrainContext(22, 0, None, None, None, {}, None, 1, 0, SimpleNamespace())
        trainer = Trainer(policy)
        for _ in range(21):
            trainer.step()
        ours = policy.online_run.signals._request
        loss, _ = policy.forward({})  # the last update, up to its optimizer step
        loss.backward()
        trainer.optimizer.step()
        assert all(signal.getsignal(s) == ours for s in handlers)
        policy.update()
        assert all(signal.getsignal(s) == policy.online_run.signals._finishing for s in handlers)
        policy.online_run.signals._finishing(signal.SIGTERM, None)
        assert all(signal.getsignal(s) == handlers[s] for s in handlers)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def test_tune_allocator_false_leaves_glibc_alone(monkeypatch, hopper_demos):
    import lerobot_sd2ail.process as process

    calls: list[str] = []
    monkeypatch.setattr(process, "tune_allocator", lambda: calls.append("tuned"))
    for tune in (False, True):
        policy = make(hopper_demos, tune_allocator=tune, torch_threads=None)
        Trainer(policy).step()
    assert calls == ["tuned"]


def test_the_bc_term_raises_the_actors_likelihood_of_expert_actions_and_anneals_to_zero(hopper_demos):
    def expert_log_likelihood(policy: SD2AILPolicy) -> float:
        x = policy.online_run.expert_frames()
        with torch.no_grad():
            return float(policy.sac.actor.log_prob(x[:, : policy.config.obs_dim], x[:, policy.config.obs_dim :]).mean())

    likelihood, logged = {}, {}
    for weight in (0.0, 5.0):
        torch.manual_seed(0)
        policy = make(hopper_demos, bc_weight=weight, bc_anneal_steps=60)
        trainer = Trainer(policy)
        logged[weight] = [trainer.step() for _ in range(120)]  # 101 updates
        likelihood[weight] = expert_log_likelihood(policy)
    assert likelihood[5.0] > likelihood[0.0] + 0.5, likelihood
    assert all("loss_bc" not in metrics for metrics in logged[0.0])
    updates = [(m.get("bc_weight"), "loss_bc" in m) for m in logged[5.0][19:]]  # the 20th env step: 1st update
    assert [lam for lam, _ in updates[:3]] == pytest.approx([5.0, 5.0 * 59 / 60, 5.0 * 58 / 60])
    assert all(has for lam, has in updates[:60]) and not any(has for _, has in updates[60:])


def test_the_mse_bc_term_pulls_the_mean_action_to_the_experts_and_leaves_sigma_alone(hopper_demos):
    """bc_loss=mse: the deterministic action nears the expert actions (vs no BC term, same seed) while sigma gets no
    gradient from the term; bc_loss=nll moves sigma (it sharpens pi on the expert actions)."""
    error, sigma_grad = {}, {}
    for weight, kind in ((0.0, "mse"), (5.0, "mse"), (5.0, "nll")):
        torch.manual_seed(0)
        policy = make(hopper_demos, bc_weight=weight, bc_loss=kind, bc_anneal_steps=1000)
        trainer = Trainer(policy)
        for _ in range(120):
            trainer.step()
        obs_dim = policy.config.obs_dim
        x = policy.online_run.expert_frames()
        with torch.no_grad():
            error[weight, kind] = float((policy.sac.actor.deterministic(x[:, :obs_dim]) - x[:, obs_dim:]).pow(2).mean())
        actor = policy.sac.actor
        actor.zero_grad()
        actor.bc_loss(x[:, :obs_dim], x[:, obs_dim:], kind).backward()
        head = actor.head.weight.grad  # rows [:act_dim] give the mean, [act_dim:] the log std
        sigma_grad[kind] = float(head[head.shape[0] // 2 :].abs().sum())
    assert error[5.0, "mse"] < 0.7 * error[0.0, "mse"], error  # 0.12 vs 0.27 (seed 0)
    assert sigma_grad["mse"] == 0.0 and sigma_grad["nll"] > 0.0
