"""The logging behaviour policy of the paper (Sec. 3.2.2) as a TensorDict module.

:class:`ExpertActor` reads the privileged follower's command ``expert_action`` that
:func:`~cstwm_torchrl.data.tracking_env.make_env` copies from the task's info; the
exploration noise is a task option (``expert_noise_std``, ``expert_burst_prob``: it
perturbs the command before the expert's keep-away and braking rules, seeded by the
episode and restored with the task state, see :mod:`cstwm_envs.policies`). The actor keeps
its output inside the platform's limits (the velocity box and the per-step change
``delta_max`` from the previous executed action), as a logging pipeline that records only
valid commands would: the executed action then equals the logged one, and the data filter
of :mod:`cstwm_torchrl.data.datasets` drops only what another policy sent outside the limits.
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
