"""Pseudo-expert synthesis: reverse-diffuse (s, a) samples and admit those the discriminator trusts more than tau."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from lerobot_sd2ail.discriminator import DiffusionDiscriminator


@dataclass
class Synthesis:
    """All generated samples, their all-T confidences, tau and the admission mask D > tau."""

    samples: Tensor
    confidence: Tensor
    tau_conf: float

    @property
    def admitted(self) -> Tensor:
        return self.confidence > self.tau_conf

    @property
    def pseudo_experts(self) -> Tensor:
        return self.samples[self.admitted]

    def admitted_info(self, step: int) -> Tensor:
        """(confidence D, generating training step) of each admitted sample: the pseudo buffer's info columns."""
        confidence = self.confidence[self.admitted].double()
        return torch.stack([confidence, torch.full_like(confidence, float(step))], dim=1)


@torch.no_grad()
def synthesize(
    disc: DiffusionDiscriminator,
    num_samples: int,
    real_experts: Tensor | None,
    tau_conf: float,
    start: str = "noise",
    start_frames: Tensor | None = None,
) -> Synthesis:
    """Generate `num_samples` candidates; tau = mean all-T D of `real_experts` when given, else `tau_conf`.

    `start`: "noise" reverse-diffuses from x_T ~ N(0, I) (the paper); "experts" from real expert frames (drawn
    uniformly from `start_frames`, default `real_experts`) noised to step T. The real batch and the candidates share
    one confidence pass.
    """
    x0_start = None
    if start_frames is not None and start != "experts":
        raise ValueError("start_frames are the x_0 of the experts start; got start='noise'")
    if start == "experts":
        pool = real_experts if start_frames is None else start_frames
        if pool is None:
            raise ValueError("synthesis from noised experts needs real expert frames")
        x0_start = pool[torch.randint(0, pool.shape[0], (num_samples,), device=pool.device)]
    samples = disc.diffusion.sample(num_samples, x0_start=x0_start)
    if real_experts is None:
        return Synthesis(samples, disc.confidence(samples), tau_conf)
    d_all = disc.confidence(torch.cat([real_experts, samples]))
    n_real = real_experts.shape[0]
    return Synthesis(samples, d_all[n_real:], float(d_all[:n_real].mean()))
