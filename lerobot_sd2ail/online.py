"""The online run inside lerobot-train: buffers, the env, admission of pseudo-experts, logging and resume state.

The learner (`learner.py`) computes the losses of one update from what the run samples; the run owns everything
else a training process keeps between updates. `checkpoint_extras.py` and `synthetic.py` read a run through its
public methods (`expert_frames`, `pseudo_contents`, `summary`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from lerobot_sd2ail.collector import Collector
from lerobot_sd2ail.context import TrainContext
from lerobot_sd2ail.errors import CheckpointError
from lerobot_sd2ail.pedr import ExpertReplay, PrioritizedBuffer
from lerobot_sd2ail.pseudo_experts import Synthesis
from lerobot_sd2ail.replay import AgentReplay
from lerobot_sd2ail.run_metrics import TrainingAnalysis
from lerobot_sd2ail.run_state import STATE_DIR, RunRNG, load_state, save_state
from lerobot_sd2ail.signals import SignalCheckpointer

if TYPE_CHECKING:
    from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig

logger = logging.getLogger(__name__)


@dataclass
class OnlineRun:
    """Everything an online run owns besides the weights: buffers, the env and counters (all resumable)."""

    experts: ExpertReplay
    replay: AgentReplay | None
    pseudo: PrioritizedBuffer | None
    collector: Collector | None
    signals: SignalCheckpointer | None
    rng: RunRNG
    updates: int = 0
    tau_conf: float = 1.0
    admitted: int = 0
    last_expert_batch: Tensor | None = None  # this update's real batch, for synthesis after lerobot's optimizer step
    did_update: bool = False
    log_clock: tuple[float, int] = (0.0, 0)
    analysis: TrainingAnalysis = field(default_factory=TrainingAnalysis)

    @classmethod
    def start(
        cls, config: SD2AILConfig, context: TrainContext | None, trajectories: list[Tensor],
        pseudo_seed: tuple[Tensor, Tensor] | None = None,
    ) -> OnlineRun:
        """Buffers of the expert `trajectories` (model-space rows) on their device, the env, and, when lerobot-train
        resumes, everything as the checkpoint left it. `pseudo_seed`: (rows, info) for the pseudo-expert buffer."""
        cfg, device = config, trajectories[0].device
        online = not cfg.behavior_cloning
        experts = ExpertReplay(trajectories, cfg.zeta, cfg.priority_eps, cfg.use_pedr and online)
        replay = AgentReplay(cfg.replay_capacity, cfg.obs_dim, cfg.action_dim, device) if online else None
        pseudo = None
        if cfg.uses_pseudo_experts:
            width = trajectories[0].shape[1]
            pseudo = PrioritizedBuffer(cfg.pseudo_buffer_capacity, width, cfg.zeta, cfg.priority_eps, cfg.use_pedr,
                                       info_dim=2, device=device)
            if pseudo_seed is not None:
                pseudo.add(*pseudo_seed)
                logger.info("sd2ail: seeded %d pseudo-experts from %s", len(pseudo), cfg.pseudo_seed_dataset)
        seed = context.seed if context is not None else None
        collector = None
        if online:
            time_limit = context.time_limit(cfg.env_task) if context is not None else None
            collector = Collector(cfg.env_task, cfg.env_task_kwargs, seed, cfg.ignore_terminations,
                                  cfg.fallen_tail_steps, time_limit)
        rng = RunRNG.seeded(seed if seed is not None else 0, device)
        run = cls(experts, replay, pseudo, collector, None, rng, tau_conf=cfg.tau_init)
        logger.info("sd2ail: %d expert trajectories (%d frames) of %s; variant: %s", len(trajectories),
                    sum(t.shape[0] for t in trajectories), cfg.env_task, cfg.variant)
        if context is not None and context.resuming:
            run.resume(context.resume_dir / STATE_DIR)
            logger.info("sd2ail: resumed buffers and env state from %s", context.resume_dir / STATE_DIR)
        if context is not None and cfg.checkpoint_on_signal:  # after a resume that may fail: no handlers left behind
            run.signals = SignalCheckpointer(context)
        run.log_clock = (time.perf_counter(), run.collector.env_steps if online else run.updates)  # the rate's origin
        return run

    # ---------------------------------------------------------------- one update's run side
    def collect(self, steps: int, warmup_steps: int, action_dim: int, explore: Callable[[np.ndarray], Tensor]) -> None:
        """`steps` env steps into the agent replay: uniform actions in [-1, 1] during warm-up, else `explore(obs)`."""
        for _ in range(steps):
            if self.collector.env_steps < warmup_steps:
                action = torch.rand(action_dim) * 2.0 - 1.0
            else:
                action = explore(self.collector.obs)
            self.collector.step(action.cpu().numpy(), self.replay)

    def admit(self, synthesis: Synthesis, step: int) -> None:
        """Pool the candidates with D > tau into the pseudo-expert buffer; tau becomes the synthesis's."""
        self.tau_conf = synthesis.tau_conf
        admitted = synthesis.pseudo_experts
        self.pseudo.add(admitted, synthesis.admitted_info(step))
        self.admitted = int(admitted.shape[0])

    def lerobot_steps(self, env_steps_per_update: int) -> int:
        """lerobot-train steps done (one step = env_steps_per_update env steps, warm-up included; BC: updates)."""
        return self.collector.env_steps // env_steps_per_update if self.collector else self.updates

    def own_rng(self) -> AbstractContextManager[None]:
        """Run a block on this run's RNG streams, leaving the global torch RNGs untouched."""
        return self.rng.active()

    def log(
        self, config: SD2AILConfig, metrics: dict[str, Tensor | float], rewards: tuple[Tensor, Tensor] | None,
        normalize_obs: Callable[[Tensor], Tensor],
    ) -> dict[str, float]:
        """Add run counters to the update's metrics; on log steps (an update at a lerobot-train step that is a multiple
        of `log_freq`, so lerobot's own log steps with the same --log_freq) add the analysis metrics, print a line.

        The tensor metrics become host floats on the CPU and, elsewhere, on log steps only: between them a GPU run
        returns just the counters, so these metrics add no host sync (lerobot's update_policy still reads the loss
        and grad norm every step). `rewards`: (surrogate, env) reward of the update's agent batch, for
        reward_env_corr.
        """
        freq, device = config.log_freq, self.experts.buffers[0].data.device
        log_step = bool(freq and self.lerobot_steps(config.env_steps_per_update) % freq == 0 and
                        (self.did_update or config.behavior_cloning))
        if log_step or device.type == "cpu":
            metrics = {k: float(v) for k, v in metrics.items()}
        else:
            metrics = {k: v for k, v in metrics.items() if not isinstance(v, Tensor)}
        if (c := self.collector) is not None:
            metrics.update(env_steps=c.env_steps, episodes=c.episodes, train_episode_return=c.last_return,
                           train_episode_length=c.last_length if c.episodes else float("nan"))  # nan: none ended
        else:  # the BC row steps no env: its clock is its updates
            metrics["updates"] = self.updates
        if self.pseudo is not None and self.updates > 1:  # the last synthesis's tau and admission (the first follows
            # the first update's optimizer step; then one every disc_updates_every updates)
            metrics.update(tau=self.tau_conf, pseudo_buffer=len(self.pseudo), pseudo_admitted=self.admitted)
            metrics["pseudo_admission_rate"] = self.admitted / config.num_generated_per_update
        if log_step:
            now, steps = time.perf_counter(), metrics.get("env_steps", self.updates)
            rate = (steps - self.log_clock[1]) / max(now - self.log_clock[0], 1e-9)
            self.log_clock = (now, steps)
            metrics["env_steps_per_s"] = rate
            if device.type == "cuda":
                metrics["cuda_peak_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
            env_steps = self.collector.env_steps if self.collector else 0
            metrics.update(self.analysis.metrics(self.experts, self.pseudo, self.replay, env_steps, rewards,
                                                 config.warmup_steps, normalize_obs))
            line = " ".join(f"{k}={v if isinstance(v, int) else f'{v:.4g}'}" for k, v in sorted(metrics.items()))
            logger.info("sd2ail %s", line)  # counters exactly, everything else to 4 significant digits
        return metrics

    # ---------------------------------------------------------------- read by IO and tools
    def expert_frames(self) -> Tensor:
        """Every real expert frame of the run (model space), trajectory after trajectory."""
        return torch.cat([buffer.data[: buffer.count] for buffer in self.experts.buffers])

    def pseudo_contents(self) -> tuple[Tensor, Tensor] | None:
        """(rows, (confidence, step) info) of the pseudo-expert buffer, oldest first; None when there is none."""
        buffer = self.pseudo
        if buffer is None or len(buffer) == 0:
            return None
        start = buffer.pos if buffer.count == buffer.capacity else 0
        order = (torch.arange(buffer.count) + start) % buffer.capacity
        return buffer.data[order], buffer.info[order]

    def summary(self, env_steps_per_update: int) -> dict[str, Any]:
        """Counters of the run for the checkpoint summary."""
        return {
            "step": self.lerobot_steps(env_steps_per_update),
            "updates": self.updates,
            "env_steps": self.collector.env_steps if self.collector else 0,
            "pseudo_buffer": len(self.pseudo) if self.pseudo is not None else 0,
            "trajectories": len(self.experts.buffers),
            "frames": sum(buffer.count for buffer in self.experts.buffers),
        }

    # ---------------------------------------------------------------- resume state
    def state_dict(self) -> tuple[dict[str, Tensor], dict]:
        tensors, scalars = self.experts.state_dict()
        for part in (self.replay, self.collector):
            if part is not None:
                t, s = part.state_dict()
                tensors.update(t)
                scalars.update(s)
        if self.pseudo is not None:
            t, s = self.pseudo.state_dict("pseudo")
            tensors.update(t)
            scalars.update(s)
        scalars.update({"updates": self.updates, "tau_conf": self.tau_conf, "admitted": self.admitted})
        tensors.update(self.rng.state_dict())
        return tensors, scalars

    def load_state_dict(self, tensors: dict[str, Tensor], scalars: dict) -> None:
        self.experts.load_state_dict(tensors, scalars)
        for part in (self.replay, self.collector):
            if part is not None:
                part.load_state_dict(tensors, scalars)
        if self.pseudo is not None:
            self.pseudo.load_state_dict("pseudo", tensors, scalars)
        self.updates, self.tau_conf = int(scalars["updates"]), float(scalars["tau_conf"])
        self.admitted = int(scalars["admitted"])
        self.rng.load_state_dict(tensors)

    def save(self, checkpoint_dir: Path) -> None:
        """Buffers, env and counters beside the checkpoint's `pretrained_model/` (never pushed to the Hub)."""
        save_state(checkpoint_dir / STATE_DIR, *self.state_dict())

    def resume(self, directory: Path) -> None:
        """Load what `save` wrote; a state that does not fit this run is one CheckpointError."""
        tensors, scalars = load_state(directory)
        try:
            self.load_state_dict(tensors, scalars)
        except (KeyError, IndexError, RuntimeError, TypeError, ValueError) as e:
            why = f"{type(e).__name__}: {e}"
            raise CheckpointError(f"SD2AIL training state in {directory} does not fit this run ({why})") from e
