"""SIGINT/SIGTERM during lerobot-train: finish the update, write a complete checkpoint, then exit."""

from __future__ import annotations

import logging
import signal
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from lerobot_sd2ail import internals

if TYPE_CHECKING:
    from lerobot_sd2ail.context import TrainContext

logger = logging.getLogger(__name__)


class SignalCheckpointer:
    """On SIGINT/SIGTERM, finish the current update, write a full lerobot-train checkpoint, then exit.

    `release()` after the last update gives the signals back, so lerobot-train's final save, eval and Hub push can be
    stopped as usual."""

    def __init__(self, context: TrainContext):
        self.context = context
        self.requested: int | None = None
        self.previous = {sig: signal.signal(sig, self._request) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _request(self, signum: int, _frame) -> None:
        self.requested = signum

    def release(self) -> None:
        """Restore the handlers found at start (a signal noted during the last update: the run finishes)."""
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        if self.requested is not None:
            logger.warning("signal %s during the last update: finishing the run; signal again to stop", self.requested)

    def checkpoint_if_requested(self, policy: torch.nn.Module) -> None:
        """Called at the start of an update, when the previous one is complete."""
        if self.requested is None:
            return
        from lerobot.utils.train_utils import get_step_checkpoint_dir, save_checkpoint, update_last_checkpoint

        loc = internals.train_loop_locals()
        if loc is None:
            raise KeyboardInterrupt
        cfg = self.context.train_cfg
        checkpoint_dir = get_step_checkpoint_dir(cfg.output_dir, cfg.steps, loc["step"])
        if is_complete_checkpoint(checkpoint_dir, loc["step"]):  # just saved or resumed from: same state, keep it
            logger.warning("signal %s: keeping written checkpoint %s before exiting", self.requested, checkpoint_dir)
        else:
            logger.warning("signal %s: writing checkpoint %s before exiting", self.requested, checkpoint_dir)
            save_checkpoint(
                checkpoint_dir=checkpoint_dir,
                step=loc["step"],
                cfg=cfg,
                policy=policy,
                optimizer=loc["optimizer"],
                scheduler=loc.get("lr_scheduler"),
                preprocessor=loc["preprocessor"],
                postprocessor=loc["postprocessor"],
            )
        update_last_checkpoint(checkpoint_dir)
        raise SystemExit(128 + self.requested)


def is_complete_checkpoint(checkpoint_dir: Path, step: int) -> bool:
    """Whether `checkpoint_dir` is the finished checkpoint of `step`: lerobot-train points `last` at a checkpoint only
    after writing all of it, and a resumed run starts from `last`."""
    from lerobot.utils.constants import CHECKPOINTS_DIR, LAST_CHECKPOINT_LINK, TRAINING_STATE_DIR
    from lerobot.utils.train_utils import load_training_step

    last = checkpoint_dir.parent / LAST_CHECKPOINT_LINK
    in_place = checkpoint_dir.parent.name == CHECKPOINTS_DIR and last.is_symlink()
    if not in_place or last.resolve() != checkpoint_dir.resolve():
        return False
    try:
        return load_training_step(checkpoint_dir / TRAINING_STATE_DIR) == step
    except (OSError, ValueError, KeyError, TypeError):
        return False

