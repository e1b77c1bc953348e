"""cstwm_torchrl: CST-WM (a causally structured diffusion world model for embodied visual
tracking, planned with CEM) as a TorchRL extension.

So far: :func:`make_env`, the ManiSkill tracking benchmark as a TorchRL env;
:class:`ExpertActor`, the logging expert as a policy module for TorchRL collectors;
:mod:`cstwm_torchrl.data`, logged data sets in replay-buffer storage; and
:mod:`cstwm_torchrl.evidence`, the target-evidence detectors (:func:`load_detector`).
"""

from cstwm_torchrl.envs import INFO_KEYS, UnbatchedTrackingEnv, make_env
from cstwm_torchrl.evidence import load_detector
from cstwm_torchrl.policies import ExpertActor

__all__ = ["INFO_KEYS", "ExpertActor", "UnbatchedTrackingEnv", "load_detector", "make_env"]
