"""cstwm_torchrl: CST-WM (a causally structured diffusion world model for embodied visual
tracking, planned with CEM) as a TorchRL extension.

The simulator side: :func:`make_env` (the ManiSkill tracking benchmark as a TorchRL env),
:class:`ExpertActor` (the logging expert as a policy module), :mod:`cstwm_torchrl.data`
(logged data sets in replay-buffer storage) and :mod:`cstwm_torchrl.evidence` (the
target-evidence detectors, :func:`load_detector`).

The model and planning side (imported on first use): :class:`LatentCodec` (the VAE),
:class:`CausalTransition` / :class:`TransitionConfig` (the transition and its variants),
:class:`WorldModel` (diffusion training and imagination), :class:`WorldModelEnv` (the world
model as a TorchRL ``ModelBasedEnvBase``), :class:`TrackingReward` / :class:`RewardConfig`
(the paper's objective), :class:`CEMPlanner` / :class:`PlannerBudget` (the paper's CEM as
an ``MPCPlannerBase``) and :class:`MPCPolicy` (detector, encoder and planner as one policy
module for collectors).
"""

from importlib import import_module

from cstwm_torchrl.envs import INFO_KEYS, UnbatchedTrackingEnv, make_env
from cstwm_torchrl.evidence import load_detector
from cstwm_torchrl.policies import ExpertActor

_LAZY = {  # name: module (these pull in diffusers and the model code, so they load on first use)
    "LatentCodec": "codec", "CausalTransition": "transition", "TransitionConfig": "transition",
    "WorldModel": "world_model", "WorldModelEnv": "world_model_env", "TrackingReward": "reward",
    "RewardConfig": "reward", "CEMPlanner": "planner", "PlannerBudget": "planner", "MPCPolicy": "mpc",
}

__all__ = ["INFO_KEYS", "ExpertActor", "UnbatchedTrackingEnv", "load_detector", "make_env", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        return getattr(import_module(f"cstwm_torchrl.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'cstwm_torchrl' has no attribute {name!r}")
