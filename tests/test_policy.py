"""The sd2ail policy: confidences, reward, PEDR, synthesis, losses, gradient isolation, save/load, variants."""

import math

import numpy as np
import pytest
import torch
from conftest import DEMO_REPO_ID
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy
from safetensors.torch import load_file, save_file

from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig
from lerobot_sd2ail.diffusion import GaussianDiffusion, Mish
from lerobot_sd2ail.discriminator import bce, discriminator_loss, surrogate_reward
from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy
from lerobot_sd2ail.pedr import PrioritizedBuffer, SumTree
from lerobot_sd2ail.pseudo_experts import synthesize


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


def test_mish_matches_torch():
    x = torch.cat([torch.randn(1000) * 5, torch.tensor([-1000.0, -80.0, 80.0, 1000.0])]).requires_grad_()
    ours = Mish()(x)
    (g_ours,) = torch.autograd.grad(ours.sum(), x)
    ref = torch.nn.functional.mish(x)
    (g_ref,) = torch.autograd.grad(ref.sum(), x)
    assert torch.allclose(ours, ref, atol=1e-5) and torch.allclose(g_ours, g_ref, atol=1e-5)
    with torch.no_grad():
        assert torch.allclose(Mish()(x), ref, atol=1e-5)


def test_mish_second_derivative_matches_torch():
    """The gradient penalty differentiates through Mish's backward (create_graph): second derivatives must be exact."""
    x = torch.cat([torch.randn(1000) * 5, torch.tensor([-1000.0, -80.0, 80.0, 1000.0])]).requires_grad_()
    second = []
    for mish in (Mish(), torch.nn.functional.mish):
        (g,) = torch.autograd.grad(mish(x).sum(), x, create_graph=True)
        second.append(torch.autograd.grad(g.sum(), x)[0])
    ref_finite = torch.isfinite(second[1])  # torch's own is NaN at x = 1000
    assert torch.isfinite(second[0]).all() and ref_finite.sum() >= 1003
    assert torch.allclose(second[0][ref_finite], second[1][ref_finite], atol=1e-5)
    x64 = torch.randn(20, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradgradcheck(Mish(), (x64,))


def test_confidences_against_direct_computation():
    torch.manual_seed(0)
    diff = GaussianDiffusion(5, slice(3, 5), steps=4, hidden_dim=16)
    x0 = torch.randn(7, 5)
    abar = torch.cumprod(1 - torch.linspace(1e-4, 2e-2, 4, dtype=torch.float64), 0).float()
    torch.manual_seed(1)
    d_train = diff.train_confidence(x0)
    torch.manual_seed(1)
    t = torch.randint(0, 4, (7,))
    eps = torch.randn_like(x0)
    x_t = abar[t, None].sqrt() * x0 + (1 - abar[t, None]).sqrt() * eps
    expected = torch.exp(-((diff.eps_model(x_t, t) - eps) ** 2).mean(-1))  # D = exp(-mean_j (eps_hat - eps)^2)
    assert torch.allclose(d_train, expected, atol=1e-6)

    torch.manual_seed(2)
    d_all = diff.confidence(x0)
    torch.manual_seed(2)
    eps_all = torch.randn(4 * 7, 5).view(4, 7, 5)
    per_t = []
    for step in range(4):
        tt = torch.full((7,), step)
        xt = abar[step].sqrt() * x0 + (1 - abar[step]).sqrt() * eps_all[step]
        per_t.append(torch.exp(-((diff.eps_model(xt, tt) - eps_all[step]) ** 2)).mean(-1))
    assert torch.allclose(d_all, torch.stack(per_t).mean(0), atol=1e-6)  # (1/T) sum_t exp(-L(s,a,t))


def test_reward_is_finite_at_the_extremes():
    d = torch.tensor([0.0, 1e-12, 0.3, 1 - 1e-12, 1.0])
    r = surrogate_reward(d, eps=1e-6)
    assert torch.isfinite(r).all()
    top = 1.0 - float(np.float32(1.0 - 1e-6))  # the clamp happens in float32
    assert r[0] == pytest.approx(-math.log(1 - 1e-6), rel=1e-4) and r[-1] == pytest.approx(-math.log(top), rel=1e-6)
    assert r[2] == pytest.approx(-math.log(0.7), rel=1e-6)
    assert (r.diff() >= 0).all()


def test_sum_tree_against_naive():
    gen = torch.Generator().manual_seed(0)
    tree, naive = SumTree(37), torch.zeros(37, dtype=torch.float64)
    for _ in range(20):
        idx = torch.randint(0, 37, (9,), generator=gen)
        val = torch.rand(9, generator=gen, dtype=torch.float64)
        tree.update(idx, val)
        for i, v in zip(idx.tolist(), val.tolist(), strict=True):  # last write wins, as in the tree
            naive[i] = v
        assert tree.total == pytest.approx(float(naive.sum()))
    mass = torch.rand(200, generator=gen, dtype=torch.float64) * float(naive.sum())
    expected = torch.searchsorted(naive.cumsum(0), mass, right=True)
    assert torch.equal(tree.find(mass), expected)


def test_pedr_probabilities_weights_and_priority_updates():
    zeta, eps = 0.7, 0.01
    buf = PrioritizedBuffer(8, 2, zeta=zeta, priority_eps=eps)
    buf.add(torch.arange(12.0).view(6, 2))
    d = torch.tensor([0.1, 0.5, 0.9, 0.99, 1.3, 0.0])
    buf.update_priorities(torch.arange(6), d)
    p = ((1 - d).abs() + eps).clamp(max=1.0).double()  # p_i = min(|1 - D_i| + eps, 1)
    P = p**zeta / (p**zeta).sum()  # P(i) = p^zeta / sum p^zeta
    assert torch.allclose(buf.probabilities(torch.arange(6)), P)
    eta = 0.55
    w = (6 * P) ** -eta  # w_i = (N P(i))^-eta, normalised by the largest weight of the sampled batch
    batch = torch.tensor([0, 1, 1, 4])  # without index 3, the buffer's largest weight
    assert torch.allclose(buf.importance_weights(batch, eta).double(), w[batch] / w[batch].max(), atol=1e-6)
    assert buf.importance_weights(batch, eta).max() == 1.0 and w[batch].max() < w.max()


def test_pedr_sampling_frequencies_match_probabilities():
    torch.manual_seed(0)
    buf = PrioritizedBuffer(16, 1, zeta=0.7, priority_eps=0.01)
    buf.add(torch.zeros(10, 1))
    buf.update_priorities(torch.arange(10), torch.linspace(0.0, 0.95, 10))
    counts = torch.zeros(10)
    draws = 0
    for _ in range(400):
        idx, _, _ = buf.sample(50, eta=0.4)
        counts += torch.bincount(idx, minlength=10)
        draws += 50
    expected = buf.probabilities(torch.arange(10)).float() * draws
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 27.9  # chi-square, 9 dof, p = 0.001


def test_uniform_mode_and_fifo():
    buf = PrioritizedBuffer(4, 1, zeta=0.7, priority_eps=0.01, prioritized=False)
    buf.add(torch.arange(6.0).view(6, 1))
    assert len(buf) == 4 and sorted(buf.data.view(-1).tolist()) == [2.0, 3.0, 4.0, 5.0]
    _, _, w = buf.sample(5, eta=0.4)
    assert torch.equal(w, torch.ones(5))


def test_generator_shapes_bounds_and_filter():
    torch.manual_seed(0)
    from lerobot_sd2ail.discriminator import DiffusionDiscriminator

    disc = DiffusionDiscriminator(4, 2, steps=5, hidden_dim=16)
    real = torch.randn(10, 6)
    syn = synthesize(disc, 300, real, tau_conf=1.0)
    assert syn.samples.shape == (300, 6) and syn.confidence.shape == (300,)
    assert syn.samples[:, 4:].abs().max() <= 1.0  # action dims of x_0 clamped to [-1, 1]
    assert syn.samples[:, :4].abs().max() > 1.0  # state dims are not
    assert torch.equal(syn.admitted, syn.confidence > syn.tau_conf)
    assert torch.equal(syn.pseudo_experts, syn.samples[syn.confidence > syn.tau_conf])
    assert 0 < syn.admitted.sum() < 300
    assert synthesize(disc, 50, None, tau_conf=1.0).admitted.sum() == 0  # tau = 1 before any real batch


def test_discriminator_loss_by_hand():
    d_e, w_e = torch.tensor([0.9, 0.6]), torch.tensor([1.0, 0.5])
    d_a = torch.tensor([0.2, 0.7, 0.1])
    d_p, w_p = torch.tensor([0.8]), torch.tensor([0.25])
    loss, terms = discriminator_loss(d_e, w_e, d_a, d_p, w_p, eps=1e-6)
    expert = (-math.log(0.9) * 1.0 - math.log(0.6) * 0.5) / 2
    agent = -(math.log(0.8) + math.log(0.3) + math.log(0.9)) / 3
    pseudo = -math.log(0.8) * 0.25
    assert terms["loss_d_expert"].item() == pytest.approx(expert, rel=1e-5)
    assert terms["loss_d_agent"].item() == pytest.approx(agent, rel=1e-5)
    assert terms["loss_d_pseudo"].item() == pytest.approx(pseudo, rel=1e-5)
    assert loss.item() == pytest.approx(expert + agent + pseudo, rel=1e-5)
    assert bce(torch.tensor([0.0]), 1.0, 1e-6).isfinite().all()


def test_sac_losses_by_hand(hopper_demos):
    policy = make(hopper_demos, reward_source="env")
    sac = policy.sac
    torch.manual_seed(0)
    obs, act, nxt = torch.randn(5, 11), torch.rand(5, 3) * 2 - 1, torch.randn(5, 11)
    rew, done = torch.randn(5), torch.tensor([0.0, 1.0, 0.0, 0.0, 1.0])
    torch.manual_seed(1)
    loss_q = sac.critic_loss(obs, act, rew, nxt, done)
    torch.manual_seed(1)
    with torch.no_grad():
        a2, logp2 = sac.actor.sample(nxt)
        q_next = torch.minimum(*sac.critic_target(nxt, a2))
        y = rew + 0.99 * (1 - done) * (q_next - sac.alpha * logp2)
        q1, q2 = sac.critic(obs, act)
        expected = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
    assert loss_q.item() == pytest.approx(expected.item(), rel=1e-5)

    torch.manual_seed(2)
    loss_pi, loss_alpha, _ = sac.actor_and_temperature_loss(obs)
    torch.manual_seed(2)
    with torch.no_grad():
        mean, log_std = sac.actor.distribution(obs)
        u = mean + log_std.exp() * torch.randn_like(mean)
        a = torch.tanh(u)
        tanh = torch.distributions.transforms.TanhTransform()
        logp = (torch.distributions.Normal(mean, log_std.exp()).log_prob(u) - tanh.log_abs_det_jacobian(u, a)).sum(-1)
        q = torch.minimum(*sac.critic(obs, a))
        penalties = 1e-3 * (mean**2).mean() + 1e-3 * (log_std**2).mean()  # rlkit SAC's policy mean/std regularisers
        assert penalties.item() > 1e-6
        assert loss_pi.item() == pytest.approx(((sac.alpha * logp - q).mean() + penalties).item(), rel=1e-5)
        target_h = -0.5 * 3
        expected_alpha = -(sac.log_alpha * (logp + target_h)).mean()
    assert loss_alpha.item() == pytest.approx(expected_alpha.item(), rel=1e-5)


def grads(module: torch.nn.Module) -> list[torch.Tensor | None]:
    return [p.grad for p in module.parameters()]


def test_gradient_isolation(hopper_demos):
    policy = make(hopper_demos)
    sac = policy.sac
    obs, act = torch.randn(6, 11), torch.rand(6, 3) * 2 - 1
    loss_pi, loss_alpha, _ = sac.actor_and_temperature_loss(obs)
    loss_pi.backward()
    assert all(g is None for g in grads(sac.critic)) and sac.log_alpha.grad is None
    assert any(g is not None and g.abs().sum() > 0 for g in grads(sac.actor))
    policy.zero_grad(set_to_none=True)
    loss_alpha.backward()
    assert all(g is None for g in grads(sac.actor)) and sac.log_alpha.grad is not None
    policy.zero_grad(set_to_none=True)
    loss_q = sac.critic_loss(obs, act, torch.randn(6), torch.randn(6, 11), torch.zeros(6))
    loss_q.backward()
    assert all(g is None for g in grads(sac.actor)) and all(g is None for g in grads(sac.critic_target))
    assert all(g is not None for g in grads(sac.critic))
    policy.zero_grad(set_to_none=True)
    train_steps(policy, 25)  # past warm-up: builds buffers
    policy.zero_grad(set_to_none=True)
    metrics: dict = {}
    loss_d = policy._discriminator_loss(policy._run, torch.cat([obs, act], -1), metrics)
    loss_d.backward()
    assert all(g is None for g in grads(sac))
    assert all(g is not None for g in grads(policy.discriminator))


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
def test_every_variant_builds_and_trains(hopper_demos, overrides, name):
    policy = make(hopper_demos, **overrides)
    assert policy.config.variant == name
    loss, metrics = train_steps(policy, 25)
    assert torch.isfinite(loss) and loss.requires_grad
    assert ("pseudo_buffer" in metrics) == (name in ("SD2AIL", "pseudo-only"))
    assert ("d_real" in metrics) == (name not in ("SAC (env reward)", "BC"))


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


def test_raw_observations_when_normalisation_is_off(hopper_demos):
    policy = make(hopper_demos, normalize_observations=False)
    policy.forward({})
    assert torch.equal(policy.obs_mean, torch.zeros(11)) and torch.equal(policy.obs_std, torch.ones(11))
    obs = torch.randn(5, 11) * 3
    assert torch.equal(policy.normalize_obs(obs), obs)


def test_dataset_env_mismatch_is_a_clear_error(hopper_demos):
    with pytest.raises(ValueError, match="observation.state dim 11 but Walker2d-v5 expects dim 17"):
        make(hopper_demos, env_task="Walker2d-v5")
    with pytest.raises(ValueError, match="unknown task 'Hoppr-v5'"):
        make(hopper_demos, env_task="Hoppr-v5")


def test_training_refuses_a_non_cpu_device(hopper_demos):
    assert SD2AILConfig().device == "cpu"  # not lerobot's auto-selected GPU: the buffers are CPU tensors
    meta = LeRobotDatasetMetadata(DEMO_REPO_ID, root=hopper_demos)
    config = SD2AILConfig()
    config.device = "cuda:0"  # set after __post_init__, which would fall back to the CPU on this machine
    with pytest.raises(ValueError, match="sd2ail trains on the CPU only .* got --policy.device=cuda:0"):
        make_policy(config, ds_meta=meta)


def test_image_only_dataset_is_a_clear_error():
    from lerobot.configs.types import FeatureType, PolicyFeature

    config = SD2AILConfig(
        device="cpu",
        input_features={"observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 64, 64))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (3,))},
    )
    with pytest.raises(ValueError, match=r"needs a state observation 'observation.state'.*image-only"):
        SD2AILPolicy(config)


def test_noise_predictor_time_table_equals_the_concatenated_input():
    torch.manual_seed(0)
    diff = GaussianDiffusion(5, slice(3, 5), steps=6, hidden_dim=16)
    model, x, t = diff.eps_model, torch.randn(9, 5), torch.randint(0, 6, (9,))
    naive = model.mid(torch.cat([x, model.time_mlp(t)], dim=-1))  # eps_phi([x_t; temb(t)])
    ours = model(x, t)
    assert torch.allclose(ours, naive, atol=1e-6)
    params = list(model.parameters())
    for g_ours, g_naive in zip(torch.autograd.grad(ours.square().sum(), params),
                               torch.autograd.grad(naive.square().sum(), params), strict=True):
        assert torch.allclose(g_ours, g_naive, atol=1e-5)  # the same gradients reach every parameter
    assert torch.allclose(model(x, 4), model.mid(torch.cat([x, model.time_mlp(torch.full((9,), 4))], -1)), atol=1e-6)


def test_reverse_sampling_adds_the_posterior_variance():
    """With eps_phi = 0 the sampler is linear-Gaussian: x_{t-1} = g_t x_t + sigma_t z, g_t = c_t + c_0 / sqrt(abar_t),
    so x_0 - (prod g) x_T has variance sum_t sigma_t^2 prod_{s<t} g_s^2 with sigma_t^2 = beta~_t."""
    diff = GaussianDiffusion(4, slice(3, 4), steps=10, hidden_dim=8)
    torch.nn.init.zeros_(diff.eps_model.mid[-1].weight)
    torch.nn.init.zeros_(diff.eps_model.mid[-1].bias)
    betas = torch.linspace(1e-4, 2e-2, 10, dtype=torch.float64)
    abar = torch.cumprod(1 - betas, 0)
    abar_prev = torch.cat([torch.ones(1, dtype=torch.float64), abar[:-1]])
    gain = (1 - abar_prev) * (1 - betas).sqrt() / (1 - abar) + betas * abar_prev.sqrt() / (1 - abar) / abar.sqrt()

    def noise_variance(sigma2: torch.Tensor) -> float:
        return float(sum(sigma2[t] * gain[:t].prod() ** 2 for t in range(1, 10)))

    expected = noise_variance(betas * (1 - abar_prev) / (1 - abar))
    n = 200_000
    torch.manual_seed(0)
    x_T = torch.randn(n, 4)  # the sampler's first draw
    torch.manual_seed(0)
    with torch.no_grad():
        x_0 = diff.sample(n)
    residual = (x_0 - gain.prod().float() * x_T)[:, :3]  # the state dims (the action dim is clamped)
    assert torch.allclose(residual.var(dim=0), torch.full((3,), expected, dtype=torch.float32), rtol=0.02)
    assert noise_variance(betas) > 1.2 * expected  # sigma_t^2 = beta_t would fail the check above


def test_bf16_inference_matches_float32_within_estimator_noise():
    torch.manual_seed(0)
    diff = GaussianDiffusion(14, slice(11, 14), steps=10, hidden_dim=64)
    x0 = torch.randn(256, 14)
    with torch.no_grad():
        torch.manual_seed(1)
        d32 = diff.confidence(x0)
        diff.inference_dtype = torch.bfloat16
        torch.manual_seed(1)
        d16 = diff.confidence(x0)
        samples = diff.sample(64)
    assert d16.dtype == torch.float32 and 0 < (d16 - d32).abs().max() < 5e-3  # bf16 did run, and barely moved D
    assert samples.dtype == torch.float32 and samples[:, 11:].abs().max() <= 3.0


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
