"""The sd2ail policy: metrics, save/load, variants, the actor average, observations, bad datasets and checkpoints,
the PEDR update and the pseudo-expert export."""

import numpy as np
import pytest
import torch
from conftest import DEMO_REPO_ID
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy
from lerobot.utils.constants import OBS_STATE
from safetensors.torch import load_file, save_file

from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig
from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy


def make(hopper_demos, **overrides) -> SD2AILPolicy:
    meta = LeRobotDatasetMetadata(DEMO_REPO_ID, root=hopper_demos)
    settings = {"device": "cpu", "warmup_steps": 20, "agent_batch_size": 32, "expert_batch_size": 8,
                "num_generated_per_update": 32, "replay_capacity": 1000, "disc_hidden_dim": 32,
                "actor_hidden_dims": [32, 32], "critic_hidden_dims": [32, 32]}
    config = SD2AILConfig(**{**settings, **overrides})
    return make_policy(config, ds_meta=meta)


def train_steps(policy: SD2AILPolicy, n: int) -> tuple[torch.Tensor, dict]:
    optimizer = torch.optim.Adam(policy.get_optim_params())
    for _ in range(n):
        loss, metrics = policy.forward({})
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
    return loss, metrics



def test_forward_metrics_and_save_load(hopper_demos, tmp_path):
    policy = make(hopper_demos)
    loss, metrics = train_steps(policy, 40)
    assert torch.isfinite(loss)
    for key in ("d_real", "d_agent", "d_pseudo", "tau", "pseudo_admitted", "pseudo_buffer", "alpha",
                "loss_discriminator", "loss_critic", "loss_actor", "loss_temperature", "env_steps"):
        assert key in metrics and np.isfinite(metrics[key]), key
    assert metrics["pseudo_buffer"] > 0 and metrics["env_steps"] == 40
    policy.save_pretrained(tmp_path / "model")
    loaded = SD2AILPolicy.from_pretrained(tmp_path / "model")
    obs = torch.randn(4, 11)
    batch = {"observation.state": obs}
    assert torch.equal(policy.select_action(batch), loaded.select_action(batch))
    env_action = torch.rand(4, 3) * 2 - 1
    torch.manual_seed(3)
    d1 = policy.confidence(obs, env_action)
    torch.manual_seed(3)
    d2 = loaded.confidence(obs, env_action)
    assert torch.equal(d1, d2)
    assert loaded.config.env_task == "Hopper-v5" and loaded.config.action_low == [-1.0, -1.0, -1.0]
    assert not (tmp_path / "sd2ail_state").exists()  # buffers go only into lerobot-train checkpoints


@pytest.mark.parametrize(
    "overrides, name",
    [
        ({}, "SD2AIL"),
        ({"use_pseudo_experts": False, "use_pedr": False}, "DiffAIL"),
        ({"use_pedr": False}, "pseudo-only"),
        ({"use_pseudo_experts": False}, "PEDR-only"),
        ({"discriminator_type": "mlp"}, "GAIL (MLP discriminator)"),
        ({"reward_source": "env"}, "SAC (env reward)"),
        ({"behavior_cloning": True}, "BC"),
        ({"gradient_penalty_weight": 0.1}, "SD2AIL"),
    ],
)
def test_every_variant_builds_and_trains_as_its_name_says(hopper_demos, overrides, name):
    from lerobot_sd2ail.discriminator import DiffusionDiscriminator, MLPDiscriminator

    policy = make(hopper_demos, **overrides)
    assert policy.config.variant == name
    initial = [p.detach().clone() for p in policy.sac.actor.parameters()]
    loss, metrics = train_steps(policy, 25)
    assert torch.isfinite(loss) and loss.requires_grad
    assert not all(torch.equal(p, q) for p, q in zip(policy.sac.actor.parameters(), initial, strict=True))
    run = policy.online_run
    assert ("pseudo_buffer" in metrics) == (name in ("SD2AIL", "pseudo-only")) == (run.pseudo is not None)
    assert ("d_real" in metrics) == (name not in ("SAC (env reward)", "BC"))
    discriminator = {"SAC (env reward)": type(None), "BC": type(None), "GAIL (MLP discriminator)": MLPDiscriminator}
    assert isinstance(policy.discriminator, discriminator.get(name, DiffusionDiscriminator))
    prioritized = name in ("SD2AIL", "PEDR-only", "GAIL (MLP discriminator)")
    leaves = torch.cat([b.tree.leaves(torch.arange(b.count)) for b in run.experts.buffers])
    assert bool((leaves != 1.0).any()) == prioritized  # PEDR refreshed priorities; else all stay at the initial 1
    _, _, weights = run.experts.sample(64, eta=0.4)
    assert bool((weights != 1.0).any()) == prioritized
    assert (run.replay is None) == (name == "BC")  # BC never steps the env
    assert ("loss_gp" in metrics) == ("gradient_penalty_weight" in overrides)


def test_the_bc_rows_logged_metrics_reach_the_bench_report_by_update(hopper_demos, caplog):
    """The BC row steps no env: its log lines carry its updates, which the bench's log parser keys them by."""
    import logging

    from lerobot_sd2ail.bench_report import parse_log

    policy = make(hopper_demos, behavior_cloning=True, log_freq=5)
    with caplog.at_level(logging.INFO, logger="lerobot_sd2ail"):
        train_steps(policy, 10)
    _, metrics = parse_log(caplog.text)
    assert [m["updates"] for m in metrics] == [5, 10] and all("loss_bc" in m for m in metrics)


@pytest.mark.parametrize("bc_loss", ["nll", "mse"])
def test_the_bc_row_trains_on_the_chosen_bc_loss_of_the_expert_batch_it_draws(hopper_demos, bc_loss):
    policy = make(hopper_demos, behavior_cloning=True, bc_loss=bc_loss)
    policy.forward({})  # starts the run
    experts, drawn = policy.online_run.experts, []
    sample = experts.sample

    def recorded(*args, **kwargs):
        drawn.append(sample(*args, **kwargs))
        return drawn[-1]

    experts.sample = recorded
    loss, metrics = policy.forward({})
    (_, x_e, _), = drawn
    s, a = x_e[:, :11], x_e[:, 11:]
    with torch.no_grad():
        mean, log_std = policy.sac.actor.distribution(s)
        if bc_loss == "mse":  # ||tanh(mu(s_E)) - a_E||^2, summed over action dims
            expected = (torch.tanh(mean) - a).pow(2).sum(-1).mean()
        else:  # -log pi(a_E|s_E) of the tanh-squashed Gaussian
            u = torch.atanh(a.clamp(-1 + 1e-6, 1 - 1e-6))
            tanh = torch.distributions.transforms.TanhTransform()
            expected = -(torch.distributions.Normal(mean, log_std.exp()).log_prob(u)
                         - tanh.log_abs_det_jacobian(u, a)).sum(-1).mean()
    assert x_e.shape[0] == policy.config.agent_batch_size
    assert loss.item() == pytest.approx(expected.item(), rel=1e-4)


def test_temperature_lr_zero_keeps_alpha_fixed(hopper_demos):
    tuned = make(hopper_demos, init_temperature=0.1)
    fixed = make(hopper_demos, init_temperature=0.1, temperature_lr=0.0)
    train_steps(tuned, 30)
    train_steps(fixed, 30)
    assert tuned.sac.alpha.item() != pytest.approx(0.1, rel=1e-6)
    assert fixed.sac.alpha.item() == pytest.approx(0.1, rel=1e-6)


def test_the_actor_average_follows_every_update_and_acts_only_in_evaluation(hopper_demos, tmp_path):
    tau = 0.1
    policy = make(hopper_demos, actor_ema_tau=tau)
    init = [p.detach().clone() for p in policy.sac.actor.parameters()]
    assert all(torch.equal(p, q) for p, q in zip(policy.sac.actor_ema.parameters(), init, strict=True))
    with torch.no_grad():  # an average away from theta: a lerp in the warm-up would move it
        for p in policy.sac.actor_ema.parameters():
            p.add_(1.0)
    optimizer = torch.optim.Adam(policy.get_optim_params())
    expected = [p.detach().clone() for p in policy.sac.actor_ema.parameters()]
    for _ in range(30):
        loss, _ = policy.forward({})
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
        if policy.online_run.did_update:  # theta_bar <- tau theta + (1 - tau) theta_bar after each update only
            expected = [tau * p.detach() + (1 - tau) * e for p, e in zip(policy.sac.actor.parameters(), expected,
                                                                          strict=True)]
    assert policy.online_run.updates == 11  # the step collecting the 20th transition updates
    for ema, e in zip(policy.sac.actor_ema.parameters(), expected, strict=True):
        assert torch.allclose(ema, e, atol=1e-6)
    assert not any(p.requires_grad for p in policy.sac.actor_ema.parameters())
    assert not any(torch.equal(p, q) for p, q in zip(policy.sac.actor_ema.parameters(), policy.sac.actor.parameters(),
                                                     strict=True))
    obs = torch.randn(5, 11)
    batch = {"observation.state": obs}
    normalised = policy.normalize_obs(obs)
    with torch.no_grad():
        by_ema = policy.to_env_action(policy.sac.actor_ema.deterministic(normalised))
        by_online = policy.to_env_action(policy.sac.actor.deterministic(normalised))
    assert torch.equal(policy.select_action(batch), by_ema)
    torch.manual_seed(4)
    sampled = policy.select_action(batch, deterministic=False)
    torch.manual_seed(4)
    with torch.no_grad():
        assert torch.equal(sampled, policy.to_env_action(policy.sac.actor.sample(normalised)[0]))  # online explores
    policy.save_pretrained(tmp_path / "model")
    loaded = SD2AILPolicy.from_pretrained(tmp_path / "model")
    assert torch.equal(loaded.select_action(batch), by_ema)
    as_lerobot_eval = PreTrainedConfig.from_pretrained(tmp_path / "model", cli_overrides=["--eval_actor=online"])
    online = SD2AILPolicy.from_pretrained(tmp_path / "model", config=as_lerobot_eval)  # --policy.eval_actor=online
    assert online.config.eval_actor == "online" and torch.equal(online.select_action(batch), by_online)


def test_a_checkpoint_loads_into_a_config_that_keeps_or_drops_the_actor_average(hopper_demos, tmp_path):
    """Fine-tuning across the switch: a checkpoint without an average starts one at its actor; a config without
    actor_ema_tau leaves the checkpoint's average out and acts with its online actor."""
    plain, averaged = make(hopper_demos), make(hopper_demos, actor_ema_tau=0.1)
    with torch.no_grad():
        for p in averaged.sac.actor_ema.parameters():
            p.mul_(0.5)
    plain.save_pretrained(tmp_path / "plain")
    averaged.save_pretrained(tmp_path / "averaged")
    batch = {"observation.state": torch.randn(4, 11)}
    started = PreTrainedConfig.from_pretrained(tmp_path / "plain", cli_overrides=["--actor_ema_tau=0.01"])
    started = SD2AILPolicy.from_pretrained(tmp_path / "plain", config=started)
    for p, q in zip(started.sac.actor_ema.parameters(), plain.sac.actor.parameters(), strict=True):
        assert torch.equal(p, q)
    assert torch.equal(started.select_action(batch), plain.select_action(batch))
    dropped = PreTrainedConfig.from_pretrained(tmp_path / "averaged", cli_overrides=["--actor_ema_tau=0"])
    dropped = SD2AILPolicy.from_pretrained(tmp_path / "averaged", config=dropped)
    assert dropped.sac.actor_ema is None
    averaged.config.eval_actor = "online"
    assert torch.equal(dropped.select_action(batch), averaged.select_action(batch))


def test_observation_statistics_come_from_the_selected_episodes_only(hopper_demos):
    from lerobot_sd2ail.datasets import load_expert_arrays

    policy = make(hopper_demos, expert_episodes=[1])
    dataset_wide = policy.obs_mean.clone()  # from the metadata's stats over all 4 episodes
    policy.forward({})
    obs = torch.from_numpy(load_expert_arrays(DEMO_REPO_ID, hopper_demos, [1], "Hopper-v5").observations).double()
    assert torch.allclose(policy.obs_mean.double(), obs.mean(0), atol=1e-6)
    std = obs.std(0, correction=0).clamp(min=policy.config.obs_std_floor)
    assert torch.allclose(policy.obs_std.double(), std, atol=1e-6)
    assert not torch.allclose(dataset_wide, policy.obs_mean, atol=1e-3)


@pytest.mark.parametrize("floor", [0.01, 2.0])
def test_raw_observations_when_normalisation_is_off(hopper_demos, floor: float):
    policy = make(hopper_demos, normalize_observations=False, obs_std_floor=floor)  # the floor bounds fitted stds only
    policy.forward({})
    assert torch.equal(policy.obs_mean, torch.zeros(11)) and torch.equal(policy.obs_std, torch.ones(11))
    obs = torch.randn(5, 11) * 3
    assert torch.equal(policy.normalize_obs(obs), obs)


def test_obs_clip_bounds_every_normalised_dim_for_the_actor_the_discriminator_and_the_pseudo_experts(hopper_demos):
    policy = make(hopper_demos, obs_clip=3.0)
    policy.forward({})
    torch.manual_seed(0)
    candidates = policy.discriminator.diffusion.sample(2000)  # untrained eps_phi: reverse chains reach far from 0
    assert candidates[:, :11].abs().max() == 3.0 and candidates[:, 11:].abs().max() <= 1.0
    obs = policy.obs_mean + policy.obs_std * torch.tensor([[-50.0, 2.0, 10.0, *[0.5] * 8]])  # z = -50, 2, 10, ...
    expected = torch.tensor([[-3.0, 2.0, 3.0, *[0.5] * 8]])
    assert torch.allclose(policy.normalize_obs(obs), expected, atol=1e-4)
    action = torch.zeros(1, 3)
    assert torch.allclose(policy.model_input(obs, policy.to_env_action(action))[:, :11], expected, atol=1e-4)
    with torch.no_grad():  # the actor acts on the clipped observation
        by_hand = policy.to_env_action(policy.sac.actor.deterministic(expected))
        assert torch.allclose(policy.select_action({OBS_STATE: obs}), by_hand, atol=1e-5)


def test_model_input_is_normalised_observations_and_unit_actions(hopper_demos):
    policy = make(hopper_demos)
    policy.forward({})  # fits the observation statistics
    obs, env_action = torch.randn(6, 11) * 3, torch.tensor([[-2.0, 0.5, 1.5]]).repeat(6, 1)
    x = policy.model_input(obs, env_action)
    assert policy.obs_mean.abs().min() > 0 and not torch.allclose(policy.obs_std, torch.ones(11))  # fitted
    assert torch.allclose(x[:, :11], (obs - policy.obs_mean) / policy.obs_std)
    assert torch.equal(policy.model_input(obs.double().numpy(), env_action.numpy()), x)  # arrays of any float dtype
    assert torch.equal(x[:, 11:], torch.tensor([[-1.0, 0.5, 1.0]]).repeat(6, 1))  # Hopper's bounds are ±1; clamped


def test_dataset_env_mismatch_is_a_clear_error(hopper_demos):
    with pytest.raises(ValueError, match="observation.state dim 11 but Walker2d-v5 expects dim 17"):
        make(hopper_demos, env_task="Walker2d-v5")
    with pytest.raises(ValueError, match="unknown task 'Hoppr-v5'"):
        make(hopper_demos, env_task="Hoppr-v5")


def test_image_only_dataset_is_a_clear_error():
    from lerobot.configs.types import FeatureType, PolicyFeature

    config = SD2AILConfig(
        device="cpu",
        input_features={"observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 64, 64))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (3,))},
    )
    with pytest.raises(ValueError, match=r"needs a state observation 'observation.state'.*image-only"):
        SD2AILPolicy(config)


def test_corrupted_or_mismatched_checkpoints_fail_clearly(hopper_demos, tmp_path):
    policy = make(hopper_demos)
    policy.save_pretrained(tmp_path / "good")
    weights = tmp_path / "good" / "model.safetensors"
    for name, damage in [("truncated", lambda b: b[: len(b) // 2]), ("garbage", lambda b: b"\x00" * 64)]:
        bad = tmp_path / name
        bad.mkdir()
        (bad / "config.json").write_bytes((tmp_path / "good" / "config.json").read_bytes())
        (bad / "model.safetensors").write_bytes(damage(weights.read_bytes()))
        with pytest.raises(ValueError, match="corrupted sd2ail checkpoint"):
            SD2AILPolicy.from_pretrained(bad)
    state = load_file(str(weights))
    state["sac.log_alpha"] = torch.tensor(float("nan"))
    (tmp_path / "nan").mkdir()
    (tmp_path / "nan" / "config.json").write_bytes((tmp_path / "good" / "config.json").read_bytes())
    save_file(state, str(tmp_path / "nan" / "model.safetensors"))
    with pytest.raises(ValueError, match=r"non-finite values in \['sac.log_alpha'\]"):
        SD2AILPolicy.from_pretrained(tmp_path / "nan")
    make(hopper_demos, disc_hidden_dim=48).save_pretrained(tmp_path / "wide")
    (tmp_path / "wide" / "config.json").write_bytes((tmp_path / "good" / "config.json").read_bytes())
    with pytest.raises(ValueError, match="does not fit its config.json: .*shape mismatch"):
        SD2AILPolicy.from_pretrained(tmp_path / "wide")
    assert weights.is_file() and SD2AILPolicy.from_pretrained(tmp_path / "good") is not None


def test_an_analysis_metric_that_cannot_be_computed_is_left_out(hopper_demos):
    """One expert frame gives no covariance: the Fréchet distances are missing, the correlation and training go on."""
    from lerobot_sd2ail.run_metrics import TrainingAnalysis

    policy = make(hopper_demos, expert_episodes=[0])
    train_steps(policy, 25)  # past the 20-step warm-up
    run = policy.online_run
    (buffer,) = run.experts.buffers
    buffer.count = 1
    rewards = (torch.tensor([0.0, 1.0, 2.0]), torch.tensor([0.0, 2.0, 4.0]))
    buffers = (run.experts, run.pseudo, run.replay, run.collector.env_steps)
    metrics = TrainingAnalysis().metrics(*buffers, rewards, 20, policy.normalize_obs)
    assert metrics == {"reward_env_corr": pytest.approx(1.0)}
    constant = (torch.ones(3), torch.tensor([0.0, 2.0, 4.0]))  # no correlation is defined
    assert TrainingAnalysis().metrics(*buffers, constant, 20, policy.normalize_obs) == {}


def test_lerobots_factory_gives_the_plugins_processors_and_they_pass_raw_values(hopper_demos):
    """Identity normalisation (the policy normalises observations itself): batch dim in, raw env-scale actions out."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.constants import ACTION, OBS_STATE

    policy = make(hopper_demos)
    meta = LeRobotDatasetMetadata(DEMO_REPO_ID, root=hopper_demos)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, dataset_stats=meta.stats)
    assert [type(s).__name__ for s in preprocessor.steps] == [
        "RenameObservationsProcessorStep", "AddBatchDimensionProcessorStep", "DeviceProcessorStep",
        "NormalizerProcessorStep"]
    obs = torch.randn(11) * 5
    batch = preprocessor({OBS_STATE: obs})
    assert torch.equal(batch[OBS_STATE], obs[None])
    action = policy.select_action(batch)
    assert torch.equal(postprocessor(action), action) and action.shape == (1, 3)
    assert ACTION in policy.config.output_features


def test_an_update_weights_its_bce_by_pedr_refreshes_its_batchs_priorities_and_moves_the_targets_once(hopper_demos):
    policy = make(hopper_demos, expert_batch_size=16)
    train_steps(policy, 25)  # past the warm-up: updates run
    run, cfg = policy.online_run, policy.config
    seen: dict[str, object] = {}
    sample_experts, sample_pseudo = run.experts.sample, run.pseudo.sample
    train_confidence = policy.discriminator.train_confidence
    run.experts.sample = lambda *a: seen.setdefault("experts", sample_experts(*a))
    run.pseudo.sample = lambda *a: seen.setdefault("pseudo", sample_pseudo(*a))
    policy.discriminator.train_confidence = lambda x: seen.setdefault("d", train_confidence(x))
    expert_leaves = [buf.tree.leaves(torch.arange(buf.count)).clone() for buf in run.experts.buffers]
    target_before = [p.detach().clone() for p in policy.sac.critic_target.parameters()]
    _, metrics = train_steps(policy, 1)

    idx_e, idx_p, d = seen["experts"][0], seen["pseudo"][0], seen["d"].detach().double()
    n_e = sum(i.numel() for i in idx_e)
    d_e = d[:n_e].split([i.numel() for i in idx_e])
    # the loss terms by hand from the drawn weights and the batch's D (expert, agent, pseudo rows in that order)
    w_e, w_p = seen["experts"][2].double(), seen["pseudo"][2].double()
    d_real, d_agent, d_pseudo = d[:n_e], d[n_e : n_e + cfg.agent_batch_size], d[n_e + cfg.agent_batch_size :]

    def log(x: torch.Tensor) -> torch.Tensor:
        return x.clamp(cfg.reward_eps, 1 - cfg.reward_eps).log()

    assert (w_e < 1).any() and (w_p < 1).any()  # PEDR weights, not ones
    assert metrics["loss_d_expert"] == pytest.approx(float((w_e * -log(d_real)).mean()), rel=1e-5)
    assert metrics["loss_d_agent"] == pytest.approx(float(-log(1 - d_agent).mean()), rel=1e-5)
    assert metrics["loss_d_pseudo"] == pytest.approx(float((w_p * -log(d_pseudo)).mean()), rel=1e-5)
    means = (metrics["d_real"], metrics["d_agent"], metrics["d_pseudo"])
    assert means == pytest.approx((float(d_real.mean()), float(d_agent.mean()), float(d_pseudo.mean())), rel=1e-5)
    checks = [*zip(run.experts.buffers, idx_e, d_e, strict=True), (run.pseudo, idx_p, d[n_e + cfg.agent_batch_size :])]
    assert len(idx_e) == 4 and d.numel() == n_e + cfg.agent_batch_size + cfg.pseudo_batch_size
    for buf, idx, d_batch in checks:
        last = {int(i): float(c) for i, c in zip(idx, d_batch, strict=True)}  # a repeated index keeps its last D
        for i, conf in last.items():  # p_i = min(|1 - D_i| + eps, 1), stored as p_i^zeta
            expected = min(abs(1 - conf) + cfg.priority_eps, 1.0) ** cfg.zeta
            assert buf.tree.leaves(torch.tensor([i])).item() == pytest.approx(expected, rel=1e-9)
    for buf, idx, before in zip(run.experts.buffers, idx_e, expert_leaves, strict=True):
        untouched = torch.ones(buf.count, dtype=torch.bool)
        untouched[idx] = False
        assert torch.equal(buf.tree.leaves(torch.arange(buf.count))[untouched], before[untouched])
    tau = cfg.polyak_tau
    for new, old, online in zip(policy.sac.critic_target.parameters(), target_before, policy.sac.critic.parameters(),
                                strict=True):
        assert torch.allclose(new, tau * online + (1 - tau) * old, atol=1e-6)


def test_an_earlier_pseudo_export_stays_until_the_next_one_is_complete(hopper_demos, tmp_path, monkeypatch):
    from lerobot_sd2ail import checkpoint_extras, synthetic

    policy = make(hopper_demos)
    train_steps(policy, 30)
    root = tmp_path / "pseudo_experts"
    checkpoint_extras.export_pseudo_experts(policy, root, "a test", {"step": 30})
    first = synthetic.read_pseudo_expert_dataset(root, "Hopper-v5")
    files = sorted(p.relative_to(root) for p in root.rglob("*"))

    def fail(*args, **kwargs):
        raise RuntimeError("disk full")

    with monkeypatch.context() as m:
        m.setattr(synthetic, "write_pseudo_expert_dataset", fail)
        with pytest.raises(RuntimeError, match="disk full"):
            checkpoint_extras.export_pseudo_experts(policy, root, "a test", {"step": 40})
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == files
    assert np.array_equal(synthetic.read_pseudo_expert_dataset(root, "Hopper-v5").observations, first.observations)
    train_steps(policy, 10)
    checkpoint_extras.export_pseudo_experts(policy, root, "a test", {"step": 40})
    assert len(synthetic.read_pseudo_expert_dataset(root, "Hopper-v5")) > len(first)
    assert [p.name for p in tmp_path.iterdir()] == ["pseudo_experts"]  # no staged or earlier copy left


def test_the_exported_pseudo_buffer_is_oldest_first_after_its_ring_wraps(hopper_demos):
    from lerobot_sd2ail.synthetic import buffer_contents

    policy = make(hopper_demos, pseudo_buffer_capacity=50)
    train_steps(policy, 40)
    pseudo = policy.online_run.pseudo
    assert pseudo.count == 50 and pseudo.pos != 0  # wrapped, overwriting from slot 0
    contents = buffer_contents(policy)
    steps = contents.generated_at_step
    assert len(contents) == 50 and (np.diff(steps) >= 0).all() and steps[-1] == pseudo.info[:, 1].max()
    for slot, row in ((pseudo.pos, 0), (pseudo.pos - 1, -1)):  # the oldest surviving row first, the newest last
        obs = pseudo.data[slot, :11] * policy.obs_std + policy.obs_mean  # in the env's units
        assert np.allclose(contents.observations[row], obs.numpy(), atol=1e-5)


@pytest.mark.parametrize("bc, episode_length", [(True, None), (False, 20)])
def test_the_model_card_says_what_ran_and_how_it_was_evaluated(hopper_demos, bc: bool, episode_length: int | None):
    """A BC run has no env steps and no warm-up; an evaluation under --env.episode_length says its limit."""
    from types import SimpleNamespace

    from lerobot_sd2ail.context import TrainContext
    from lerobot_sd2ail.model_card import render_model_card

    policy = make(hopper_demos, behavior_cloning=bc)
    train_steps(policy, 25)
    env = SimpleNamespace(task="Hopper-v5", episode_length=episode_length)
    policy.train_context = TrainContext(25, 3, None, "mujoco", "Hopper-v5", {}, None, 1, 0,
                                        SimpleNamespace(steps=25, eval_freq=25, seed=3, env=env), episode_length)
    eval_info = {"overall": {}, "per_task": [{"metrics": {"sum_rewards": [10.0, 30.0]}}]}  # noqa: F841 (read up the stack, as lerobot-train's local)
    card = str(render_model_card(policy, DEMO_REPO_ID, None, None))
    run = policy.online_run
    if bc:
        assert f"25 of 25 lerobot-train steps: {run.updates} behaviour-cloning updates on the expert frames" in card
        assert "warm-up" not in card and "with its own time limit" in card
    else:
        steps = f"25 of 25 lerobot-train steps: {run.collector.env_steps} env steps, {run.updates} SD2AIL updates"
        assert steps in card
        assert "with episodes of at most 20 steps (--env.episode_length)" in card
    assert "Average return **20.00** over 2 episodes (per episode: 10.0, 30.0)" in card
