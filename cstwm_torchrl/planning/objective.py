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

Seven terms beyond the paper, each zero unless its weight is set (none is in the ``paper``
objective, :data:`OBJECTIVES`), and the unseen-space term below:

    - lambda_clr max(0, d_margin - c_{t+1}) / d_margin        (clearance)
    - beta_ctr H_vis |u_{t+1}|                                 (centring)
    - beta_pur a [e_{t+1} + 1[e_{t+1} > 0] (1 - cos phi_{t+1}) / 2]   (pursuit)
    - beta_rng s [| |p_{t+1} - g| - r* | + (1 - cos phi_{t+1}) / 2]    (range)
    - lambda_blk sum_j a_j 1[|p_{t+1} - q_j| < R] max(0, n_j . (p_{t+1} - q_j) + m) / m   (blocked motion)
    - lambda_seen max(0, m_s - (min_k |p_{t+1} - s_k| - rho)) / m_s                     (seen obstacles)
    - lambda_blind |v_t - P_view(v_t)| / v_max                                           (blind motion)

c_{t+1} is the robot disc's clearance (m) in the next state, its signed distance to the nearest
obstacle or person (:meth:`cstwm_envs.world.PlanarWorld.clearance`): the term is lambda_clr at a
touch and falls linearly to zero at d_margin. A simulator planner reads it from the scene (its
privileged ceiling), a world-model planner from a clearance head on the imagined state. u_{t+1} in
[-1, 1] is the horizontal offset of the target's box centre from the image centre (:func:`box_offset`;
0 without a box): a target drifting to an image edge costs up to beta_ctr, so candidates that turn
toward it win before it leaves the view. The pursuit term chases where the target was last seen: g, a point
in the odometry frame, and a = 1 while the target has been undetected for at most ``pursuit_memory`` seconds
(``target_belief`` = (g_x, g_y, v_x, v_y, a, s), kept by :class:`~cstwm_torchrl.planning.belief.TargetBelief`
from the detections and the odometry; g moves with the fitted velocity v over the imagined steps, and stays
where it is with none, ``belief_velocity_window``; while the target is hidden, g stays at its last point, or
coasts along the last v for ``belief_coast`` seconds). e_{t+1} = max(0, |p_{t+1} - g| - d_stop) is the
imagined pose's distance (m) beyond a stand-off d_stop, and phi_{t+1} the angle between its heading and the
direction to g. The range term is the scale term's geometric twin, read from the imagined pose instead of the
imagined view: while the target is detected at the start (s = 1), it costs the imagined pose's distance from g
off r* = k / alpha (:data:`RANGE_CONSTANT`), the distance at which the target's apparent scale is alpha, plus
facing away from g; a weak world model that imagines no change of scale or bearing still ranks candidates
by it. With a slack ``range_slack`` (m), a pose up to that much nearer than r* costs no distance: the robot
holds r* while the target walks away but backs off (blind: the camera looks at the target) only once the target
comes nearer than r* - slack. The blocked-motion term keeps the imagined poses out of the half-planes n_j . (p - q_j) > 0
where the robot's recent moves were cut (``blocked_planes``, rows (q_j, n_j, a_j) kept by
:class:`~cstwm_torchrl.planning.belief.BlockedMotionMemory` from the odometry and the executed commands): a pose at
the contact point costs lambda_blk, one m = ``blocked_margin`` back from it nothing, and only within R =
:data:`BLOCKED_RADIUS` of q_j (a half-plane is a wall only near where it was met). The seen-obstacle term keeps
them clear of the obstacles the camera saw in the last ``seen_memory`` seconds, also once they are beside or
behind the robot: the points s_k (``seen_obstacles``, rows (s_x, s_y, active) kept by
:class:`~cstwm_torchrl.planning.belief.SeenObstacleMemory` from a free-space head's readings of the real views
and the odometry); a pose whose disc (radius rho) touches the nearest one costs lambda_seen, one m_s =
``seen_margin`` clear of it nothing. The unseen-space term keeps them in the space the robot has seen free:
the union, over the views of the last ``seen_memory`` seconds (``seen_views``, rows (p_v, psi_v, active,
d_1 .. d_R) kept by :class:`~cstwm_torchrl.planning.belief.SeenViewMemory`), of the poses p_v the robot stood
at and the wedges the camera saw, image column k free out to d_k. A pose p at range r and bearing beta from
view v lies e_v = r sin(min(o, pi / 2)) + max(0, r cos(min(o, pi / 2)) - (d_k - rho)) outside the view's wedge
(o = max(0, |beta| - fov / 2) the angle beyond the camera's edge, k the column at beta clamped into the
view), and r from p_v; e = min_v min(r, e_v), and the pose costs lambda_u min(1, e / m_u)
(``unseen_weight``, ``unseen_margin``): backing or strafing into space no recent view showed costs, moving
within it does not. The blind-motion term needs no memory: v_t = (v_x, v_y) is the commanded translation
in the robot's frame and P_view its projection onto the cone the camera sees (|bearing| <= fov / 2), so a
move ahead within the view costs nothing, a strafe at 90 degrees |v_t| sin(45 deg) and a move back |v_t|
(each over v_max, times lambda_blind): the robot moves where it looks unless the rest of the objective pays
for the move. The reward module's
:attr:`TrackingReward.in_keys` name the
state entries an objective reads, so a world model that cannot supply one is refused up front.

Example:
    >>> from cstwm_envs.robot import RobotConfig
    >>> reward = TrackingReward(RewardConfig(), RobotConfig())
    >>> r = reward(evidence, action, prev_action, displacement)   # [N, 2], [N, 3], [N, 3], [N] -> [N, 1]
    >>> TrackingReward(RewardConfig.parse("tracking,clearance_weight=2"), RobotConfig()).in_keys
    ['evidence', 'action', 'prev_action', 'displacement', 'clearance', 'target_offset']
    >>> RewardConfig.parse("tracking,range_weight=1,blocked_weight=1").inputs[-3:]
    ('pose', 'target_belief', 'blocked_planes')
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch
from torch import nn

from cstwm_envs.robot import RobotConfig
from cstwm_torchrl.options import parse_preset

# alpha for this project's task (64 px, 90 degree FOV): the median sqrt(H_area) of a visible
# target at 1.5-2 m in the val data sets is 0.225 (0.293 at 1-1.5 m); the paper's 0.5 would
# mean about 0.7 m here, inside the 1 m minimum of the following range.
TASK_TARGET_SCALE = 0.25
# k of r = k / sqrt(H_area) for the shipped RGB detector at 64 px: the median of distance * sqrt(H_area)
# over 769 detections of 8 val expert episodes (both families) was 0.393 (0.39-0.43 from 0.5 m to 3 m;
# the estimate's median relative error 7%). The measurement: docs/planning.md, "Two memories".
RANGE_CONSTANT = 0.39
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
        clearance_weight: lambda_clr, the clearance term at a touch (beyond the paper; 0: off).
        clearance_margin: d_margin in metres, the clearance from which the term is zero.
        centring_weight: beta_ctr, the centring term for a visible target at an image edge
            (beyond the paper; 0: off).
        pursuit_weight: beta_pur, the pursuit term per metre beyond the stand-off (and for facing away
            from the last-seen point) while the target is hidden (beyond the paper; 0: off).
        pursuit_stop: d_stop in metres, the distance from the last-seen point within which the term is zero.
        pursuit_memory: seconds after the last detection for which the pursuit term chases it (> 0).
        range_weight: beta_rng, the range term per metre off r* = k / alpha from the target's detected
            position (and for facing away from it) while the target is detected (beyond the paper; 0: off).
        range_slack: metres nearer than r* at which the range term's distance cost still is zero: it costs
            d - r* beyond r* and (r* - slack) - d nearer than r* - slack (0: |d - r*|; < r*).
        belief_gate_speed: the fastest the target is taken to move (m/s) by the target belief's gate: a
            detection beyond its reach from g is another person's (:class:`~cstwm_torchrl.planning.belief.TargetBelief`;
            0: no gate). Read by the pursuit and range terms' belief.
        belief_velocity_window: seconds of detections the target belief fits the target's velocity to; the
            imagined steps then move g along it (:class:`~cstwm_torchrl.planning.belief.TargetMotion`; 0: a
            target that stays where it was seen over the horizon). Read by the pursuit and range terms' belief.
        belief_coast: seconds a hidden target's last-seen point keeps moving along the velocity fitted while it
            was detected, so the pursuit term chases where it would have walked on to (0: it stays where it
            was seen; > 0 needs ``belief_velocity_window``). Read by the pursuit term's belief.
        range_feet_weight: w in [0, 1], the share of the target belief's range estimate that reads the
            detection box's bottom edge on the floor (:func:`~cstwm_torchrl.planning.belief.target_range`; 0:
            k / sqrt(H_area) alone). Read by the pursuit and range terms' belief.
        blocked_weight: lambda_blk, the blocked-motion term for an imagined pose at a remembered contact
            (beyond the paper; 0: off).
        blocked_margin: m in metres, how far back from a remembered contact the term is zero (> 0).
        blocked_memory: seconds a cut move is remembered (> 0).
        seen_weight: lambda_seen, the seen-obstacle term for an imagined pose whose disc touches an obstacle
            point seen in the last ``seen_memory`` seconds (beyond the paper; 0: off). Needs a free-space head.
        seen_margin: m_s in metres, the clearance from the nearest seen point at which the term is zero (> 0).
        seen_memory: seconds a seen obstacle point (and a view, for the unseen-space term) is remembered (> 0).
        unseen_weight: lambda_u, the unseen-space term for an imagined pose m_u or farther outside the space
            the views of the last ``seen_memory`` seconds saw free (beyond the paper; 0: off). Needs a
            free-space head.
        unseen_margin: m_u in metres, how far outside the seen free space the term reaches lambda_u (> 0).
        blind_weight: lambda_blind, the blind-motion term for the part of a commanded translation outside the
            camera's field of view (its distance to the view cone, over v_max; beyond the paper; 0: off).
        people_memory: seconds a person point of the seen-obstacle term is remembered: the points where a
            people-space head read a person on the real views (beyond the paper; 0: people are not read; > 0
            needs ``seen_weight`` > 0 and a people-space head). People move, so without ``people_clear_margin`` it
            is shorter than ``seen_memory``.
        people_clear_margin: metres by which a later view must read the first person (or nobody) beyond a
            remembered person point, along a free ray in its field of view, for the point to be forgotten before
            ``people_memory`` ends (:class:`~cstwm_torchrl.planning.belief.SeenPeopleMemory`; beyond the paper;
            0: off, points are kept for ``people_memory``; > 0 needs ``people_memory`` > 0).

    Example:
        >>> RewardConfig.preset("paper").clearance_weight
        0.0
        >>> RewardConfig.preset("tracking").inputs
        ('evidence', 'action', 'prev_action', 'displacement', 'target_offset')
    """

    vis_weight: float = 1.0
    scale_weight: float = 1.0
    target_scale: float = 0.5
    invalid_action_penalty: float = 1.0
    unsafe_state_penalty: float = 1.0
    safety_margin: float = 0.20
    clearance_weight: float = 0.0
    clearance_margin: float = 0.30
    centring_weight: float = 0.0
    pursuit_weight: float = 0.0
    pursuit_stop: float = 0.5
    pursuit_memory: float = 6.0
    range_weight: float = 0.0
    belief_gate_speed: float = 0.0
    belief_velocity_window: float = 0.0
    belief_coast: float = 0.0
    blocked_weight: float = 0.0
    blocked_margin: float = 0.1
    blocked_memory: float = 5.0
    seen_weight: float = 0.0
    seen_margin: float = 0.15
    seen_memory: float = 4.0
    unseen_weight: float = 0.0
    unseen_margin: float = 0.3
    people_memory: float = 0.0
    blind_weight: float = 0.0
    people_clear_margin: float = 0.0
    range_slack: float = 0.0
    range_feet_weight: float = 0.0

    def __post_init__(self):
        for name, value in asdict(self).items():
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                    and value >= 0):
                raise ValueError(f"RewardConfig.{name} must be a finite number >= 0, got {value!r}")
        if not self.target_scale <= 1:
            raise ValueError(f"RewardConfig.target_scale (alpha, a sqrt area fraction) must lie in [0, 1], "
                             f"got {self.target_scale!r}")
        if not self.clearance_margin > 0:
            raise ValueError(f"RewardConfig.clearance_margin must be > 0 metres, got {self.clearance_margin!r}")
        if not self.range_feet_weight <= 1:
            raise ValueError(f"RewardConfig.range_feet_weight is a share of the range estimate in [0, 1], got "
                             f"{self.range_feet_weight!r}")
        for name in ("belief_gate_speed", "belief_velocity_window", "range_feet_weight"):
            if getattr(self, name) > 0 and self.pursuit_weight == self.range_weight == 0:
                raise ValueError(f"RewardConfig.{name} sets the target belief of the pursuit and range terms; turn "
                                 f"one of them on (pursuit_weight, range_weight) or leave it at 0")
        if self.belief_coast > 0 and (self.pursuit_weight == 0 or self.belief_velocity_window == 0):
            raise ValueError("RewardConfig.belief_coast moves a hidden target's point, which the pursuit term chases, "
                             "along its fitted velocity; it needs pursuit_weight > 0 and belief_velocity_window > 0 (the "
                             "seconds the velocity is fitted to), or leave it at 0")
        if self.people_memory > 0 and self.seen_weight == 0:
            raise ValueError("RewardConfig.people_memory adds the people a people-space head sees to the seen-obstacle "
                             "term's points; it needs seen_weight > 0, or leave it at 0")
        if self.people_clear_margin > 0 and self.people_memory == 0:
            raise ValueError("RewardConfig.people_clear_margin forgets the person points a later view looks past; it "
                             "needs people_memory > 0 (the seconds they are kept), or leave it at 0")
        if self.range_weight > 0 and not self.target_scale > 0:
            raise ValueError("RewardConfig.range_weight needs target_scale > 0 (r* = k / alpha), got 0")
        if self.range_slack > 0 and not (self.range_weight > 0 and self.range_slack < RANGE_CONSTANT / self.target_scale):
            raise ValueError(f"RewardConfig.range_slack is a band of the range term nearer than r* = k / alpha; it needs "
                             f"range_weight > 0 and must be < r* (here {RANGE_CONSTANT / max(self.target_scale, 1e-9):.2f} "
                             f"m), got {self.range_slack!r}")
        for name in ("pursuit_memory", "blocked_memory", "blocked_margin", "seen_margin", "seen_memory",
                     "unseen_margin"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RewardConfig.{name} must be > 0, got {getattr(self, name)!r}")

    @classmethod
    def preset(cls, name: str, **overrides) -> "RewardConfig":
        """The named objective (:data:`OBJECTIVES`), optionally with fields replaced."""
        if name not in OBJECTIVES:
            raise ValueError(f"unknown objective {name!r}; choose one of {sorted(OBJECTIVES)}")
        return replace(OBJECTIVES[name], **overrides)

    @classmethod
    def parse(cls, text: str) -> "RewardConfig":
        """The objective written ``NAME[,FIELD=VALUE...]``: a preset with fields replaced (a benchmark
        method's ``:objective``, e.g. ``tracking,centring_weight=0``; the val sweeps' settings)."""
        name, overrides = parse_preset(text, cls, float, "objective")
        return cls.preset(name, **overrides)

    @property
    def inputs(self) -> tuple[str, ...]:
        """The state entries this objective reads: the paper's four, then those of the terms that are on
        (``clearance``, ``target_offset``, the imagined ``pose``, ``target_belief``, ``blocked_planes``,
        ``seen_obstacles``, ``seen_views``)."""
        on = {"clearance": self.clearance_weight > 0, "target_offset": self.centring_weight > 0,
              "pose": self.pursuit_weight > 0 or self.range_weight > 0 or self.blocked_weight > 0
              or self.seen_weight > 0 or self.unseen_weight > 0,
              "target_belief": self.pursuit_weight > 0 or self.range_weight > 0,
              "blocked_planes": self.blocked_weight > 0, "seen_obstacles": self.seen_weight > 0,
              "seen_views": self.unseen_weight > 0}
        return REWARD_INPUTS + tuple(key for key in TERM_INPUTS if on[key])

    @staticmethod
    def memory_steps(seconds: float, robot: RobotConfig) -> int:
        """A memory's ``seconds`` (``pursuit_memory``, ``blocked_memory``, ``seen_memory``,
        ``belief_velocity_window``, ``belief_coast``) in control steps of ``robot`` (>= 1)."""
        return max(1, round(seconds / robot.dt))

    @staticmethod
    def optional_steps(seconds: float, robot: RobotConfig) -> int:
        """A setting that is off at 0 (``belief_velocity_window``, ``belief_coast``, ``people_memory``) in control
        steps of ``robot``: 0 stays 0 (off), any other value is :meth:`memory_steps`'."""
        return RewardConfig.memory_steps(seconds, robot) if seconds > 0 else 0

    def to_dict(self) -> dict:
        return asdict(self)

    def digest_dict(self) -> dict:
        """The settings that identify this objective's behaviour (what a record's objective digest covers):
        every field, less the fields added after records existed (:data:`LATER_TERMS`) while they are off
        (0), so that every earlier objective keeps its digest; a companion another term that is on reads stays."""
        settings = self.to_dict()
        read = {name for field, companions in LATER_TERMS.items() if settings[field] != 0 for name in companions}
        for field, companions in LATER_TERMS.items():
            if settings[field] == 0:
                for name in (field, *companions):
                    if name not in read:
                        settings.pop(name, None)
        return settings


REWARD_INPUTS = ("evidence", "action", "prev_action", "displacement")  # what every objective reads
# the extra terms' inputs, in the order TrackingReward takes them: read-outs of the imagined state, the imagined
# pose, and the memories of the start state (cstwm_torchrl.planning.belief)
TERM_INPUTS = ("clearance", "target_offset", "pose", "target_belief", "blocked_planes", "seen_obstacles",
               "seen_views")
BLOCKED_RADIUS = 1.0  # m: R of the blocked-motion term
# a field added after records existed (a term's weight, a setting off at 0): the fields that go with it
LATER_TERMS = {"pursuit_weight": ("pursuit_stop", "pursuit_memory"),
               "range_weight": (), "belief_gate_speed": (), "belief_velocity_window": (), "belief_coast": (),
               "blocked_weight": ("blocked_margin", "blocked_memory"),
               "seen_weight": ("seen_margin", "seen_memory"),
               "unseen_weight": ("unseen_margin", "seen_memory"), "people_memory": (), "blind_weight": (),
               "people_clear_margin": (), "range_slack": (), "range_feet_weight": ()}

# The named objectives (a benchmark method's ":NAME"), with this task's alpha. "paper" is the paper's
# Eq. (reward) exactly; "tracking" is the setting the val sweep chose (results/objective_sweep,
# docs/planning.md): the centring term (an edge-of-image target costs half a step of a seen one). The
# clearance term, read by the shipped clearance head, did not help there, so it is off; its margin is
# set and ":tracking,clearance_weight=2" turns it on (a touch then costs two steps of a seen target).
OBJECTIVES = {
    "paper": RewardConfig(target_scale=TASK_TARGET_SCALE),
    "tracking": RewardConfig(target_scale=TASK_TARGET_SCALE, clearance_weight=0.0, clearance_margin=0.30,
                             centring_weight=0.5),
}
DEFAULT_OBJECTIVE = "paper"


def bearing_column(bearing: torch.Tensor, fov: float, rays: int) -> torch.Tensor:
    """The index of the image column (of ``rays`` equal strips, left edge at +fov / 2; pinhole camera, the
    inverse of ``RobotConfig.column_bearings``) that a bearing [...] (rad, robot frame, in [-pi, pi]) falls in ->
    [...] long; a bearing outside the view gets the nearest edge column."""
    half = fov / 2
    x = -torch.tan(bearing.clamp(-half, half)) / math.tan(half)
    return ((x + 1) / 2 * rays).floor().clamp(0, rays - 1).long()


def box_offset(box: torch.Tensor) -> torch.Tensor:
    """u: the horizontal offset of a box's centre from the image centre, in [-1, 1] (left edge -1),
    for boxes [..., 4] = (x0, y0, x1, y1) in [0, 1] image coordinates -> [...]; 0 where there is no
    box (the detectors' -1 entries)."""
    if box.shape[-1] != 4:
        raise ValueError(f"box must be [..., 4] = (x0, y0, x1, y1), got {tuple(box.shape)}")
    centre = box[..., 0] + box[..., 2] - 1.0
    return torch.where(box[..., 0] >= 0, centre.clamp(-1.0, 1.0), torch.zeros_like(centre))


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
    ``action`` [..., 3] a_t, ``prev_action`` [..., 3] a_{t-1}, ``displacement`` [...] |p_{t+1} - p_t| (m),
    and, when their terms are on (:attr:`in_keys`), ``clearance`` [...] c_{t+1} (m) and ``target_offset``
    [...] u_{t+1} in [-1, 1], by keyword or positionally in the order of :attr:`in_keys` (as a
    ``TensorDictModule`` passes them). Output: reward [..., 1].

    Example:
        >>> reward = TrackingReward(RewardConfig(), RobotConfig())
        >>> reward(torch.tensor([[1.0, 0.25]]), torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1))
        tensor([[1.]])
    """

    def __init__(self, config: RewardConfig = RewardConfig(), robot: RobotConfig = RobotConfig()):
        super().__init__()
        self.config, self.robot = config, robot

    @property
    def in_keys(self) -> list[str]:
        """The state entries this objective reads, in the order of :meth:`forward`'s arguments."""
        return list(self.config.inputs)

    def forward(self, evidence: torch.Tensor, action: torch.Tensor, prev_action: torch.Tensor,
                displacement: torch.Tensor, *terms: torch.Tensor, clearance: torch.Tensor | None = None,
                target_offset: torch.Tensor | None = None, pose: torch.Tensor | None = None,
                target_belief: torch.Tensor | None = None, blocked_planes: torch.Tensor | None = None,
                seen_obstacles: torch.Tensor | None = None, seen_views: torch.Tensor | None = None) -> torch.Tensor:
        # positional inputs after the paper's four are those of in_keys (a TensorDictModule passes them so)
        extra = self.config.inputs[len(REWARD_INPUTS):]
        if len(terms) > len(extra):
            raise ValueError(f"this objective reads {list(self.config.inputs)}: {len(REWARD_INPUTS) + len(terms)} "
                             f"inputs were given")
        given = dict(zip(extra, terms))
        clearance, target_offset = given.get("clearance", clearance), given.get("target_offset", target_offset)
        pose, target_belief = given.get("pose", pose), given.get("target_belief", target_belief)
        blocked_planes = given.get("blocked_planes", blocked_planes)
        seen_obstacles = given.get("seen_obstacles", seen_obstacles)
        seen_views = given.get("seen_views", seen_views)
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
        if c.clearance_weight > 0:
            clearance = self._term_input("clearance", clearance, action)
            r = r - c.clearance_weight * (c.clearance_margin - clearance).clamp_min(0) / c.clearance_margin
        if c.centring_weight > 0:
            target_offset = self._term_input("target_offset", target_offset, action)
            r = r - c.centring_weight * evidence[..., 0] * target_offset.abs()
        if c.pursuit_weight > 0:
            r = r - c.pursuit_weight * self.pursuit_cost(pose, target_belief, action)
        if c.range_weight > 0:
            r = r - c.range_weight * self.range_cost(pose, target_belief, action)
        if c.blocked_weight > 0:
            r = r - c.blocked_weight * self.blocked_cost(pose, blocked_planes, action)
        if c.seen_weight > 0:
            r = r - c.seen_weight * self.seen_cost(pose, seen_obstacles, action)
        if c.unseen_weight > 0:
            r = r - c.unseen_weight * self.unseen_cost(pose, seen_views, action)
        if c.blind_weight > 0:
            r = r - c.blind_weight * self.blind_cost(action)
        return r.unsqueeze(-1)

    def blind_cost(self, action: torch.Tensor) -> torch.Tensor:
        """|v - P_view(v)| / v_max of the module docstring for actions [..., 3] = (v_x, v_y, omega) -> [...]: the
        distance of the commanded translation v from the cone |bearing| <= fov / 2 of the camera."""
        speed = action[..., :2].norm(dim=-1)
        beyond = action[..., 1].atan2(action[..., 0]).abs() - self.robot.fov / 2  # the angle past the view's edge
        outside = torch.where(beyond >= math.pi / 2, speed, speed * beyond.clamp(0, math.pi / 2).sin())
        return outside / self.robot.v_max

    def unseen_cost(self, pose: torch.Tensor | None, seen_views: torch.Tensor | None,
                    action: torch.Tensor) -> torch.Tensor:
        """min(1, e / m_u) of the module docstring for next poses [..., 3] and views [..., V, 4 + R] =
        (x, y, yaw, active, d_1 .. d_R) (the action's batch shape, R >= 1 image columns left to right) -> [...];
        1 with no active view."""
        width = seen_views.shape[-1] if seen_views is not None and seen_views.ndim >= 2 else 0
        if seen_views is not None and width < 5:
            raise ValueError(f"seen_views must be [..., V, 4 + R] with R >= 1 columns, got {tuple(seen_views.shape)}")
        self._check_rows("unseen-space", pose, "seen_views", seen_views, "V", width, action)
        offset = pose[..., None, :2] - seen_views[..., :2]
        distance = offset.norm(dim=-1)  # r, from the pose the view was taken at: [..., V]
        bearing = torch.atan2(offset[..., 1], offset[..., 0]) - seen_views[..., 2]
        bearing = torch.atan2(bearing.sin(), bearing.cos())
        half = self.robot.fov / 2
        column = bearing_column(bearing, self.robot.fov, width - 4)
        free = seen_views[..., 4:].gather(-1, column[..., None]).squeeze(-1)
        beyond = (bearing.abs() - half).clamp(0, math.pi / 2)
        outside = distance * beyond.sin() + (distance * beyond.cos() - (free - self.robot.radius)).clamp_min(0)
        excess = torch.minimum(distance, outside)
        excess = torch.where(seen_views[..., 3] > 0, excess, torch.full_like(excess, math.inf)).amin(-1)
        return (excess / self.config.unseen_margin).clamp(max=1)

    def seen_cost(self, pose: torch.Tensor | None, seen_obstacles: torch.Tensor | None,
                  action: torch.Tensor) -> torch.Tensor:
        """max(0, m_s - (min_k |p - s_k| - rho)) / m_s of the module docstring over the active points, for next
        poses [..., 3] and points [..., K, 3] = (s_x, s_y, active) (the action's batch shape) -> [...]; 0 with no
        active point."""
        self._check_rows("seen-obstacle", pose, "seen_obstacles", seen_obstacles, "K", 3, action)
        distance = (pose[..., None, :2] - seen_obstacles[..., :2]).norm(dim=-1)
        distance = torch.where(seen_obstacles[..., 2] > 0, distance, torch.full_like(distance, math.inf))
        clear = distance.amin(-1) - self.robot.radius
        margin = self.config.seen_margin
        return (margin - clear).clamp_min(0) / margin

    def blocked_cost(self, pose: torch.Tensor | None, blocked_planes: torch.Tensor | None,
                     action: torch.Tensor) -> torch.Tensor:
        """sum_j a_j 1[|p - q_j| < R] max(0, n_j . (p - q_j) + m) / m of the module docstring for next poses
        [..., 3] and half-planes [..., J, 5] = (q_x, q_y, n_x, n_y, a) (the action's batch shape) -> [...]."""
        self._check_rows("blocked-motion", pose, "blocked_planes", blocked_planes, "J", 5, action)
        offset = pose[..., None, :2] - blocked_planes[..., :2]
        depth = (offset * blocked_planes[..., 2:4]).sum(-1) + self.config.blocked_margin
        near = (offset.norm(dim=-1) < BLOCKED_RADIUS).to(depth.dtype)
        return (blocked_planes[..., 4] * near * depth.clamp_min(0) / self.config.blocked_margin).sum(-1)

    def pursuit_cost(self, pose: torch.Tensor | None, target_belief: torch.Tensor | None,
                     action: torch.Tensor) -> torch.Tensor:
        """a [e + 1[e > 0] (1 - cos phi) / 2] of the module docstring for next poses [..., 3] and beliefs
        [..., 6] = (g_x, g_y, v_x, v_y, a, s) (both with the action's batch shape) -> [...]."""
        distance, facing_away = self._toward_belief("pursuit", pose, target_belief, action)
        excess = (distance - self.config.pursuit_stop).clamp_min(0)
        return target_belief[..., 4] * (excess + (excess > 0).to(excess.dtype) * facing_away)

    def range_cost(self, pose: torch.Tensor | None, target_belief: torch.Tensor | None,
                   action: torch.Tensor) -> torch.Tensor:
        """s [| |p - g| - r* | + (1 - cos phi) / 2] of the module docstring for next poses [..., 3] and beliefs
        [..., 6] = (g_x, g_y, v_x, v_y, a, s) (both with the action's batch shape) -> [...]; with ``range_slack``,
        the distance cost is max(0, |p - g| - r*) + max(0, r* - slack - |p - g|)."""
        distance, facing_away = self._toward_belief("range", pose, target_belief, action)
        off = distance - self.following_distance
        slack = self.config.range_slack
        off = off.abs() if slack == 0 else off.clamp(min=0) + (-off - slack).clamp(min=0)
        return target_belief[..., 5] * (off + facing_away)

    @property
    def following_distance(self) -> float:
        """r* = k / alpha (m): where a detected target's apparent scale sqrt(H_area) is alpha."""
        return RANGE_CONSTANT / self.config.target_scale

    @staticmethod
    def _toward_belief(term: str, pose: torch.Tensor | None, target_belief: torch.Tensor | None,
                       action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The distance |p - g| and (1 - cos phi) / 2 of next poses [..., 3] from the belief's point."""
        for name, value, size in (("pose", pose, 3), ("target_belief", target_belief, 6)):
            if value is None:
                raise ValueError(f"this objective's {term} term is on but no {name} was given: the planner must pass "
                                 f"the imagined pose and the start state's target_belief (MPCPolicy writes it)")
            if value.shape != (*action.shape[:-1], size):
                raise ValueError(f"{name} must be [..., {size}] = {(*action.shape[:-1], size)}, got "
                                 f"{tuple(value.shape)}")
        to_point = target_belief[..., :2] - pose[..., :2]
        facing = torch.cos(torch.atan2(to_point[..., 1], to_point[..., 0]) - pose[..., 2])
        return to_point.norm(dim=-1), (1 - facing) / 2

    @staticmethod
    def _check_rows(term: str, pose: torch.Tensor | None, name: str, rows: torch.Tensor | None, count: str, width: int,
                    action: torch.Tensor) -> None:
        """Next poses [..., 3] and a memory's rows [..., count, width], both with the action's batch shape."""
        batch = action.shape[:-1]
        if pose is None or rows is None:
            raise ValueError(f"this objective's {term} term is on but no pose or {name} was given: the planner must "
                             f"pass the imagined pose and the start state's {name} (MPCPolicy writes them)")
        if pose.shape != (*batch, 3) or rows.shape[:-2] != batch or rows.shape[-1] != width:
            raise ValueError(f"pose must be [..., 3] and {name} [..., {count}, {width}] with the batch shape "
                             f"{tuple(batch)}, got {tuple(pose.shape)} and {tuple(rows.shape)}")

    @staticmethod
    def _term_input(name: str, value: torch.Tensor | None, action: torch.Tensor) -> torch.Tensor:
        if value is None:
            raise ValueError(f"this objective's {name} term is on but no {name} was given: the planner's world "
                             f"model must read it out of the imagined state (or turn the term's weight to 0)")
        if value.shape != action.shape[:-1]:
            raise ValueError(f"{name} must be [...] = {tuple(action.shape[:-1])}, got {tuple(value.shape)}")
        return value
