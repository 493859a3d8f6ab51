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

    After the last update (`release()`) lerobot-train saves its final checkpoint, evaluates and pushes: a first signal
    there lets it finish (stopped there, the run would resume with no step left and its final evaluation lost), and
    gives the signals back, so a second one stops it as usual."""

    def __init__(self, context: TrainContext):
        self.context = context
        self.requested: int | None = None
        self.previous = {sig: signal.signal(sig, self._request) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _request(self, signum: int, _frame) -> None:
        self.requested = signum

    def release(self) -> None:
        """After the last update: a signal noted during it, or the next one, lets the run finish; then the handlers
        found at start are back."""
        if self.requested is not None:
            self._finishing(self.requested, None)
            return
        for sig in self.previous:
            signal.signal(sig, self._finishing)

    def _finishing(self, signum: int, _frame) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        logger.warning("signal %s after the last update: finishing the run (final checkpoint, evaluation, Hub push); "
                       "signal again to stop", signum)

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

