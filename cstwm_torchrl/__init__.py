"""cstwm_torchrl: CST-WM (a causally structured diffusion world model for embodied visual
tracking, planned with CEM) as a TorchRL extension.

Sub-packages, in the order of the data's path (the paper's Figure 2); lower ones never import
higher ones:

- :mod:`cstwm_torchrl.data`: the simulator as a TorchRL env, the logging expert, data sets, detectors;
- :mod:`cstwm_torchrl.world_model`: the codec, the causal transition and its variants, diffusion;
- :mod:`cstwm_torchrl.planning`: the objective, the world-model env, CEM, the MPC policy;
- :mod:`cstwm_torchrl.baselines`: the reactive CNN and the task's reference policies;
- :mod:`cstwm_torchrl.diagnostics`: paired interventions and the offline measures;
- :mod:`cstwm_torchrl.evaluation`: the closed-loop benchmark (methods, runner, records, report).

The most used names are exported here, each imported on first use (so that the model and the
planner import without the simulator installed): the simulator side (:func:`make_env`, :func:`task_of`,
:class:`ExpertActor`, :func:`load_detector`) and the model and planning side: :class:`LatentCodec` (the VAE),
:class:`CausalTransition` / :class:`TransitionConfig` (the transition and its variants),
:class:`DiffusionTransition` (diffusion training and imagination), :class:`ImaginedTrackingEnv` (the world
model as a TorchRL ``ModelBasedEnvBase``), :class:`TrackingReward` / :class:`RewardConfig`
(the paper's objective), :class:`TrackingCEMPlanner` / :class:`PlannerBudget` (the paper's CEM as
an ``MPCPlannerBase``) and :class:`MPCPolicy` (detector, encoder and planner as one policy
module for collectors).
"""

from importlib import import_module

_LAZY = {  # name: sub-package (the simulator, diffusers and the model code load on first use)
    "INFO_KEYS": "data", "ExpertActor": "data", "UnbatchedTrackingEnv": "data", "load_detector": "data",
    "make_env": "data", "task_of": "data",
    "LatentCodec": "world_model", "CausalTransition": "world_model", "TransitionConfig": "world_model",
    "DiffusionTransition": "world_model", "ImaginedTrackingEnv": "planning", "TrackingReward": "planning",
    "RewardConfig": "planning", "TrackingCEMPlanner": "planning", "PlannerBudget": "planning",
    "PlannerConfig": "planning", "MPCPolicy": "planning",
}

__all__ = list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(import_module(f"cstwm_torchrl.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'cstwm_torchrl' has no attribute {name!r}")
