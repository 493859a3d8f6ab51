"""The parts under the policy, each against its formula: Mish, diffusion confidences and sampling, the surrogate reward,
the sum tree and PEDR buffer, pseudo-expert synthesis and the discriminator loss."""

import math

import numpy as np
import pytest
import torch

from lerobot_sd2ail.diffusion import GaussianDiffusion, Mish
from lerobot_sd2ail.discriminator import bce, discriminator_loss, surrogate_reward
from lerobot_sd2ail.pedr import ExpertReplay, PrioritizedBuffer, SumTree
from lerobot_sd2ail.pseudo_experts import synthesize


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


def test_logit_reward_is_log_d_over_one_minus_d():
    d = torch.tensor([1e-12, 0.1, 0.5, 0.9, 1.0])
    r = surrogate_reward(d, eps=1e-6, form="logit")
    assert r[2] == pytest.approx(0.0, abs=1e-7) and r[3] == pytest.approx(math.log(9.0), rel=1e-6)
    assert r[1] == pytest.approx(-math.log(9.0), rel=1e-6) and torch.isfinite(r).all() and (r.diff() > 0).all()
    softplus = surrogate_reward(d, eps=1e-6)
    assert torch.allclose(r - softplus, torch.log(d.clamp(1e-6, 1 - 1e-6)), atol=1e-6)  # logit = softplus + log D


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


@pytest.mark.parametrize(("n", "batch"), [(8, 3), (3, 7), (4, 8)])
def test_expert_batches_split_over_trajectories_reach_every_trajectory_equally(n: int, batch: int):
    """A batch of k takes k // n from each of n trajectories and one more from k mod n of them, drawn per batch:
    over many batches each trajectory gives k / n rows a batch (also when k < n), in the batch's trajectory order."""
    torch.manual_seed(0)
    experts = ExpertReplay([torch.full((5, 1), float(i)) for i in range(n)], zeta=0.7, priority_eps=0.01,
                           prioritized=True)
    counts, draws = torch.zeros(n), 3000
    for _ in range(draws):
        idx, x, w = experts.sample(batch, eta=0.4)
        sizes = torch.tensor([len(i) for i in idx])
        assert sizes.sum() == batch and sizes.max() - sizes.min() <= 1 and len(w) == batch
        assert torch.equal(x[:, 0], torch.repeat_interleave(torch.arange(n).float(), sizes))
        counts += sizes
    expected = draws * batch / n
    if batch % n == 0:
        assert torch.equal(counts, torch.full((n,), expected))
    else:  # chi-square, n - 1 dof, p = 0.001
        assert float(((counts - expected) ** 2 / expected).sum()) < {2: 13.8, 7: 24.3}[n - 1]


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
    rng = torch.get_rng_state()
    syn = synthesize(disc, 300, real, tau_conf=1.0)
    assert syn.samples.shape == (300, 6) and syn.confidence.shape == (300,)
    assert syn.samples[:, 4:].abs().max() <= 1.0  # action dims of x_0 clamped to [-1, 1]
    assert syn.samples[:, :4].abs().max() > 1.0  # state dims are not
    # by hand, on the same random stream: D = (1/T) sum_t mean_j exp(-(eps_hat_j - eps_j)^2) of the real batch and
    # the candidates in one pass, tau = mean D(real), and the pseudo-experts are the candidates with D > tau
    torch.set_rng_state(rng)
    samples = disc.diffusion.sample(300)
    alpha_bar = torch.cumprod(1 - torch.linspace(1e-4, 2e-2, 5, dtype=torch.float64), 0)  # the default betas
    x0 = torch.cat([real, samples]).repeat(5, 1)
    t = torch.arange(5).repeat_interleave(310)
    eps = torch.randn_like(x0)
    x_t = alpha_bar.sqrt().float()[t, None] * x0 + (1 - alpha_bar).sqrt().float()[t, None] * eps
    with torch.no_grad():
        d = torch.exp(-(disc.diffusion.eps_model(x_t, t) - eps) ** 2).view(5, 310, 6).mean(dim=(0, 2))
    tau = d[:10].mean().item()
    assert syn.tau_conf == pytest.approx(tau, rel=1e-5) and torch.allclose(syn.confidence, d[10:], atol=1e-6)
    clear = (d[10:] - tau).abs() > 1e-5  # leave out candidates within round-off of tau
    assert torch.equal(syn.admitted[clear], (d[10:] > tau)[clear])
    assert torch.equal(syn.pseudo_experts, samples[syn.admitted]) and 0 < syn.admitted.sum() < 300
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


def test_sampler_start_from_noised_experts_matches_the_forward_process_end():
    """x_T from expert rows noised to step T has the moments of q(x_T | x_0) = N(sqrt(abar_T) x_0, (1 - abar_T) I)
    over those rows; the paper's N(0, I) start does not (abar_T = 0.904 at T = 10, beta 1e-4 .. 2e-2)."""
    diff = GaussianDiffusion(3, slice(2, 3), steps=10, hidden_dim=8)
    abar_T = float(torch.prod(1 - torch.linspace(1e-4, 2e-2, 10, dtype=torch.float64)))
    torch.manual_seed(0)
    x0 = torch.randn(200_000, 3) * torch.tensor([0.5, 2.0, 1.0]) + torch.tensor([3.0, -1.0, 0.0])
    x_T = diff.start(x0.shape[0], x0)
    mean = abar_T**0.5 * x0.mean(0)
    var = abar_T * x0.var(0) + (1 - abar_T)
    assert torch.allclose(x_T.mean(0), mean, atol=0.01) and torch.allclose(x_T.var(0), var, rtol=0.01)
    paper = diff.start(x0.shape[0])
    assert (paper.mean(0) - mean).abs().max() > 2.0  # N(0, I) is far from where the forward process ends


def test_synthesis_from_noised_experts_starts_near_them():
    from lerobot_sd2ail.discriminator import DiffusionDiscriminator

    torch.manual_seed(0)
    disc = DiffusionDiscriminator(4, 2, steps=10, hidden_dim=16)
    real = torch.randn(64, 6) + 5.0
    near = synthesize(disc, 500, real, tau_conf=1.0, start="experts").samples
    far = synthesize(disc, 500, real, tau_conf=1.0).samples
    assert (near[:, :4].mean(0) - 5.0).abs().max() < 1.5 < (far[:, :4].mean(0) - 5.0).abs().min()
    with pytest.raises(ValueError, match="needs real expert frames"):
        synthesize(disc, 10, None, tau_conf=1.0, start="experts")


def test_a_trained_diffusion_discriminator_scores_experts_above_uniform_noise():
    """D trained on real Hopper expert frames (label 1) against uniformly random (s, a) (label 0) ranks them apart."""
    from pathlib import Path

    from lerobot_sd2ail.datasets import load_expert_arrays
    from lerobot_sd2ail.discriminator import DiffusionDiscriminator

    root = Path(__file__).parent.parent / "data" / "hopper_expert"
    arrays = load_expert_arrays("local/hopper_expert", root, [0], "Hopper-v5")
    obs = torch.from_numpy(arrays.observations)
    x_e = torch.cat([(obs - obs.mean(0)) / obs.std(0).clamp(min=1e-2), torch.from_numpy(arrays.actions)], 1)
    torch.manual_seed(0)
    disc = DiffusionDiscriminator(11, 3, steps=10, hidden_dim=64)
    optimizer = torch.optim.Adam(disc.parameters(), lr=1e-3)
    for _ in range(300):
        expert = x_e[torch.randint(0, len(x_e), (128,))]
        random = torch.rand(128, 14) * 6.0 - 3.0
        d_e, d_r = disc.train_confidence(expert), disc.train_confidence(random)
        loss, _ = discriminator_loss(d_e, torch.ones(128), d_r, None, None, 1e-6)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        d_expert, d_random = disc.confidence(x_e).mean(), disc.confidence(torch.rand(1000, 14) * 6.0 - 3.0).mean()
    assert d_expert > d_random + 0.3, (d_expert, d_random)


def test_polyak_target_update_is_the_lerp_of_the_critic_into_its_target():
    from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig
    from lerobot_sd2ail.sac import SAC

    torch.manual_seed(0)
    sac = SAC(3, 2, SD2AILConfig(polyak_tau=0.1, actor_hidden_dims=[8], critic_hidden_dims=[8]))
    with torch.no_grad():
        for p in sac.critic.parameters():
            p.normal_()
    theta = [p.detach().clone() for p in sac.critic.parameters()]
    before = [p.detach().clone() for p in sac.critic_target.parameters()]
    sac.update_target()
    for new, old, online in zip(sac.critic_target.parameters(), before, theta, strict=True):
        assert torch.allclose(new, 0.1 * online + 0.9 * old, atol=1e-6)  # theta' <- tau theta + (1 - tau) theta'
    assert all(torch.equal(p, q) for p, q in zip(sac.critic.parameters(), theta, strict=True))


def test_gradient_penalty_of_a_logistic_discriminator_by_hand():
    from lerobot_sd2ail.discriminator import MLPDiscriminator, gradient_penalty

    torch.manual_seed(0)
    disc = MLPDiscriminator(3, 2, num_layers=0)  # D(x) = sigmoid(w.x + b)
    x_e, x_a = torch.randn(6, 5), torch.randn(8, 5)
    rng = torch.get_rng_state()
    gp = gradient_penalty(disc, x_e, x_a)
    torch.set_rng_state(rng)
    mix = torch.rand(6, 1)
    x_hat = mix * x_e + (1 - mix) * x_a[:6]
    w, b = disc.net[0].weight[0].detach(), disc.net[0].bias.detach()
    d = torch.sigmoid(x_hat @ w + b)
    by_hand = (d * (1 - d) * w.norm() - 1).pow(2).mean()  # grad_x D = D (1 - D) w
    assert gp.item() == pytest.approx(by_hand.item(), rel=1e-5)
    assert gp.requires_grad  # the penalty trains D
    x_e = torch.cat([torch.zeros(4, 5), torch.ones(4, 5)])  # two trajectories of 4 rows; 4 agent rows of zeros
    seen = []
    disc.train_confidence = lambda x: seen.append(x.detach()) or torch.sigmoid(x @ w + b)
    torch.set_rng_state(rng)
    gradient_penalty(disc, x_e, torch.zeros(4, 5))
    torch.set_rng_state(rng)
    mix = torch.rand(4, 1)
    assert torch.allclose(seen[0], mix * torch.tensor([[0.0], [0.0], [1.0], [1.0]]))  # rows 0, 2, 4, 6: both


def test_buffers_resume_exactly_after_their_ring_wraps():
    from lerobot_sd2ail.replay import AgentReplay

    torch.manual_seed(0)
    buf = PrioritizedBuffer(5, 3, zeta=0.7, priority_eps=0.01, info_dim=1)
    buf.add(torch.randn(4, 3), torch.arange(4.0)[:, None])
    buf.update_priorities(torch.tensor([1, 2]), torch.tensor([0.2, 0.9]))
    buf.add(torch.randn(3, 3), torch.arange(4.0, 7.0)[:, None])  # 7 rows into 5 slots: slots 0, 1 overwritten
    assert (buf.count, buf.pos) == (5, 2) and buf.info[:, 0].tolist() == [5.0, 6.0, 2.0, 3.0, 4.0]
    replay = AgentReplay(4, 2, 1)
    for i in range(6):
        replay.add(np.full(2, i, np.float32), np.zeros(1, np.float32), float(i), np.full(2, i + 1, np.float32), False)
    assert (replay.count, replay.pos) == (4, 2) and replay.storage["env_reward"].tolist() == [4.0, 5.0, 2.0, 3.0]

    copy, replay_copy = PrioritizedBuffer(5, 3, zeta=0.7, priority_eps=0.01, info_dim=1), AgentReplay(4, 2, 1)
    copy.load_state_dict("p", *buf.state_dict("p"))
    replay_copy.load_state_dict(*replay.state_dict())
    assert torch.equal(copy.data, buf.data) and torch.equal(copy.info, buf.info)
    assert torch.allclose(copy.tree.sums, buf.tree.sums) and (copy.pos, copy.count) == (buf.pos, buf.count)
    assert (replay_copy.pos, replay_copy.count) == (2, 4) and torch.equal(replay_copy.rows, replay.rows)
    for b in (buf, copy):  # the next writes land in the same slots and sampling continues identically
        b.add(torch.ones(1, 3), torch.ones(1, 1))
    torch.manual_seed(1)
    first = buf.sample(16, eta=0.4)
    torch.manual_seed(1)
    second = copy.sample(16, eta=0.4)
    assert all(torch.equal(x, y) for x, y in zip(first, second, strict=True))
    assert torch.equal(buf.data[2], torch.ones(3))


def test_a_full_ring_is_refused_by_a_larger_buffer_and_a_filling_one_grows():
    """A wrapped ring loaded into more slots would write past rows it never filled; one still filling can grow."""
    from lerobot_sd2ail.replay import AgentReplay

    def filled(capacity: int, rows: int) -> AgentReplay:
        replay = AgentReplay(capacity, 2, 1)
        for i in range(rows):
            replay.add(np.full(2, i, np.float32), np.zeros(1, np.float32), float(i), np.full(2, i, np.float32), False)
        return replay

    with pytest.raises(ValueError, match="saved replay is a full ring of 4 transitions; resume with "
                                         "--policy.replay_capacity=4, not 6"):
        AgentReplay(6, 2, 1).load_state_dict(*filled(4, 6).state_dict())
    grown = AgentReplay(6, 2, 1)
    grown.load_state_dict(*filled(4, 3).state_dict())
    for i in range(3, 6):
        grown.add(np.full(2, i, np.float32), np.zeros(1, np.float32), float(i), np.full(2, i, np.float32), False)
    assert (grown.count, grown.pos) == (6, 0) and grown.storage["env_reward"].tolist() == [0, 1, 2, 3, 4, 5]
    ring = PrioritizedBuffer(3, 2, zeta=0.7, priority_eps=0.01)
    ring.add(torch.randn(4, 2))
    with pytest.raises(ValueError, match="saved buffer 'p' is a full ring of 3 rows; resume with the capacity it "
                                         "was written with \\(3\\), not 5"):
        PrioritizedBuffer(5, 2, zeta=0.7, priority_eps=0.01).load_state_dict("p", *ring.state_dict("p"))
