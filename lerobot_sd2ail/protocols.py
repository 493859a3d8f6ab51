"""What data and Hub IO (`synthetic.py`, `checkpoint_extras.py`, `hub.py`) read from an SD2AIL policy.

`SD2AILPolicy` (modeling_sd2ail.py) is the one implementation; the IO modules are typed against this interface so
that the policy, which calls them from LeRobot's save and push hooks, is the only side that imports the other.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np
from torch import Tensor

if TYPE_CHECKING:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig
    from lerobot_sd2ail.context import TrainContext
    from lerobot_sd2ail.discriminator import DiffusionDiscriminator, MLPDiscriminator
    from lerobot_sd2ail.online import OnlineRun


class TrainedPolicy(Protocol):
    """An SD2AIL policy: its config, discriminator, model space and (inside lerobot-train) its online run."""

    config: SD2AILConfig
    discriminator: DiffusionDiscriminator | MLPDiscriminator | None
    obs_mean: Tensor
    obs_std: Tensor
    online_run: OnlineRun | None
    train_context: TrainContext | None
    dataset_meta: LeRobotDatasetMetadata | None

    @property
    def expert_episodes(self) -> list[int] | None:
        """The expert episodes of the run (None: all)."""
        ...

    def to_env_action(self, action: Tensor) -> Tensor:
        """[-1, 1] -> the env's action bounds."""
        ...

    def model_input(self, obs: Tensor | np.ndarray, env_action: Tensor | np.ndarray) -> Tensor:
        """(normalised obs, action in [-1, 1]) of raw observations and env-scale actions."""
        ...
