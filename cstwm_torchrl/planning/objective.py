"""The planning objective of CST-WM (paper Eq. reward, App. A "Admissible action and safe rollout sets").

For an imagined step t -> t+1 under action a_t, with the evidence read from the imagined
view H_{t+1} = (H_vis, H_area):

    r_t = beta_vis H_vis - beta_dist |sqrt(H_area) - alpha|
          - lambda_valid 1[a_t not in A_valid] - lambda_safe 1[S_{t+1} not in O_safe]

A_valid: ||v||_inf <= v_max, |omega| <= omega_max and ||a_t - a_{t-1}||_inf <= delta_max,
with a_{-1} the last executed action. O_safe is a kinematic clearance proxy on the
predicted robot branch alone: a state is unsafe when the predicted displacement of one
control period exceeds v_max dt by more than d_safe (no map, no depth; the paper's
wording "the proxy is not a distance to obstacles"). Summed over t = 0..T-1 this is the
paper's score of a candidate sequence. The limits come from the task's
:class:`~cstwm_envs.robot.RobotConfig`; the weights and alpha default to the paper's.

Example:
    >>> from cstwm_envs.robot import RobotConfig
    >>> reward = TrackingReward(RewardConfig(), RobotConfig())
    >>> r = reward(evidence, action, prev_action, displacement)   # [N, 2], [N, 3], [N, 3], [N] -> [N, 1]
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn

from cstwm_envs.robot import RobotConfig

# alpha for this project's task (64 px, 90 degree FOV): the median sqrt(H_area) of a visible
# target at 1.5-2 m in the val data sets is 0.225 (0.293 at 1-1.5 m); the paper's 0.5 would
# mean about 0.7 m here, inside the 1 m minimum of the following range.
TASK_TARGET_SCALE = 0.25
VALIDITY_TOLERANCE = 1e-5  # float rounding allowance so a command exactly at a limit counts as valid


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the planning objective (defaults: the paper's App. C "Planning").

    Args:
        vis_weight: beta_vis, reward for seeing the target.
        scale_weight: beta_dist, penalty per unit of |sqrt(H_area) - alpha|.
        target_scale: alpha, the reference apparent scale sqrt(H_area).
        invalid_action_penalty: lambda_valid, per action outside A_valid.
        unsafe_state_penalty: lambda_safe, per predicted state outside O_safe.
        safety_margin: d_safe in metres.
    """

    vis_weight: float = 1.0
    scale_weight: float = 1.0
    target_scale: float = 0.5
    invalid_action_penalty: float = 1.0
    unsafe_state_penalty: float = 1.0
    safety_margin: float = 0.20

    def __post_init__(self):
        for name, value in asdict(self).items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"RewardConfig.{name} must be a finite number >= 0, got {value!r}")
        if not self.target_scale <= 1:
            raise ValueError(f"RewardConfig.target_scale (alpha, a sqrt area fraction) must lie in [0, 1], "
                             f"got {self.target_scale!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def invalid_actions(action: torch.Tensor, prev_action: torch.Tensor, robot: RobotConfig) -> torch.Tensor:
    """1[a_t not in A_valid] as a bool tensor [...] for actions [..., 3] and the previous ones [..., 3]."""
    if action.shape[-1] != 3 or prev_action.shape != action.shape:
        raise ValueError(f"action and prev_action must both be [..., 3], got {tuple(action.shape)} and "
                         f"{tuple(prev_action.shape)}")
    tol = VALIDITY_TOLERANCE
    speed = action[..., :2].abs().amax(-1) > robot.v_max + tol
    turn = action[..., 2].abs() > robot.omega_max + tol
    jump = (action - prev_action).abs().amax(-1) > robot.delta_max + tol
    return speed | turn | jump


def unsafe_states(displacement: torch.Tensor, robot: RobotConfig, safety_margin: float) -> torch.Tensor:
    """1[S_{t+1} not in O_safe]: d_clr = v_max dt + d_safe - |Delta p| < 0, for displacements [...] in metres."""
    return robot.v_max * robot.dt + safety_margin - displacement < 0


class TrackingReward(nn.Module):
    """Per-step reward r_t of the paper's Eq. (reward); see the module docstring.

    Args:
        config: weights, alpha and d_safe.
        robot: the platform limits of the task (A_valid, v_max dt).

    Inputs (module call): ``evidence`` [..., 2] = (H_vis, H_area) of the imagined next view,
    ``action`` [..., 3] a_t, ``prev_action`` [..., 3] a_{t-1}, ``displacement`` [...] |p_{t+1} - p_t| (m).
    Output: reward [..., 1].

    Example:
        >>> reward = TrackingReward(RewardConfig(), RobotConfig())
        >>> reward(torch.tensor([[1.0, 0.25]]), torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1))
        tensor([[1.]])
    """

    def __init__(self, config: RewardConfig = RewardConfig(), robot: RobotConfig = RobotConfig()):
        super().__init__()
        self.config, self.robot = config, robot

    def forward(self, evidence: torch.Tensor, action: torch.Tensor, prev_action: torch.Tensor,
                displacement: torch.Tensor) -> torch.Tensor:
        if evidence.shape[-1] != 2 or evidence.shape[:-1] != action.shape[:-1]:
            raise ValueError(f"evidence must be [..., 2] = (H_vis, H_area) with the action's batch shape "
                             f"{tuple(action.shape[:-1])}, got {tuple(evidence.shape)}")
        if displacement.shape != action.shape[:-1]:
            raise ValueError(f"displacement must be [...] = {tuple(action.shape[:-1])}, got {tuple(displacement.shape)}")
        c = self.config
        scale = evidence[..., 1].clamp_min(0).sqrt()
        r = c.vis_weight * evidence[..., 0] - c.scale_weight * (scale - c.target_scale).abs()
        r = r - c.invalid_action_penalty * invalid_actions(action, prev_action, self.robot).to(r.dtype)
        r = r - c.unsafe_state_penalty * unsafe_states(displacement, self.robot, c.safety_margin).to(r.dtype)
        return r.unsqueeze(-1)
