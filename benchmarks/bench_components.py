"""Component benchmark: ms per discriminator update, all-T reward batch, 256-sample generation and SAC update, with
achieved GFLOP/s next to this machine's measured sgemm GFLOP/s (one torch thread). Prints a table, writes a JSON.

usage: python benchmarks/bench_components.py [--obs-dim 11 --action-dim 3] [--repeats 200] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_STATE
from torch.utils.flop_counter import FlopCounterMode

from lerobot_sd2ail.bench import machine
from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig
from lerobot_sd2ail.discriminator import discriminator_loss
from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy
from lerobot_sd2ail.process import tune_allocator
from lerobot_sd2ail.pseudo_experts import synthesize


def timed(fn: Callable[[], object], repeats: int, warmup: int = 20) -> float:
    """Median wall-clock ms of `fn` over `repeats` calls after `warmup` calls."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1e3)
    return statistics.median(samples)


def flops(fn: Callable[[], object]) -> int:
    """Matmul FLOPs of one call (forward and backward), counted by torch's FlopCounterMode."""
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops()


def sgemm_gflops(n: int, repeats: int) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    ms = timed(lambda: torch.mm(a, b), repeats, warmup=5)
    return 2 * n**3 / (ms * 1e6)


def build_policy(obs_dim: int, action_dim: int) -> SD2AILPolicy:
    """The Hopper paper settings (T=10, width 256, 2x256 SAC, batches 64 real + 448 pseudo + 256 agent)."""
    config = SD2AILConfig(
        device="cpu",
        input_features={OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(obs_dim,))},
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
    )
    return SD2AILPolicy(config)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--obs-dim", type=int, default=11)
    parser.add_argument("--action-dim", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/components.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    tune_allocator()
    torch.manual_seed(0)
    policy = build_policy(args.obs_dim, args.action_dim)
    cfg, sac, disc = policy.config, policy.sac, policy.discriminator
    x_dim = args.obs_dim + args.action_dim
    x_real, x_pseudo = torch.randn(cfg.expert_batch_size, x_dim), torch.randn(cfg.pseudo_batch_size, x_dim)
    x_agent = torch.randn(cfg.agent_batch_size, x_dim)
    w_real, w_pseudo = torch.rand(cfg.expert_batch_size), torch.rand(cfg.pseudo_batch_size)
    obs, next_obs = torch.randn(cfg.agent_batch_size, args.obs_dim), torch.randn(cfg.agent_batch_size, args.obs_dim)
    action = torch.rand(cfg.agent_batch_size, args.action_dim) * 2 - 1
    reward, done = torch.randn(cfg.agent_batch_size), torch.zeros(cfg.agent_batch_size)
    disc_opt = cfg.get_optimizer_preset().build([{"params": list(disc.parameters()), "lr": cfg.disc_lr}])
    sac_opt = cfg.get_optimizer_preset().build([p for p in sac.parameters() if p.requires_grad])

    def disc_update() -> None:
        d = disc.train_confidence(torch.cat([x_real, x_agent, x_pseudo]))
        n_e, n_a = x_real.shape[0], x_agent.shape[0]
        loss, _ = discriminator_loss(d[:n_e], w_real, d[n_e : n_e + n_a], d[n_e + n_a :], w_pseudo, cfg.reward_eps)
        disc_opt.zero_grad()
        loss.backward()
        disc_opt.step()

    def reward_batch() -> None:
        with torch.no_grad():
            disc.confidence(x_agent)

    def generation() -> None:
        synthesize(disc, cfg.num_generated_per_update, x_real, 0.5)

    def sac_update() -> None:
        loss_q = sac.critic_loss(obs, action, reward, next_obs, done)
        loss_pi, loss_alpha, _ = sac.actor_and_temperature_loss(obs)
        sac_opt.zero_grad()
        (loss_q + loss_pi + loss_alpha).backward()
        sac_opt.step()
        sac.update_target()

    components = {
        "discriminator_update": (disc_update, f"fwd+bwd+Adam, {len(x_real)}+{len(x_agent)}+{len(x_pseudo)} rows"),
        "reward_batch_all_T": (reward_batch, f"all-T D of {x_agent.shape[0]} agent samples, T={cfg.diffusion_steps}"),
        "generation_256": (generation, f"{cfg.num_generated_per_update} reverse-diffused samples + tau filter"),
        "sac_update": (sac_update, "critic + actor + temperature fwd/bwd, Adam, Polyak"),
    }
    sgemm = {n: sgemm_gflops(n, 30 if n >= 1024 else 200) for n in (256, 1024)}
    results = {}
    for name, (fn, what) in components.items():
        ms = timed(fn, args.repeats)
        gflop = flops(fn) / 1e9
        results[name] = {"ms": ms, "gflop": gflop, "gflops": gflop / (ms / 1e3), "what": what}
    print(f"sgemm (1 thread): {sgemm[256]:.1f} GFLOP/s at 256^3, {sgemm[1024]:.1f} GFLOP/s at 1024^3")
    print(f"{'component':<22} {'ms':>8} {'GFLOP':>8} {'GFLOP/s':>9}  what")
    for name, r in results.items():
        print(f"{name:<22} {r['ms']:8.3f} {r['gflop']:8.4f} {r['gflops']:9.1f}  {r['what']}")
    step = results["discriminator_update"]["ms"] + results["reward_batch_all_T"]["ms"] + results["generation_256"]["ms"]
    print(f"discriminator side per update: {step:.2f} ms; SAC update: {results['sac_update']['ms']:.2f} ms")
    print(f"no-grad diffusion passes in {disc.diffusion.inference_dtype or torch.float32} (disc_inference_precision="
          f"{cfg.disc_inference_precision})")
    report = {
        "machine": {**machine(), "threads": 1},
        "inference_dtype": str(disc.diffusion.inference_dtype or torch.float32),
        "dims": {"obs": args.obs_dim, "action": args.action_dim},
        "sgemm_gflops": {str(k): v for k, v in sgemm.items()},
        "components": results,
        "command": f"python benchmarks/bench_components.py --obs-dim {args.obs_dim} --action-dim {args.action_dim}",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
