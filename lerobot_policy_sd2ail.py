"""Alias module so LeRobot's plugin loader (which imports distributions named `lerobot_policy_*`) finds SD2AIL.

In LeRobot's command-line tools it also installs the one-line display of the plugin's input errors
(`lerobot_sd2ail.errors.install_cli_error_hook`; a user's own script keeps Python's tracebacks).
"""

import lerobot_sd2ail  # noqa: F401  (registers the sd2ail policy and the mujoco env types)
from lerobot_sd2ail.errors import install_cli_error_hook

install_cli_error_hook()
