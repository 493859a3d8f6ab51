"""The analysis metrics an online run logs on log steps, from its buffers."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from lerobot_sd2ail.analysis import (
    frechet_distance_gaussians,
    gaussian_stats,
    measured,
    nearest_neighbour_ratio,
    pearson,
)

if TYPE_CHECKING:
    from lerobot_sd2ail.pedr import ExpertReplay, PrioritizedBuffer
    from lerobot_sd2ail.replay import AgentReplay

logger = logging.getLogger(__name__)

PSEUDO_SAMPLE = 10_000  # fd_pseudo_real uses the most recently admitted pseudo-experts (the current generator)
NN_SAMPLE = 2_000  # nn_pseudo_real: that many recent pseudo-experts against at most that many real frames


def spread_rows(x: Tensor, k: int) -> Tensor:
    """At most `k` rows of `x`, evenly spaced from its first to its last (all of them if it has no more than k): a
    sample of every trajectory of a batch laid out trajectory by trajectory."""
    if x.shape[0] <= k:
        return x
    return x[torch.linspace(0, x.shape[0] - 1, k, device=x.device).round().long()]


class TrainingAnalysis:
    """Analysis metrics of a training run, computed on log steps only; the real-expert statistics are cached.

    A metric the run's samples cannot give (too few frames, a degenerate covariance) is missing from the metrics,
    never an error that stops training."""

    def __init__(self) -> None:
        self._real: tuple[np.ndarray, np.ndarray] | None = None
        self._fd_random: float | None = None

    def metrics(
        self,
        experts: ExpertReplay,
        pseudo: PrioritizedBuffer | None,
        replay: AgentReplay | None,
        env_steps: int,
        rewards: tuple[Tensor, Tensor] | None,
        warmup_steps: int,
        normalize_obs: Callable[[Tensor], Tensor],
    ) -> dict[str, float]:
        """fd_pseudo_real, fd_random_real (once, cached) and reward_env_corr, where the run has what they need.

        fd_pseudo_real: the last PSEUDO_SAMPLE admitted pseudo-experts vs all real expert frames; nn_pseudo_real: their
        nearest_neighbour_ratio to the real frames (near-copies score ~0); fd_random_real: the uniformly random first
        `warmup_steps` transitions of the agent replay vs the same. Samples are in the model's space (observations
        through `normalize_obs`, the expert statistics; actions in [-1, 1]). `rewards`: (surrogate reward, true env
        reward) of the update's agent batch.
        """
        out: dict[str, float | None] = {}
        if self._real is None:
            try:
                self._real = gaussian_stats(torch.cat([b.data[: b.count] for b in experts.buffers]))
            except ValueError as e:
                logger.debug("sd2ail: no expert statistics for the Frechet distances: %s", e)
        real = self._real
        if real is not None and pseudo is not None and len(pseudo) >= 2:
            recent = (pseudo.pos - 1 - torch.arange(min(len(pseudo), PSEUDO_SAMPLE))) % pseudo.capacity
            rows = pseudo.data[recent]
            out["fd_pseudo_real"] = measured(lambda: frechet_distance_gaussians(*gaussian_stats(rows), *real))
            frames = spread_rows(torch.cat([b.data[: b.count] for b in experts.buffers]), NN_SAMPLE)
            out["nn_pseudo_real"] = measured(lambda: nearest_neighbour_ratio(rows[:NN_SAMPLE], frames))
        if real is not None and self._fd_random is None and replay is not None:
            warmup = warmup_steps
            if 2 <= warmup <= env_steps <= replay.capacity:  # rows [0, warmup) still hold the random transitions
                obs = normalize_obs(replay.storage["obs"][:warmup])
                random = torch.cat([obs, replay.storage["action"][:warmup].to(obs)], dim=-1)
                self._fd_random = measured(lambda: frechet_distance_gaussians(*gaussian_stats(random), *real))
        out["fd_random_real"] = self._fd_random
        if rewards is not None:
            out["reward_env_corr"] = measured(lambda: pearson(*rewards))
        return {name: value for name, value in out.items() if value is not None}
