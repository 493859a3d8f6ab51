"""`module:function` experts for `lerobot-sd2ail record` in tests."""

import numpy as np


def hopper_tanh(observation: np.ndarray) -> np.ndarray:
    """A deterministic Hopper-v5 controller (not an expert; enough for tiny real datasets)."""
    return np.tanh(3.0 * observation[:3])
