"""Alias module so LeRobot's plugin loader (which imports distributions named `lerobot_policy_*`) finds SD2AIL."""

import lerobot_sd2ail  # noqa: F401  (registers the sd2ail policy and the mujoco env types)
