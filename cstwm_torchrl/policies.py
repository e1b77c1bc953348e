"""TorchRL policy modules over the task's reference policies.

:class:`ExpertActor` is the logging behaviour policy of the paper (Sec. 3.2.2) as a
TensorDict module that TorchRL collectors run. It reads the privileged follower's command
``expert_action`` that :func:`~cstwm_torchrl.make_env` copies from the task's info; the
exploration noise is a task option (``expert_noise_std``, ``expert_burst_prob``: it
perturbs the command before the expert's keep-away and braking rules, seeded by the
episode and restored with the task state, see :mod:`cstwm_envs.policies`). The actor keeps
its output inside the platform's limits (the velocity box and the per-step change
``delta_max`` from the previous executed action), as a logging pipeline that records only
valid commands would: the executed action then equals the logged one, and the data filter
of :mod:`cstwm_torchrl.data` drops only what another policy sent outside the limits.

:class:`ActPolicyModule` runs the task's reference policies of :mod:`cstwm_envs.policies`
(``act(obs, info)``: the PID tracker, random actions) as TensorDict modules, so that every
method of the benchmark (:mod:`cstwm_torchrl.benchmark`) is run by the same TorchRL loop.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from cstwm_envs.robot import RobotConfig


class ExpertActor(TensorDictModuleBase):
    """The privileged expert's command, kept valid, for TorchRL collectors.

    Reads ``expert_action`` [*B, 3] and ``prev_action`` [*B, 3]; writes ``action`` [*B, 3]
    float32 within the platform's limits. Any batch shape ``B`` works.

    Args:
        robot: the platform limits (those of the env).

    Example:
        >>> from cstwm_torchrl import ExpertActor, make_env
        >>> env = make_env("hall", "val", episode_seeds=[0, 1], expert_noise_std=0.2, expert_burst_prob=0.05)
        >>> td = env.rollout(3, ExpertActor(RobotConfig()))
        >>> td["action"].shape
        torch.Size([3, 3])
    """

    in_keys = ["expert_action", "prev_action"]
    out_keys = ["action"]

    def __init__(self, robot: RobotConfig):
        super().__init__()
        self.robot = robot

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        command = tensordict.get("expert_action")
        if command.shape[-1] != 3:
            raise ValueError(f"expert_action must end in 3 = (vx, vy, omega), got shape {tuple(command.shape)}")
        previous = tensordict.get("prev_action").reshape(-1, 3).detach().cpu().numpy().astype(np.float64)
        commands = command.reshape(-1, 3).detach().cpu().numpy().astype(np.float64)
        actions = np.stack([self.robot.saturate(a, prev)[0] for a, prev in zip(commands, previous)])
        tensordict.set("action", torch.as_tensor(actions, dtype=torch.float32, device=command.device)
                       .reshape(command.shape))
        return tensordict


class ActPolicyModule(TensorDictModuleBase):
    """A gymnasium-style policy (``reset(seed)``, ``act(obs, info) -> [3]``) as a TensorDict module.

    Reads ``rgb`` [S, S, 3], ``pose`` [3], ``prev_action`` [3] (the observation) and whichever
    info keys of :data:`~cstwm_torchrl.envs.INFO_KEYS` the tensordict holds (as ``info``);
    writes ``action`` [3] float32. One env only (``batch_size=()``): these policies keep
    per-episode state (a PID's integrators, a random generator).

    Args:
        policy: e.g. :class:`cstwm_envs.policies.PIDPolicy` or ``RandomPolicy``.

    Example:
        >>> from cstwm_envs.policies import RandomPolicy
        >>> env = make_env("hall", "val", episode_seeds=[0])
        >>> policy = ActPolicyModule(RandomPolicy(RobotConfig()))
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
        from cstwm_torchrl.envs import INFO_KEYS

        if tensordict.batch_dims != 0:
            raise ValueError(f"ActPolicyModule runs one env (batch_size ()), got batch {tuple(tensordict.batch_size)}")
        obs = {k: tensordict.get(k).detach().cpu().numpy() for k in self.in_keys}
        info = {k: tensordict.get(k).detach().cpu().numpy() for k in INFO_KEYS if k in tensordict.keys()}
        action = np.asarray(self.policy.act(obs, info), dtype=np.float32)
        if action.shape != (3,):
            raise ValueError(f"{self.name}.act must return an action of shape (3,), got {action.shape}")
        tensordict.set("action", torch.as_tensor(action, device=tensordict.device))
        return tensordict
