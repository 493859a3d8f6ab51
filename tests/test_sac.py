"""The SAC learner inside the sd2ail policy: its losses against hand computations, the critic's reward forms and
LayerNorm, and which losses reach which parameters."""

import pytest
import torch
from test_policy import make, train_steps


def test_sac_losses_by_hand(hopper_demos):
    policy = make(hopper_demos, reward_source="env")
    sac = policy.sac
    obs = check_critic_loss_by_hand(sac, entropy_backup=True)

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


def test_critic_target_without_the_entropy_backup(hopper_demos):
    check_critic_loss_by_hand(make(hopper_demos, reward_source="env", entropy_backup=False).sac, entropy_backup=False)


def check_critic_loss_by_hand(sac, entropy_backup: bool) -> torch.Tensor:
    """sac.critic_loss against y = r + gamma (1 - d) (min_i Q'_i(s', a') [- alpha log pi(a'|s')]); returns the obs."""
    torch.manual_seed(0)
    obs, act, nxt = torch.randn(5, 11), torch.rand(5, 3) * 2 - 1, torch.randn(5, 11)
    rew, done = torch.randn(5), torch.tensor([0.0, 1.0, 0.0, 0.0, 1.0])
    torch.manual_seed(1)
    loss_q = sac.critic_loss(obs, act, rew, nxt, done)
    torch.manual_seed(1)
    with torch.no_grad():
        a2, logp2 = sac.actor.sample(nxt)
        v_next = torch.minimum(*sac.critic_target(nxt, a2)) - (sac.alpha * logp2 if entropy_backup else 0.0)
        y = rew + 0.99 * (1 - done) * v_next
        q1, q2 = sac.critic(obs, act)
        expected = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
    assert loss_q.item() == pytest.approx(expected.item(), rel=1e-5)
    return obs


@pytest.mark.parametrize("form", ["softplus", "logit"])
def test_the_critic_learns_from_the_reward_form_of_the_agent_batch_d(hopper_demos, form):
    """The reward handed to the critic loss is reward_scale * r(D) of the D the update computed for its agent batch."""
    policy = make(hopper_demos, reward_form=form, reward_scale=1.5)
    train_steps(policy, 20)  # through the warm-up
    seen: dict[str, torch.Tensor] = {}
    confidence, critic_loss = policy.discriminator.confidence, policy.sac.critic_loss

    def spy_confidence(x, *args, **kwargs):
        seen["last_x"], seen["last_d"] = x, confidence(x, *args, **kwargs)
        return seen["last_d"]

    def spy_critic_loss(obs, action, reward, *args):
        seen["reward"], seen["d"] = reward, seen["last_d"]  # the D computed last before the critic loss
        seen["scored"], seen["agent"] = seen["last_x"], torch.cat([obs, action], -1)
        return critic_loss(obs, action, reward, *args)

    policy.discriminator.confidence, policy.sac.critic_loss = spy_confidence, spy_critic_loss
    policy.forward({})
    assert torch.equal(seen["scored"], seen["agent"])  # D of the (s, a) the critic learns on
    d = seen["d"].clamp(1e-6, 1 - 1e-6)
    by_hand = -torch.log(1 - d) if form == "softplus" else torch.log(d / (1 - d))
    assert torch.allclose(seen["reward"], 1.5 * by_hand, atol=1e-5)
    assert (seen["reward"] < 0).any() == (form == "logit" and bool((d < 0.5).any()))


def test_layer_norm_critic_by_hand():
    from lerobot_sd2ail.sac import TwinCritic

    critic = TwinCritic(4, 2, [8, 8], layer_norm=True)
    obs, act = torch.randn(5, 4), torch.rand(5, 2) * 2 - 1
    for i, q in enumerate(critic(obs, act)):
        x = torch.cat([obs, act], -1)
        for j, layer in enumerate(critic.layers):
            x = x @ layer.weight[i] + layer.bias[i]
            if j < len(critic.layers) - 1:
                mean, var = x.mean(-1, keepdim=True), x.var(-1, unbiased=False, keepdim=True)
                x = torch.relu((x - mean) / torch.sqrt(var + 1e-5))
        assert torch.allclose(q, x.squeeze(-1), atol=1e-5)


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
    loss_d = policy.learner.discriminator_loss(torch.cat([obs, act], -1), metrics)
    loss_d.backward()
    assert all(g is None for g in grads(sac))
    assert all(g is not None for g in grads(policy.discriminator))
