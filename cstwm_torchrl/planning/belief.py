"""What the planner remembers between steps, in the odometry frame: where the target was last seen (the
objective's pursuit and range terms) and where the robot's own motion was cut (its blocked-motion term).

The paper's objective scores only what the imagined views show. Once the target is hidden, a
weak world model imagines nothing that tells the planner where to go, and the robot wanders
or pushes into the wall the target went behind. :class:`TargetBelief` keeps one point: the
target's position g at its last detection, from the detector's box and the odometry alone,

    g = p + r (cos(psi + b), sin(psi + b)),   r = k / sqrt(H_area),   b = -atan(u tan(fov / 2)),

with the robot's odometry pose (p, psi), the box's horizontal offset u in [-1, 1]
(:func:`~cstwm_torchrl.planning.objective.box_offset`) and the range constant k
(:data:`~cstwm_torchrl.planning.objective.RANGE_CONSTANT`). While the target is detected, the objective's
range term holds the imagined poses at the following distance from g and facing it; while it stays undetected
for at most ``memory`` steps, the pursuit term draws them toward g instead; a detection updates g. With a
gate (``gate_speed``), a detection farther from g than the target can have walked since it was last seen,
plus the range estimate's error, is taken for another person (a distractor the detector reports instead) and
counts as no detection, so the terms keep to the target's last point. No map, depth or privileged
value is read: a point seen from the robot had a free line of sight at that moment.
:class:`BlockedMotionMemory` keeps the half-planes that blocked the robot's recent moves.

Example:
    >>> belief = TargetBelief(RobotConfig(), memory=30)
    >>> belief(evidence, box, pose)   # [*B, 2], [*B, 4], [*B, 3] -> target_belief [*B, 4] = (g_x, g_y, hidden, seen)
"""

from __future__ import annotations

import math

import torch
from torch import nn

from cstwm_envs.robot import RobotConfig, integrate_pose
from cstwm_torchrl.data.detectors import is_visible
from cstwm_torchrl.planning.objective import RANGE_CONSTANT, box_offset

MAX_RANGE = 8.0  # m: a tiny box is a far target, not an infinitely far one
# the gate's allowance for the range estimate's error, relative to the new detection's range: the 97th
# percentile of the estimate's relative error in the calibration (docs/planning.md, "Two memories") was 0.31
GATE_RANGE_ERROR = 0.3


class TargetBelief(nn.Module):
    """The target's last detected position and whether the pursuit term should chase it (module docstring).

    Args:
        robot: the platform (its camera's field of view).
        memory: steps after the last detection for which the belief stays active (>= 1).
        range_constant: k of the range estimate r = k / sqrt(H_area) (m).
        gate_speed: the fastest the target is taken to move (m/s); a detection farther than
            ``gate_speed`` dt (steps since the last accepted one) + :data:`GATE_RANGE_ERROR` r from g is
            another person's while the belief is within its memory. 0: no gate, every detection is the target's.

    Inputs: ``evidence`` [*B, 2] = (H_vis, H_area) and ``evidence_box`` [*B, 4] of the current view (a
    detector's outputs), ``pose`` [*B, 3] odometry. Output: ``target_belief`` [*B, 4] = (g_x, g_y, hidden,
    seen): seen 1 when the target is detected in this view; hidden 1 while it is undetected and was detected
    within ``memory`` steps (g is then the last detection's point, or 0 before any detection). The state is
    per batch element; :meth:`reset` at an episode start (a batch of another size also starts afresh).

    Example:
        >>> belief = TargetBelief(RobotConfig())
        >>> seen = belief(torch.tensor([0.9, 0.0625]), torch.tensor([0.45, 0.2, 0.55, 0.8]), torch.zeros(3))
        >>> seen                                           # 1.56 m ahead, detected now
        tensor([1.5600, 0.0000, 0.0000, 1.0000])
        >>> belief(torch.zeros(2), -torch.ones(4), torch.zeros(3))[2:]   # hidden: chase the last point
        tensor([1., 0.])
    """

    def __init__(self, robot: RobotConfig = RobotConfig(), memory: int = 30, range_constant: float = RANGE_CONSTANT,
                 gate_speed: float = 0.0):
        super().__init__()
        if not (isinstance(memory, int) and memory >= 1):
            raise ValueError(f"TargetBelief memory must be an integer >= 1 (steps), got {memory!r}")
        if not (math.isfinite(range_constant) and range_constant > 0):
            raise ValueError(f"TargetBelief range_constant must be > 0 metres, got {range_constant!r}")
        if not (math.isfinite(gate_speed) and gate_speed >= 0):
            raise ValueError(f"TargetBelief gate_speed must be >= 0 m/s (0: no gate), got {gate_speed!r}")
        self.tan_half_fov, self.memory, self.range_constant = math.tan(robot.fov / 2), memory, range_constant
        self.gate_step, self.gate_speed = robot.dt * gate_speed, gate_speed
        self.reset()

    def reset(self) -> None:
        """Forget the target (an episode starts)."""
        self.point = None   # [B, 2] g in the odometry frame
        self.unseen = None  # [B] steps since the last detection (memory + 1: none within memory)

    def forward(self, evidence: torch.Tensor, evidence_box: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        batch = pose.shape[:-1]
        if pose.shape[-1] != 3 or evidence.shape != (*batch, 2) or evidence_box.shape != (*batch, 4):
            raise ValueError(f"TargetBelief needs evidence [*B, 2], evidence_box [*B, 4] and pose [*B, 3] with one "
                             f"batch shape; got {tuple(evidence.shape)}, {tuple(evidence_box.shape)}, {tuple(pose.shape)}")
        evidence, box, pose = evidence.reshape(-1, 2).float(), evidence_box.reshape(-1, 4).float(), pose.reshape(-1, 3).float()
        b = pose.shape[0]
        if self.point is None or self.point.shape[0] != b or self.point.device != pose.device:
            self.point = pose.new_zeros(b, 2)
            self.unseen = torch.full((b,), self.memory + 1, dtype=torch.long, device=pose.device)
        seen = is_visible(evidence[:, 0]) & (box[:, 0] >= 0) & (evidence[:, 1] > 0)
        distance = (self.range_constant / evidence[:, 1].clamp_min(1e-8).sqrt()).clamp(max=MAX_RANGE)
        heading = pose[:, 2] - torch.atan(box_offset(box) * self.tan_half_fov)
        point = pose[:, :2] + distance[:, None] * torch.stack([heading.cos(), heading.sin()], -1)
        if self.gate_speed > 0:  # within memory, a detection beyond the target's reach is another person's
            reach = self.gate_step * (self.unseen + 1) + GATE_RANGE_ERROR * distance
            seen = seen & ((self.unseen > self.memory) | ((point - self.point).norm(dim=-1) <= reach))
        self.point = torch.where(seen[:, None], point, self.point)
        self.unseen = torch.where(seen, torch.zeros_like(self.unseen), (self.unseen + 1).clamp(max=self.memory + 1))
        hidden = ((self.unseen >= 1) & (self.unseen <= self.memory)).to(pose.dtype)
        return torch.cat([self.point, hidden[:, None], seen[:, None].to(pose.dtype)], -1).reshape(*batch, 4)


class BlockedMotionMemory(nn.Module):
    """Where the robot's own motion was cut: the half-planes of the objective's blocked-motion term.

    A blocked move slides along the obstacle (the task's slide semantics), so the odometry moves less than
    the executed command: the part of the commanded translation that is missing, c = f_x(x_{t-1}, a_{t-1}) -
    x_t, points into what blocked it. When |c| exceeds ``tolerance``, the robot's position q = p_t and the
    normal n = c / |c| are remembered as a half-plane n . (p - q) > 0 that an imagined pose should not
    enter. The last ``slots`` half-planes are kept, each for ``memory`` steps. Only the odometry and the
    executed command are read: what a wheeled robot knows of its own motion, no map or bumper.

    Args:
        robot: the platform (its control period dt).
        memory: steps a half-plane is kept (>= 1).
        slots: half-planes kept at once (>= 1), the newest first.
        tolerance: the missing translation (m) that counts as a cut move (float odometry is exact to ~1e-6 m).

    Inputs: ``pose`` [*B, 3] odometry and ``prev_action`` [*B, 3], the command executed since the last call.
    Output: ``blocked_planes`` [*B, slots, 5] = (q_x, q_y, n_x, n_y, active). :meth:`reset` at an episode start.

    Example:
        >>> memory = BlockedMotionMemory(RobotConfig())
        >>> memory(torch.zeros(3), torch.zeros(3))[0]                        # no motion yet: nothing
        tensor([0., 0., 0., 0., 0.])
        >>> memory(torch.zeros(3), torch.tensor([1.0, 0.0, 0.0]))[0]         # commanded 0.2 m forward, went nowhere
        tensor([0., 0., 1., 0., 1.])
    """

    def __init__(self, robot: RobotConfig = RobotConfig(), memory: int = 25, slots: int = 4, tolerance: float = 0.01):
        super().__init__()
        for name, value in (("memory", memory), ("slots", slots)):
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"BlockedMotionMemory {name} must be an integer >= 1, got {value!r}")
        if not (math.isfinite(tolerance) and tolerance > 0):
            raise ValueError(f"BlockedMotionMemory tolerance must be > 0 metres, got {tolerance!r}")
        self.dt, self.memory, self.slots, self.tolerance = robot.dt, memory, slots, tolerance
        self.reset()

    def reset(self) -> None:
        """Forget every half-plane and the last pose (an episode starts)."""
        self.last_pose = None  # [B, 3]
        self.planes = None     # [B, slots, 4] (q_x, q_y, n_x, n_y)
        self.ages = None       # [B, slots] steps since each was recorded (memory + 1: empty)

    def forward(self, pose: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        if pose.shape[-1] != 3 or prev_action.shape != pose.shape:
            raise ValueError(f"BlockedMotionMemory needs pose [*B, 3] and prev_action [*B, 3], got {tuple(pose.shape)} "
                             f"and {tuple(prev_action.shape)}")
        batch = pose.shape[:-1]
        pose, command = pose.reshape(-1, 3).float(), prev_action.reshape(-1, 3).float()
        b = pose.shape[0]
        if self.planes is None or self.planes.shape[0] != b or self.planes.device != pose.device:
            self.planes = pose.new_zeros(b, self.slots, 4)
            self.ages = torch.full((b, self.slots), self.memory + 1, dtype=torch.long, device=pose.device)
            self.last_pose = None
        self.ages = (self.ages + 1).clamp(max=self.memory + 1)
        if self.last_pose is not None:
            cut = integrate_pose(self.last_pose, command, self.dt)[:, :2] - pose[:, :2]
            size = cut.norm(dim=-1, keepdim=True)
            blocked = size[:, 0] > self.tolerance
            plane = torch.cat([pose[:, :2], cut / size.clamp_min(1e-12)], -1)
            shifted = torch.cat([plane[:, None], self.planes[:, :-1]], 1)
            aged = torch.cat([torch.zeros_like(self.ages[:, :1]), self.ages[:, :-1]], 1)
            self.planes = torch.where(blocked[:, None, None], shifted, self.planes)
            self.ages = torch.where(blocked[:, None], aged, self.ages)
        self.last_pose = pose.clone()
        active = (self.ages <= self.memory).to(pose.dtype)
        return torch.cat([self.planes, active[..., None]], -1).reshape(*batch, self.slots, 5)
