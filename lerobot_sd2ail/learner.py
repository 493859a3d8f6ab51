"""One SD2AIL update (Algorithm 1's inner loop): collect, the discriminator, the reward, SAC; then synthesis.

`Learner.loss` is what lerobot-train's `policy.forward()` returns (the sum of every loss of the update, one optimizer
step for all parts); `Learner.after_step` runs after that step. The model (`model.py`) holds the networks, the online
run (`online.py`) the env, buffers and counters; the learner keeps nothing of its own between updates.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from lerobot_sd2ail.discriminator import discriminator_loss, gradient_penalty, surrogate_reward
from lerobot_sd2ail.model import SD2AILModel
from lerobot_sd2ail.online import OnlineRun
from lerobot_sd2ail.pseudo_experts import synthesize


@dataclass
class Learner:
    """The losses of one update of `model` on what `run` samples; `horizon`: eta's anneal length in updates."""

    model: SD2AILModel
    run: OnlineRun
    horizon: int

    def loss(self) -> tuple[Tensor, dict]:
        """Collect, then the losses of Algorithm 1: discriminator (real + pseudo experts vs agent), reward, SAC."""
        model, run, cfg = self.model, self.run, self.model.config
        run.did_update = False
        if cfg.behavior_cloning:
            _, x_e, _ = run.experts.sample(cfg.agent_batch_size, eta=0.0)
            loss = model.sac.actor.bc_loss(x_e[:, : cfg.obs_dim], x_e[:, cfg.obs_dim :], cfg.bc_loss)  # on (s_E, a_E)
            run.updates += 1
            return loss, run.log(cfg, {"loss_bc": loss.detach()}, None, model.normalize_obs)
        run.collect(cfg.env_steps_per_update, cfg.warmup_steps, cfg.action_dim, model.explore)
        if run.collector.env_steps < cfg.warmup_steps or len(run.replay) < 2:
            zero = torch.zeros((), device=model.obs_mean.device, requires_grad=True)
            return zero, run.log(cfg, {}, None, model.normalize_obs)
        agent = run.replay.sample(cfg.agent_batch_size)
        obs, next_obs = model.normalize_obs(agent["obs"]), model.normalize_obs(agent["next_obs"])
        action = agent["action"]
        metrics: dict[str, Tensor] = {}  # host floats only on log steps (see OnlineRun.log)
        total = torch.zeros((), device=obs.device)
        x_agent = torch.cat([obs, action], dim=-1)
        if model.discriminator is not None and run.updates % cfg.disc_updates_every == 0:
            total = total + self.discriminator_loss(x_agent, metrics)
        if cfg.reward_source == "env":
            reward = agent["env_reward"]
        else:
            with torch.no_grad():
                d_agent = model.discriminator.confidence(x_agent)
                reward = cfg.reward_scale * surrogate_reward(d_agent, cfg.reward_eps, cfg.reward_form)  # R(D)
            metrics["reward_mean"] = reward.mean()
        loss_q = model.sac.critic_loss(obs, action, reward, next_obs, agent["terminated"])
        loss_pi, loss_alpha, log_pi = model.sac.actor_and_temperature_loss(obs)
        total = total + loss_q + loss_pi + loss_alpha
        lam_bc = self.bc_coefficient()
        if lam_bc > 0:  # annealed BC term (a deviation): + lambda * L_BC(s_E, a_E)
            _, x_bc, _ = run.experts.sample(cfg.agent_batch_size, eta=0.0)
            loss_bc = model.sac.actor.bc_loss(x_bc[:, : cfg.obs_dim], x_bc[:, cfg.obs_dim :], cfg.bc_loss)
            total = total + lam_bc * loss_bc
            metrics.update(loss_bc=loss_bc.detach(), bc_weight=lam_bc)
        run.updates += 1
        run.did_update = True
        metrics.update(
            loss_critic=loss_q.detach(),
            loss_actor=loss_pi.detach(),
            loss_temperature=loss_alpha.detach(),
            alpha=model.sac.alpha,
            entropy=-log_pi.mean(),
        )
        rewards = None if cfg.reward_source == "env" else (reward, agent["env_reward"])
        return total, run.log(cfg, metrics, rewards, model.normalize_obs)

    def discriminator_loss(self, x_agent: Tensor, metrics: dict[str, Tensor]) -> Tensor:
        """Weighted BCE on real and pseudo experts (PEDR weights), BCE on agent samples; refresh priorities."""
        model, run, cfg = self.model, self.run, self.model.config
        eta = self.eta()
        idx_e, x_e, w_e = run.experts.sample(cfg.expert_batch_size, eta)
        parts, use_pseudo = [x_e, x_agent], run.pseudo is not None and len(run.pseudo) > 0
        if use_pseudo:
            idx_p, x_p, w_p = run.pseudo.sample(cfg.pseudo_batch_size, eta)
            parts.append(x_p)
        d = model.discriminator.train_confidence(torch.cat(parts))
        n_e, n_a = x_e.shape[0], x_agent.shape[0]
        d_e, d_a = d[:n_e], d[n_e : n_e + n_a]
        d_p = d[n_e + n_a :] if use_pseudo else None
        loss, terms = discriminator_loss(d_e, w_e, d_a, d_p, w_p if use_pseudo else None, cfg.reward_eps)
        if cfg.gradient_penalty_weight > 0:
            gp = gradient_penalty(model.discriminator, x_e, x_agent)
            loss = loss + cfg.gradient_penalty_weight * gp
            metrics["loss_gp"] = gp.detach()
        run.experts.update_priorities(idx_e, d_e)
        if use_pseudo:
            run.pseudo.update_priorities(idx_p, d_p)
            metrics["d_pseudo"] = d_p.detach().mean()
        run.last_expert_batch = x_e.detach()
        metrics.update({k: v.detach() for k, v in terms.items()}, d_real=d_e.detach().mean())
        metrics["d_agent"] = d_a.detach().mean()
        metrics.update(loss_discriminator=loss.detach(), eta=eta)
        return loss

    def after_step(self) -> None:
        """After the optimizer step: Polyak targets, then pseudo-experts from the updated model (on the run's RNG)."""
        model, run, cfg = self.model, self.run, self.model.config
        if not run.did_update:
            return
        model.sac.update_target()
        if cfg.uses_pseudo_experts and run.last_expert_batch is not None:
            with run.own_rng():
                syn = synthesize(model.discriminator, cfg.num_generated_per_update, run.last_expert_batch,
                                 run.tau_conf, cfg.synthesis_start)
            run.admit(syn, run.collector.env_steps // cfg.env_steps_per_update)
            run.last_expert_batch = None

    def eta(self) -> float:
        """PEDR importance exponent, linear in the updates from eta_start to eta_end at `horizon` updates."""
        cfg = self.model.config
        frac = min(1.0, self.run.updates / max(self.horizon, 1))
        return cfg.eta_start + (cfg.eta_end - cfg.eta_start) * frac

    def bc_coefficient(self) -> float:
        """lambda of the BC term: bc_weight at the first update, linearly down to 0 after bc_anneal_steps updates."""
        cfg = self.model.config
        return cfg.bc_weight * max(0.0, 1.0 - self.run.updates / cfg.bc_anneal_steps)
