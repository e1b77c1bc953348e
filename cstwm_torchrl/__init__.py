"""cstwm_torchrl: CST-WM (a causally structured diffusion world model for embodied visual
tracking, planned with CEM) as a TorchRL extension.

So far: :func:`make_env`, the ManiSkill tracking benchmark as a TorchRL env.
"""

from cstwm_torchrl.envs import INFO_KEYS, UnbatchedTrackingEnv, make_env

__all__ = ["INFO_KEYS", "UnbatchedTrackingEnv", "make_env"]
