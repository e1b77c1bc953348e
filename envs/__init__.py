"""cstwm_envs: the ManiSkill3 / SAPIEN embodied visual tracking benchmark of CST-WM.

Importing the package registers the gymnasium id ``CSTWM-Track-v0``
(:class:`~cstwm_envs.task.TrackingEnv`, its options a :class:`~cstwm_envs.task.TaskConfig`).
"""

from cstwm_envs.protocols import PROTOCOLS
from cstwm_envs.robot import RobotConfig
from cstwm_envs.scenes import FAMILIES, SPLITS
from cstwm_envs.task import ENV_ID, TaskConfig, TrackingEnv
from cstwm_envs.world import CONTACT_MODES

__all__ = ["CONTACT_MODES", "ENV_ID", "FAMILIES", "PROTOCOLS", "SPLITS", "RobotConfig", "TaskConfig", "TrackingEnv"]
