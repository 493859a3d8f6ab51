"""SD2AIL as a LeRobot policy plugin: importing this package registers the `sd2ail` policy and `mujoco` env types."""

from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig
from lerobot_sd2ail.envs import MujocoEnv

__all__ = ["SD2AILConfig", "MujocoEnv", "SD2AILPolicy", "make_sd2ail_pre_post_processors"]


def __getattr__(name: str):
    """Import the (torch-heavy) model and processors lazily; the config import is enough for registration."""
    if name == "SD2AILPolicy":
        from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy

        return SD2AILPolicy
    if name == "make_sd2ail_pre_post_processors":
        from lerobot_sd2ail.processor_sd2ail import make_sd2ail_pre_post_processors

        return make_sd2ail_pre_post_processors
    raise AttributeError(name)
