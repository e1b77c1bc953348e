"""The task's reference policies as TensorDict modules.

:class:`ActPolicyModule` runs the gymnasium-style policies of :mod:`cstwm_envs.policies`
(``act(obs, info)``: the PID tracker, random actions) as TensorDict modules, so that every
method of the benchmark (:mod:`cstwm_torchrl.evaluation`) is run by the same TorchRL loop.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from cstwm_torchrl.data.tracking_env import INFO_KEYS


class ActPolicyModule(TensorDictModuleBase):
    """A gymnasium-style policy (``reset(seed)``, ``act(obs, info) -> [3]``) as a TensorDict module.

    Reads ``rgb`` [S, S, 3], ``pose`` [3], ``prev_action`` [3] (the observation) and whichever
    info keys of :data:`~cstwm_torchrl.data.tracking_env.INFO_KEYS` the tensordict holds (as ``info``);
    writes ``action`` [3] float32. One env only (``batch_size=()``): these policies keep
    per-episode state (a PID's integrators, a random generator).

    Args:
        policy: e.g. :class:`cstwm_envs.policies.PIDPolicy` or ``UniformRandomPolicy``.

    Example:
        >>> from cstwm_envs.policies import UniformRandomPolicy
        >>> env = make_env("hall", "val", episode_seeds=[0])
        >>> policy = ActPolicyModule(UniformRandomPolicy(RobotConfig()))
        >>> policy.reset(0)
        >>> env.rollout(3, policy)["action"].shape
        torch.Size([3, 3])
    """

    in_keys = ["rgb", "pose", "prev_action"]
    out_keys = ["action"]

    def __init__(self, policy):
        super().__init__()
        if not (callable(getattr(policy, "act", None)) and callable(getattr(policy, "reset", None))):
            raise TypeError(f"policy must have act(obs, info) and reset(seed), got {type(policy).__name__}")
        self.policy = policy
        self.name = getattr(policy, "name", type(policy).__name__)

    def reset(self, seed: int = 0) -> None:
        """A new episode (the wrapped policy's ``reset``)."""
        self.policy.reset(seed)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims != 0:
            raise ValueError(f"ActPolicyModule runs one env (batch_size ()), got batch {tuple(tensordict.batch_size)}")
        obs = {k: tensordict.get(k).detach().cpu().numpy() for k in self.in_keys}
        info = {k: tensordict.get(k).detach().cpu().numpy() for k in INFO_KEYS if k in tensordict.keys()}
        action = np.asarray(self.policy.act(obs, info), dtype=np.float32)
        if action.shape != (3,):
            raise ValueError(f"{self.name}.act must return an action of shape (3,), got {action.shape}")
        tensordict.set("action", torch.as_tensor(action, device=tensordict.device))
        return tensordict
