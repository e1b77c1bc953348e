"""What the planner remembers between steps, in the odometry frame: where the target was last seen (the
objective's pursuit and range terms) and where the robot's own motion was cut (its blocked-motion term).

The paper's objective scores only what the imagined views show. Once the target is hidden, a
weak world model imagines nothing that tells the planner where to go, and the robot wanders
or pushes into the wall the target went behind. :class:`TargetBelief` keeps one point: the
target's position g at its last detection, from the detector's box and the odometry alone,

    g = p + r (cos(psi + b), sin(psi + b)),   r = k / sqrt(H_area),   b = -atan(u tan(fov / 2)),

with the robot's odometry pose (p, psi), the box's horizontal offset u in [-1, 1]
(:func:`~cstwm_torchrl.planning.objective.box_offset`) and the range constant k
(:data:`~cstwm_torchrl.planning.objective.RANGE_CONSTANT`); with a feet weight w (:func:`target_range`), r is
(1 - w) of that plus w of the range at which the box's bottom edge meets the floor, where the edge is in the
image. While the target is detected, the objective's
range term holds the imagined poses at the following distance from g and facing it; while it stays undetected
for at most ``memory`` steps, the pursuit term draws them toward g instead; a detection updates g. With a
gate (``gate_speed``), a detection farther from g than the target can have walked since it was last seen,
plus the range estimate's error, is taken for another person (a distractor the detector reports instead) and
counts as no detection, so the terms keep to the target's last point. With a velocity window
(``velocity_window``), the belief also fits the target's velocity v to its accepted points of the last
``velocity_window`` steps (least squares over time), and the imagined steps move g along it,
g_{t+k} = g + k dt v (:class:`TargetMotion`): the range term then holds the imagined poses at the following
distance from where the walking target will be, not from where it was (a constant-velocity target model, the
feed-forward the expert gets from the target's true speed). v is reported while the target is detected; a
hidden target's point stays where it was seen, or, with a coast (``coast``), keeps moving along the last
fitted v for that many steps, g <- g + dt v (and v is reported while it does), so the pursuit term chases
where a target that walked on out of sight would be rather than the corner it went round. No map, depth or privileged
value is read: a point seen from the robot had a free line of sight at that moment.
:class:`BlockedMotionMemory` keeps the half-planes that blocked the robot's recent moves, and
:class:`SeenObstacleMemory` the obstacle points a free-space head read in the recent views, and
:class:`SeenViewMemory` the recent views themselves (where the robot stood, looked, and how far each image
column was free): the space it has seen free.

Example:
    >>> belief = TargetBelief(RobotConfig(), memory=30)
    >>> belief(evidence, box, pose)   # [*B, 2], [*B, 4], [*B, 3] -> target_belief [*B, 6]
    >>> # = (g_x, g_y, v_x, v_y, hidden, seen); BELIEF_FIELDS names the entries
"""

from __future__ import annotations

import math

import torch
from torch import nn

from cstwm_envs.robot import RobotConfig, integrate_pose
from cstwm_envs.world import HUMAN_RADIUS
from cstwm_torchrl.data.detectors import is_visible
from cstwm_torchrl.planning.objective import RANGE_CONSTANT, bearing_column, box_offset
from cstwm_torchrl.world_model.latent_head import FREE_SPACE_RAYS

BELIEF_FIELDS = ("g_x", "g_y", "v_x", "v_y", "hidden", "seen")  # target_belief [*B, 6], in this order
MAX_RANGE = 8.0  # m: a tiny box is a far target, not an infinitely far one
# a box's bottom edge below this (a fraction of the image height from its top) may be the frame's, not the feet's
FEET_IN_VIEW = 0.98
# m/s: a velocity fit above it (a merged box's range outlier among the window's points) is scaled down to it.
# The task's people walk at most 1.2 x 0.8 m/s, but the recovery protocols' target jogs (2.0-2.6 m/s) and dashes
# (2.4-3.0 m/s) faster (cstwm_envs.protocols): there the fit under-reads its speed.
MAX_TARGET_SPEED = 1.5
# the gate's allowance for the range estimate's error, relative to the new detection's range: the 97th
# percentile of the estimate's relative error in the calibration (docs/planning.md, "Two memories") was 0.31
GATE_RANGE_ERROR = 0.3
BLOCKED_SLOTS = 4  # half-planes a BlockedMotionMemory keeps at once (blocked_planes [*B, 4, 5])
SEEN_SLOTS = 160   # points a SeenObstacleMemory keeps at the objective's default: 4 s (20 steps) x 8 columns
SEEN_VIEWS = 20    # views a SeenViewMemory keeps at the objective's default: 4 s (20 steps)
VIEW_FIELDS = ("x", "y", "yaw", "active")  # seen_views [*B, V, 4 + R]: these, then the R columns' free distances
SEEN_VIEW_WIDTH = len(VIEW_FIELDS) + FREE_SPACE_RAYS
FREE_SPACE_MEMORIES = ("seen_obstacles", "seen_views")  # the memories that read a free-space head


def detected(evidence: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """Whether a reading (evidence [..., 2], box [..., 4]) is a detection the belief places: visible, with a box
    of some area -> [...] bool."""
    return is_visible(evidence[..., 0]) & (box[..., 0] >= 0) & (evidence[..., 1] > 0)


def check_feet_weight(feet_weight: float) -> None:
    """Raise ``ValueError`` unless the feet weight of :func:`target_range` lies in [0, 1]."""
    if not (isinstance(feet_weight, (int, float)) and 0.0 <= feet_weight <= 1.0):
        raise ValueError(f"feet_weight must lie in [0, 1], got {feet_weight!r}")


def target_range(evidence: torch.Tensor, box: torch.Tensor, robot: RobotConfig = RobotConfig(),
                 feet_weight: float = 0.0, range_constant: float = RANGE_CONSTANT) -> torch.Tensor:
    """The range r (m) of a detected person from the camera's reading: evidence [..., 2] = (H_vis, H_area) and
    box [..., 4] = (x0, y0, x1, y1) in [0, 1] image coordinates -> [...], at most :data:`MAX_RANGE`.

    r_area = k / sqrt(H_area). The feet range reads the box's bottom edge y1 as where the person stands on the
    floor, seen from the camera's height and downward pitch (pinhole, square image): r_feet = camera_height /
    tan(pitch + atan((2 y1 - 1) tan(fov / 2))) + a person's radius (the centre lies that far behind the nearest
    foot). With ``feet_weight`` w, r = (1 - w) r_area + w r_feet where the bottom edge is above
    :data:`FEET_IN_VIEW` (below it the frame may cut the feet off, and r = r_area); w = 0 is r_area exactly.

    Example:
        >>> target_range(torch.tensor([0.9, 0.0625]), torch.tensor([0.45, 0.2, 0.55, 0.8]))   # 0.39 / 0.25
        tensor(1.5600)
    """
    if evidence.shape[-1] != 2 or box.shape[-1] != 4 or evidence.shape[:-1] != box.shape[:-1]:
        raise ValueError(f"target_range needs evidence [..., 2] and box [..., 4] of one batch shape, got "
                         f"{tuple(evidence.shape)} and {tuple(box.shape)}")
    check_feet_weight(feet_weight)
    distance = (range_constant / evidence[..., 1].clamp_min(1e-8).sqrt()).clamp(max=MAX_RANGE)
    if feet_weight == 0:
        return distance
    bottom = box[..., 3]
    below_horizon = torch.atan((2 * bottom - 1) * math.tan(robot.fov / 2)) + robot.camera_pitch
    feet = (robot.camera_height / torch.tan(below_horizon.clamp_min(1e-3)) + HUMAN_RADIUS).clamp(max=MAX_RANGE)
    in_view = (bottom < FEET_IN_VIEW) & (box[..., 0] >= 0)
    return torch.where(in_view, (1 - feet_weight) * distance + feet_weight * feet, distance)


class TargetBelief(nn.Module):
    """The target's last detected position and whether the pursuit term should chase it (module docstring).

    Args:
        robot: the platform (its camera's field of view).
        memory: steps after the last detection for which the belief stays active (>= 1).
        range_constant: k of the range estimate r = k / sqrt(H_area) (m).
        gate_speed: the fastest the target is taken to move (m/s); a detection farther than
            ``gate_speed`` dt (steps since the last accepted one) + :data:`GATE_RANGE_ERROR` r from g is
            another person's while the belief is within its memory. 0: no gate, every detection is the target's.
        velocity_window: W, the steps of accepted points the target's velocity is fitted to (>= 2; 0: no
            fit, v = 0). The fit needs points at half of the W steps or more (else v = 0), and a speed above
            :data:`MAX_TARGET_SPEED` is scaled down to it.
        coast: steps a hidden target's point keeps moving along the velocity last fitted while it was
            detected (0: it stays where it was seen; > 0 needs a velocity window).
        feet_weight: w of the range estimate (:func:`target_range`; 0: k / sqrt(H_area) alone).

    Inputs: ``evidence`` [*B, 2] = (H_vis, H_area) and ``evidence_box`` [*B, 4] of the current view (a
    detector's outputs), ``pose`` [*B, 3] odometry. Output: ``target_belief`` [*B, 6] = (g_x, g_y, v_x, v_y,
    hidden, seen) (:data:`BELIEF_FIELDS`): seen 1 when the target is detected in this view; hidden 1 while it
    is undetected and was detected within ``memory`` steps (g is then the last detection's point moved along
    the coast, or 0 before any detection); v (m/s, odometry frame) the fitted velocity while seen, the last
    one while coasting, else 0. The state is
    per batch element; :meth:`reset` at an episode start (a batch of another size also starts afresh).

    Example:
        >>> belief = TargetBelief(RobotConfig())
        >>> seen = belief(torch.tensor([0.9, 0.0625]), torch.tensor([0.45, 0.2, 0.55, 0.8]), torch.zeros(3))
        >>> seen                                           # 1.56 m ahead, detected now
        tensor([1.5600, 0.0000, 0.0000, 0.0000, 0.0000, 1.0000])
        >>> belief(torch.zeros(2), -torch.ones(4), torch.zeros(3))[4:]   # hidden: chase the last point
        tensor([1., 0.])
    """

    def __init__(self, robot: RobotConfig = RobotConfig(), memory: int = 30, range_constant: float = RANGE_CONSTANT,
                 gate_speed: float = 0.0, velocity_window: int = 0, coast: int = 0, feet_weight: float = 0.0):
        super().__init__()
        if not (isinstance(memory, int) and memory >= 1):
            raise ValueError(f"TargetBelief memory must be an integer >= 1 (steps), got {memory!r}")
        if not (math.isfinite(range_constant) and range_constant > 0):
            raise ValueError(f"TargetBelief range_constant must be > 0 metres, got {range_constant!r}")
        if not (math.isfinite(gate_speed) and gate_speed >= 0):
            raise ValueError(f"TargetBelief gate_speed must be >= 0 m/s (0: no gate), got {gate_speed!r}")
        if not (isinstance(velocity_window, int) and (velocity_window == 0 or velocity_window >= 2)):
            raise ValueError(f"TargetBelief velocity_window must be an integer >= 2 (steps; 0: no velocity), got "
                             f"{velocity_window!r}")
        if not (isinstance(coast, int) and coast >= 0 and (coast == 0 or velocity_window > 0)):
            raise ValueError(f"TargetBelief coast must be an integer >= 0 (steps), and > 0 only with a velocity_window "
                             f"(the velocity it coasts along); got coast={coast!r}, velocity_window={velocity_window!r}")
        check_feet_weight(feet_weight)
        self.robot, self.feet_weight = robot, feet_weight
        self.dt, self.velocity_window, self.coast = robot.dt, velocity_window, coast
        self.tan_half_fov, self.memory, self.range_constant = math.tan(robot.fov / 2), memory, range_constant
        self.gate_step, self.gate_speed = robot.dt * gate_speed, gate_speed
        self.reset()

    @property
    def entry_shape(self) -> tuple[int, ...]:
        """The shape of each ``target_belief`` row it writes, after the batch: (6,)."""
        return (len(BELIEF_FIELDS),)

    def reset(self) -> None:
        """Forget the target (an episode starts)."""
        self.point = None   # [B, 2] g in the odometry frame
        self.unseen = None  # [B] steps since the last detection (memory + 1: none within memory)
        self.track = None   # [B, W, 2] the accepted points of the last W steps, the newest last
        self.tracked = None  # [B, W] whether a point was accepted at that step
        self.velocity = None  # [B, 2] the velocity fitted at the last detection (what a hidden point coasts along)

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
            self.track = pose.new_zeros(b, self.velocity_window, 2)
            self.tracked = torch.zeros(b, self.velocity_window, dtype=torch.bool, device=pose.device)
            self.velocity = pose.new_zeros(b, 2)
        seen = detected(evidence, box)
        distance = target_range(evidence, box, self.robot, self.feet_weight, self.range_constant)
        heading = pose[:, 2] - torch.atan(box_offset(box) * self.tan_half_fov)
        point = pose[:, :2] + distance[:, None] * torch.stack([heading.cos(), heading.sin()], -1)
        if self.gate_speed > 0:  # within memory, a detection beyond the target's reach is another person's
            reach = self.gate_step * (self.unseen + 1) + GATE_RANGE_ERROR * distance
            seen = seen & ((self.unseen > self.memory) | ((point - self.point).norm(dim=-1) <= reach))
        self.unseen = torch.where(seen, torch.zeros_like(self.unseen), (self.unseen + 1).clamp(max=self.memory + 1))
        hidden = (self.unseen >= 1) & (self.unseen <= self.memory)
        coasting = (hidden & (self.unseen <= self.coast))[:, None]
        self.point = torch.where(seen[:, None], point, self.point + torch.where(coasting, self.dt * self.velocity, 0.0))
        if self.velocity_window:
            self.velocity = torch.where(seen[:, None], self._fit_velocity(point, seen), self.velocity)
        velocity = torch.where(seen[:, None] | coasting, self.velocity, 0.0)
        belief = torch.cat([self.point, velocity, hidden[:, None].to(pose.dtype), seen[:, None].to(pose.dtype)], -1)
        return belief.reshape(*batch, len(BELIEF_FIELDS))

    def _fit_velocity(self, point: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
        """Push this step's accepted points [B, 2] into the window and fit v [B, 2] (m/s) to it."""
        self.track = torch.cat([self.track[:, 1:], torch.where(seen[:, None], point, 0.0)[:, None]], 1)
        self.tracked = torch.cat([self.tracked[:, 1:], seen[:, None]], 1)
        weight = self.tracked.to(point.dtype)
        count = weight.sum(1, keepdim=True)
        time = torch.arange(self.velocity_window, dtype=point.dtype, device=point.device) * self.dt
        centred = (time - (weight * time).sum(1, keepdim=True) / count.clamp_min(1)) * weight   # [B, W]
        mean = (weight[..., None] * self.track).sum(1) / count.clamp_min(1)
        spread = (centred * centred).sum(1, keepdim=True).clamp_min(1e-12)   # 0 below two distinct times
        slope = (centred[..., None] * (self.track - mean[:, None])).sum(1) / spread
        speed = slope.norm(dim=-1, keepdim=True)
        slope = slope * (MAX_TARGET_SPEED / speed.clamp_min(MAX_TARGET_SPEED))
        enough = seen[:, None] & (2 * count >= self.velocity_window)
        return torch.where(enough, slope, 0.0)


class TargetMotion(nn.Module):
    """The target belief's step in imagination: g moves with its velocity, g <- g + k dt v.

    Args:
        robot: the platform (its control period dt).

    Input: ``target_belief`` [*B, 6] (:data:`BELIEF_FIELDS`), and optionally the steps k ahead (a number, or a
    tensor that broadcasts against [*B]; default 1). Output: the belief k steps later [*B, 6] (v, hidden and seen
    unchanged). With v = 0 (no velocity window) the belief is returned as it was, to the bit.

    Example:
        >>> motion = TargetMotion(RobotConfig())   # dt = 0.2 s
        >>> motion(torch.tensor([2.0, 0.0, 1.0, 0.0, 0.0, 1.0]))[:2]
        tensor([2.2000, 0.0000])
    """

    def __init__(self, robot: RobotConfig = RobotConfig()):
        super().__init__()
        self.dt = robot.dt

    def forward(self, target_belief: torch.Tensor, steps: float | torch.Tensor = 1) -> torch.Tensor:
        if target_belief.shape[-1] != len(BELIEF_FIELDS):
            raise ValueError(f"target_belief must be [..., {len(BELIEF_FIELDS)}] = {BELIEF_FIELDS}, got "
                             f"{tuple(target_belief.shape)}")
        steps = torch.as_tensor(steps, dtype=target_belief.dtype, device=target_belief.device)
        point = target_belief[..., :2] + (steps * self.dt)[..., None] * target_belief[..., 2:4]
        return torch.cat([point, target_belief[..., 2:]], -1)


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

    def __init__(self, robot: RobotConfig = RobotConfig(), memory: int = 25, slots: int = BLOCKED_SLOTS,
                 tolerance: float = 0.01):
        super().__init__()
        for name, value in (("memory", memory), ("slots", slots)):
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"BlockedMotionMemory {name} must be an integer >= 1, got {value!r}")
        if not (math.isfinite(tolerance) and tolerance > 0):
            raise ValueError(f"BlockedMotionMemory tolerance must be > 0 metres, got {tolerance!r}")
        self.dt, self.memory, self.slots, self.tolerance = robot.dt, memory, slots, tolerance
        self.reset()

    @property
    def entry_shape(self) -> tuple[int, ...]:
        """The shape of the ``blocked_planes`` entry it writes, after the batch: (slots, 5)."""
        return (self.slots, 5)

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


def read_free_space(memory: nn.Module, latent: torch.Tensor, pose: torch.Tensor):
    """A free-space memory's reading of the current views: the batch shape *B, the poses [B, 3] (float32) and
    ``memory.head``'s distances [B, R], for ``latent`` [*B, C, h, w] and ``pose`` [*B, 3]."""
    if pose.shape[-1] != 3 or latent.ndim != pose.ndim + 2 or latent.shape[:-3] != pose.shape[:-1]:
        raise ValueError(f"{type(memory).__name__} needs latent [*B, C, h, w] and pose [*B, 3] with one batch shape, "
                         f"got {tuple(latent.shape)} and {tuple(pose.shape)}")
    flat = pose.reshape(-1, 3).float()
    return pose.shape[:-1], flat, memory.head(latent.reshape(-1, *latent.shape[-3:])).to(flat)


class SeenObstacleMemory(nn.Module):
    """Where the camera saw obstacles: the points of the objective's seen-obstacle term.

    The camera sees only ahead (90 degrees), so a wall beside or behind the robot is one it saw a few steps
    ago. Each call reads the free space of the current real view with a
    :class:`~cstwm_torchrl.world_model.latent_head.FreeSpaceHead` (per image column k, the distance d_k to the
    first obstacle along its bearing b_k) and, for each column with d_k < ``keep_range``, remembers the point
    s_k = p + d_k (cos(psi + b_k), sin(psi + b_k)) in the odometry frame (pose (p, psi)). A column read at
    ``keep_range`` or farther holds no obstacle near enough to matter and adds nothing. The newest ``slots``
    points are kept (by default every column of the last ``memory`` steps), each for ``memory`` steps. Nothing privileged is read: the latent of the robot's own view
    and its odometry.

    With ``people`` (a :class:`SeenPeopleMemory`), its points, the people the views showed but the followed
    target, are appended after this memory's own, and each call reads the target's box too. People move, so
    that memory keeps its points for fewer steps (a point left where a person walked on marks space that is
    free by now).

    Args:
        head: the free-space head (its ``rays`` columns and ``max_range``).
        robot: the platform (its camera's field of view).
        memory: steps a point is kept (>= 1).
        slots: points kept at once (>= the head's rays), the newest first (default: ``memory`` x rays).
        keep_range: metres (> 0, at most the head's ``max_range``; default 0.9 of it).
        people: a :class:`SeenPeopleMemory` whose points are appended (default: none).

    Inputs: ``latent`` [*B, C, h, w] of the current view and ``pose`` [*B, 3] odometry; with ``people``, also
    ``target_box`` [*B, 4], the detector's box of the target (``evidence_box``).
    Output: ``seen_obstacles`` [*B, K, 3] = (s_x, s_y, active), K = ``slots`` plus the people memory's K.
    :meth:`reset` at an episode start.

    Example:
        >>> memory = SeenObstacleMemory(FreeSpaceHead(), RobotConfig(), memory=20)
        >>> memory(latent, torch.zeros(3)).shape          # [C, h, w], [3] -> [SEEN_SLOTS, 3]
        torch.Size([160, 3])
        >>> people = SeenPeopleMemory(FreeSpaceHead(FreeSpaceHeadConfig(label="people_space")), memory=5)
        >>> memory = SeenObstacleMemory(FreeSpaceHead(), memory=20, people=people)
        >>> memory(latent, torch.zeros(3), torch.full((4,), -1.0)).shape   # no target detected
        torch.Size([200, 3])
    """

    def __init__(self, head: nn.Module, robot: RobotConfig = RobotConfig(), memory: int = 20,
                 slots: int | None = None, keep_range: float | None = None,
                 people: "SeenPeopleMemory | None" = None):
        super().__init__()
        if people is not None and not isinstance(people, SeenPeopleMemory):
            raise TypeError(f"people must be a SeenPeopleMemory, got {type(people).__name__}")
        self.people = people
        rays, max_range = head.config.rays, head.config.max_range
        keep_range = 0.9 * max_range if keep_range is None else keep_range
        slots = memory * rays if slots is None else slots
        if not (isinstance(memory, int) and memory >= 1) or not (isinstance(slots, int) and slots >= rays):
            raise ValueError(f"SeenObstacleMemory needs memory >= 1 and slots >= the head's {rays} rays (ints), got "
                             f"{memory!r} and {slots!r}")
        if not 0 < keep_range <= max_range:
            raise ValueError(f"SeenObstacleMemory keep_range must lie in (0, {max_range}] m, got {keep_range!r}")
        self.head, self.memory, self.slots, self.keep_range = head, memory, slots, keep_range
        self.register_buffer("bearings", torch.as_tensor(robot.column_bearings(rays), dtype=torch.float32),
                             persistent=False)
        self.reset()

    @property
    def entry_shape(self) -> tuple[int, ...]:
        """The shape of the ``seen_obstacles`` entry it writes, after the batch: (K, 3), K = ``slots`` plus the
        people memory's."""
        return (self.slots + (0 if self.people is None else self.people.slots), 3)

    def reset(self) -> None:
        """Forget every point (an episode starts)."""
        self.points = None  # [B, slots, 2]
        self.ages = None    # [B, slots] steps since each was seen (memory + 1: empty or beyond keep_range)
        if self.people is not None:
            self.people.reset()

    @torch.no_grad()
    def forward(self, latent: torch.Tensor, pose: torch.Tensor, target_box: torch.Tensor | None = None) -> torch.Tensor:
        if (target_box is not None) != (self.people is not None):
            raise ValueError("a SeenObstacleMemory with a people memory reads the target's box (target_box [*B, 4]) "
                             "and one without reads none")
        batch, flat, distance = read_free_space(self, latent, pose)
        # the people memory reads this view's free space: a person point is seen past only along a free ray
        people = None if self.people is None else self.people(latent, pose, target_box, distance.reshape(*batch, -1))
        seen = self._remember(flat, distance, distance < self.keep_range).reshape(*batch, self.slots, 3)
        return seen if people is None else torch.cat([seen, people.to(seen)], -2)

    def _remember(self, pose: torch.Tensor, distance: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        """Add the points of the columns ``keep`` [B, R] of a reading ``distance`` [B, R] from poses [B, 3];
        returns every slot [B, slots, 3]."""
        b, rays = distance.shape
        if self.points is None or self.points.shape[0] != b or self.points.device != pose.device:
            self.points = pose.new_zeros(b, self.slots, 2)
            self.ages = torch.full((b, self.slots), self.memory + 1, dtype=torch.long, device=pose.device)
        heading = pose[:, 2:3] + self.bearings.to(pose)
        seen = pose[:, None, :2] + distance[..., None] * torch.stack([heading.cos(), heading.sin()], -1)
        age = torch.where(keep, 0, self.memory + 1)
        self.points = torch.cat([seen, self.points[:, :-rays]], 1)
        self.ages = torch.cat([age, (self.ages[:, :-rays] + 1).clamp(max=self.memory + 1)], 1)
        active = (self.ages <= self.memory).to(pose.dtype)
        return torch.cat([self.points, active[..., None]], -1)


class SeenPeopleMemory(SeenObstacleMemory):
    """Where the camera saw people: the person points of the seen-obstacle term, but the followed target's.

    A :class:`SeenObstacleMemory` over a people-space head (``FreeSpaceHead`` with ``label="people_space"``:
    per image column, the distance to the first person), whose call also reads the detector's box of the
    target (``evidence_box``): the columns that box covers add no point, since the robot must be free to close
    on the person it follows (a point left where the target stood would sit on its path). Another person in
    those columns is missed with it.

    With ``clear_margin`` > 0, a later view that looks past a remembered point forgets it: the point lies in
    the camera's field of view, the view's free space (the seen-obstacle memory's reading, ``free_distance``)
    is clear up to it, and the column it falls in reads the first person more than ``clear_margin`` farther
    than the point (or nobody). A person who stands still stays remembered for the whole ``memory`` once out
    of view (people wait when the robot is in their way), and one who walked on from where the camera looks
    leaves no point behind, so the memory can be long.

    Args:
        head, robot, memory, slots, keep_range: as :class:`SeenObstacleMemory`'s.
        clear_margin: metres (>= 0; 0: points are kept for ``memory`` steps whatever the later views show).

    Inputs: ``latent`` [*B, C, h, w], ``pose`` [*B, 3] and ``target_box`` [*B, 4] = (x0, y0, x1, y1) in [0, 1]
    image coordinates (-1 rows: no target detected); with ``clear_margin`` > 0 also ``free_distance`` [*B, R],
    the free-space head's distances of the same view. Output: [*B, slots, 3] = (s_x, s_y, active).

    Example:
        >>> people = SeenPeopleMemory(FreeSpaceHead(FreeSpaceHeadConfig(label="people_space")), memory=20,
        ...                           clear_margin=0.3)
        >>> people(latent, torch.zeros(3), torch.full((4,), -1.0), torch.full((8,), 3.0)).shape
        torch.Size([160, 3])
    """

    def __init__(self, head: nn.Module, robot: RobotConfig = RobotConfig(), memory: int = 5,
                 slots: int | None = None, keep_range: float | None = None, clear_margin: float = 0.0):
        super().__init__(head, robot, memory, slots, keep_range)
        if not (math.isfinite(clear_margin) and clear_margin >= 0):
            raise ValueError(f"SeenPeopleMemory clear_margin must be a finite number of metres >= 0, got "
                             f"{clear_margin!r}")
        self.clear_margin, self.half_fov = clear_margin, robot.fov / 2

    @torch.no_grad()
    def forward(self, latent: torch.Tensor, pose: torch.Tensor, target_box: torch.Tensor,
                free_distance: torch.Tensor | None = None) -> torch.Tensor:
        batch, flat, distance = read_free_space(self, latent, pose)
        b, rays = distance.shape
        if target_box.shape[-1] != 4 or target_box.shape[:-1] != pose.shape[:-1]:
            raise ValueError(f"SeenPeopleMemory needs target_box [*B, 4] with pose's batch shape "
                             f"{tuple(pose.shape[:-1])}, got {tuple(target_box.shape)}")
        if self.clear_margin > 0:
            if free_distance is None or free_distance.shape != (*batch, rays):
                raise ValueError(f"a SeenPeopleMemory with clear_margin > 0 reads the view's free space "
                                 f"(free_distance [*B, {rays}] with pose's batch shape {tuple(batch)}), got "
                                 f"{None if free_distance is None else tuple(free_distance.shape)}")
            self._forget_seen_past(flat, distance, free_distance.reshape(b, rays).to(flat))
        box = target_box.reshape(b, 4).to(flat)
        left = torch.arange(rays, device=flat.device, dtype=flat.dtype) / rays  # column k spans [k, k + 1] / R
        covered = (box[:, :1] >= 0) & (box[:, 2:3] > left) & (box[:, :1] < left + 1 / rays)
        return self._remember(flat, distance, (distance < self.keep_range) & ~covered).reshape(*batch, self.slots, 3)

    def _forget_seen_past(self, pose: torch.Tensor, people: torch.Tensor, free: torch.Tensor) -> None:
        """Age out the remembered points that this view [B, R] (people's and free space's distances, from
        poses [B, 3]) looks past."""
        if self.points is None or self.points.shape[0] != pose.shape[0] or self.points.device != pose.device:
            return  # nothing remembered yet (or another batch: _remember starts afresh)
        rays = people.shape[1]
        offset = self.points - pose[:, None, :2]
        reach = offset.norm(dim=-1)
        bearing = torch.remainder(torch.atan2(offset[..., 1], offset[..., 0]) - pose[:, 2:3] + math.pi,
                                  2 * math.pi) - math.pi
        column = bearing_column(bearing, 2 * self.half_fov, rays)
        past = ((bearing.abs() <= self.half_fov) & (free.gather(1, column) > reach)
                & (people.gather(1, column) > reach + self.clear_margin))
        self.ages = torch.where(past, self.memory + 1, self.ages)


class SeenViewMemory(nn.Module):
    """The space the robot has seen free: its recent views, for the objective's unseen-space term.

    A contact the camera could not warn of is one with space the robot never looked at: it backs or strafes
    out of its 90 degrees. Each call reads the free space of the current real view with a
    :class:`~cstwm_torchrl.world_model.latent_head.FreeSpaceHead` (per image column k, the distance d_k to the
    first obstacle along its bearing, capped at the head's ``max_range``) and keeps the view: the pose
    (p, psi) it was taken from, in the odometry frame, and the d_k. The space seen free is the union of the
    kept views' wedges (column k free out to d_k) and the poses the robot stood at. The newest ``memory``
    views are kept, each for ``memory`` steps; nothing privileged is read.

    Args:
        head: the free-space head (its ``rays`` columns).
        memory: steps a view is kept (>= 1); the ``seen_views`` entry has this many rows.

    Inputs: ``latent`` [*B, C, h, w] of the current view and ``pose`` [*B, 3] odometry.
    Output: ``seen_views`` [*B, memory, 4 + rays] = (x, y, yaw, active, d_1 .. d_rays), the newest first
    (:data:`VIEW_FIELDS`). :meth:`reset` at an episode start.

    Example:
        >>> memory = SeenViewMemory(FreeSpaceHead(), memory=20)
        >>> memory(latent, torch.zeros(3)).shape          # [C, h, w], [3] -> [SEEN_VIEWS, SEEN_VIEW_WIDTH]
        torch.Size([20, 12])
    """

    def __init__(self, head: nn.Module, memory: int = SEEN_VIEWS):
        super().__init__()
        if not (isinstance(memory, int) and memory >= 1):
            raise ValueError(f"SeenViewMemory needs memory >= 1 (an int), got {memory!r}")
        self.head, self.memory = head, memory
        self.reset()

    @property
    def entry_shape(self) -> tuple[int, ...]:
        """The shape of the ``seen_views`` entry it writes, after the batch: (memory, 4 + rays)."""
        return (self.memory, len(VIEW_FIELDS) + self.head.config.rays)

    def reset(self) -> None:
        """Forget every view (an episode starts)."""
        self.views = None  # [B, memory, 4 + rays]

    @torch.no_grad()
    def forward(self, latent: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        batch, pose, distance = read_free_space(self, latent, pose)
        view = torch.cat([pose, torch.ones_like(pose[:, :1]), distance], -1)
        if self.views is None or self.views.shape[0] != view.shape[0] or self.views.device != pose.device:
            self.views = view.new_zeros(view.shape[0], self.memory, view.shape[1])  # active 0: empty rows
        self.views = torch.cat([view[:, None], self.views[:, :-1]], 1)
        return self.views.reshape(*batch, self.memory, view.shape[1])

