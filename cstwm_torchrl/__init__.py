"""cstwm_torchrl: CST-WM (a causally structured diffusion world model for embodied visual
tracking, planned with CEM) as a TorchRL extension.

So far: :func:`make_env`, the ManiSkill tracking benchmark as a TorchRL env, and
:class:`ExpertActor`, the logging expert as a policy module for TorchRL collectors.
"""

from cstwm_torchrl.envs import INFO_KEYS, UnbatchedTrackingEnv, make_env
from cstwm_torchrl.policies import ExpertActor

__all__ = ["INFO_KEYS", "ExpertActor", "UnbatchedTrackingEnv", "make_env"]
