"""The baselines CST-WM is compared with, as TensorDict policy modules.

- :mod:`~cstwm_torchrl.baselines.reactive`: :class:`ReactivePolicy`, the behaviour-cloned reactive CNN.
- :mod:`~cstwm_torchrl.baselines.reference`: :class:`ActPolicyModule`, the task's reference policies
  (PID tracker, random) of :mod:`cstwm_envs.policies`.
"""

from cstwm_torchrl.baselines.reactive import ReactivePolicy, ReactivePolicyConfig
from cstwm_torchrl.baselines.reference import ActPolicyModule

__all__ = ["ActPolicyModule", "ReactivePolicy", "ReactivePolicyConfig"]
