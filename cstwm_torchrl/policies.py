"""TorchRL policy modules over the task's reference policies.

:class:`ExpertActor` is the logging behaviour policy of the paper (Sec. 3.2.2) as a
TensorDict module that TorchRL collectors run: it reads the privileged follower's command
``expert_action`` that :func:`~cstwm_torchrl.make_env` copies from the task's info, and
adds the exploration noise of :class:`cstwm_envs.policies.ExpertPolicy` (one noise
process per env of the batch, restarted from the episode seed at every episode start),
so that the same seed gives the same logged actions in every run. Its output is kept
inside the platform's limits (the velocity box and the per-step change ``delta_max``
from the previous executed action), as a logging pipeline that records only valid
commands would: the executed action then equals the logged one, and the data filter of
:mod:`cstwm_torchrl.data` drops only what another policy sent outside the limits.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from cstwm_envs.policies import ExpertPolicy
from cstwm_envs.robot import RobotConfig


class ExpertActor(TensorDictModuleBase):
    """The privileged expert with exploration noise, for TorchRL collectors.

    Reads ``expert_action`` [*B, 3], ``prev_action`` [*B, 3], ``is_init`` [*B, 1] (add
    ``torchrl.envs.InitTracker()`` to the env) and ``episode_seed`` [*B, 1]; writes
    ``action`` [*B, 3] float32, within the platform's limits. Any batch
    shape ``B`` (``()`` for one env, ``[N]`` for N envs) works; each env keeps its own
    noise process.

    Args:
        robot: the platform limits (the noise is a fraction of each limit).
        noise_std: Ornstein-Uhlenbeck noise scale as a fraction of each limit.
        burst_prob: per-step probability of a 3-8 step burst of one random action.

    Example:
        >>> from torchrl.envs import InitTracker, TransformedEnv
        >>> from cstwm_torchrl import ExpertActor, make_env
        >>> env = TransformedEnv(make_env("hall", "val", episode_seeds=[0, 1]), InitTracker())
        >>> actor = ExpertActor(env.base_env._env.task.robot_config, noise_std=0.2)
        >>> td = env.rollout(3, actor)
        >>> td["action"].shape
        torch.Size([3, 3])
    """

    in_keys = ["expert_action", "prev_action", "is_init", "episode_seed"]
    out_keys = ["action"]

    def __init__(self, robot: RobotConfig, noise_std: float = 0.0, burst_prob: float = 0.0):
        super().__init__()
        ExpertPolicy(robot, noise_std, burst_prob)  # validates the settings now, not at the first step
        self.robot, self.noise_std, self.burst_prob = robot, noise_std, burst_prob
        self._noise: dict[int, ExpertPolicy] = {}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        command = tensordict.get("expert_action")
        if command.shape[-1] != 3:
            raise ValueError(f"expert_action must end in 3 = (vx, vy, omega), got shape {tuple(command.shape)}")
        batch = command.shape[:-1]
        commands = command.reshape(-1, 3).detach().cpu().numpy()
        previous = tensordict.get("prev_action").reshape(-1, 3).detach().cpu().numpy().astype(np.float64)
        starts = tensordict.get("is_init").reshape(-1).cpu().numpy()
        seeds = tensordict.get("episode_seed").reshape(-1).cpu().numpy()
        actions = np.empty_like(commands, dtype=np.float32)
        for i, (a, prev, start, seed) in enumerate(zip(commands, previous, starts, seeds)):
            if start or i not in self._noise:
                self._noise[i] = ExpertPolicy(self.robot, self.noise_std, self.burst_prob, seed=int(seed))
            actions[i] = self.robot.saturate(self._noise[i].act(None, {"expert_action": a}), prev)[0]
        tensordict.set("action", torch.as_tensor(actions, device=command.device).reshape(*batch, 3))
        return tensordict
