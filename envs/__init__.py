"""cstwm_envs: the ManiSkill3 / SAPIEN embodied visual tracking benchmark of CST-WM.

Importing the package registers the gymnasium id ``CSTWM-Track-v0``
(:class:`~cstwm_envs.task.TrackingEnv`, its options a :class:`~cstwm_envs.config.TaskConfig`).
Without ManiSkill and SAPIEN installed (a GPU node that only plans or trains) the package still
imports: the task's options, geometry, robot and evidence code need neither, and ``TrackingEnv``
then raises an ImportError naming what is missing.
"""

from cstwm_envs.config import ENV_ID, TaskConfig
from cstwm_envs.protocols import PROTOCOLS
from cstwm_envs.robot import RobotConfig
from cstwm_envs.scenes import FAMILIES, SPLITS
from cstwm_envs.world import CONTACT_MODES

SIMULATOR_PACKAGES = ("mani_skill", "sapien", "gymnasium")  # what the task itself needs beyond the rest

try:
    from cstwm_envs.task import TrackingEnv  # registers CSTWM-Track-v0
except ModuleNotFoundError as missing:
    if missing.name not in SIMULATOR_PACKAGES:
        raise
    _SIMULATOR_MISSING = missing


def __getattr__(name):
    if name == "TrackingEnv":  # reached only when the simulator could not be imported
        raise ImportError(f"{ENV_ID} needs the simulator ({_SIMULATOR_MISSING.name} is not installed): "
                          "pip install mani_skill sapien (make setup)") from _SIMULATOR_MISSING
    raise AttributeError(f"module 'cstwm_envs' has no attribute {name!r}")


__all__ = ["CONTACT_MODES", "ENV_ID", "FAMILIES", "PROTOCOLS", "SIMULATOR_PACKAGES", "SPLITS", "RobotConfig",
           "TaskConfig", "TrackingEnv"]
