"""The task's planar dynamics without rendering: robot, walking humans, obstacles.

:class:`PlanarWorld` is the one place where a control step is defined: the platform
limits the command (:meth:`RobotConfig.saturate`), every human advances along its path
unless that would bring it within ``HUMAN_YIELD`` of the robot, the robot's exact arc is
executed unless its disc would overlap an obstacle or a human (a blocked move, ``contact``:
then the rotation is executed and, by the world's ``contact_mode``, either none of the
translation, ``"stop"``, or the part of it that runs along the obstacle or person,
``"slide"``; see :meth:`PlanarWorld.step`), and the lost counter is updated. The
ManiSkill task holds one and renders its state; the episode generators run one (in stop
mode) without rendering to *rehearse* an episode with the noise-free expert, so that a
protocol's event window is what that expert sees (:mod:`cstwm_envs.protocols`).

State (numpy, world frame): ``step``, ``robot_pose`` [3], ``prev_action`` [3],
``human_progress`` [N] (arc length walked along each path), ``human_yaw`` [N],
``lost_steps``, ``contact`` (the last move was blocked: its translation cut),
``action_limited``, ``trail_arc`` (the robot's progress along the expert's trail: robot
start -> target start -> the target's walked path, found each step near the previous
value), ``noise`` (the expert's exploration noise state, ``{}`` without noise).
:meth:`state` / :meth:`load` copy it. The contact mode is a setting of the world, not
state: sliding is a function of the state and the action.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from cstwm_envs.geometry import ObstacleMap, path_length, point_along_path, resample_path
from cstwm_envs.metrics import MetricThresholds
from cstwm_envs.policies import ExplorationNoise, expert_command
from cstwm_envs.robot import RobotConfig, integrate_pose, wrap_angle
from cstwm_envs.scenes import EYE_LINE

CONTACT_MODES = ("stop", "slide")  # what a blocked move executes (PlanarWorld.step)
HUMAN_RADIUS = 0.25
HUMAN_YIELD = 0.65     # a human waits rather than step closer than this to the robot (m)
MAX_TURN_RATE = 3.0    # rad/s, how fast a walking human's body turns toward its path direction
BODY_HALF_WIDTH = 0.2  # lateral offset (m) of the side rays of the visibility test
# Half width (m) the target's body is given in the field-of-view test: swinging arms, and the feet,
# which the downward-pitched camera sees beyond the horizontal field of view at eye height.
FOV_HALF_WIDTH = 0.4
_LOST_DISTANCE = MetricThresholds().lost_distance

_STATE_KEYS = ("step", "robot_pose", "prev_action", "human_progress", "human_yaw", "lost_steps", "contact",
               "action_limited", "trail_arc", "noise")
TRAIL_SPACING = 0.05   # the expert's trail is resampled at this spacing (m)
SHORTCUT = 2.0         # the expert skips a loop of the trail that comes back this close (m)
# Slide mode's first-contact search: samples per level, two levels (a resolution of 1/4096 of the move).
SLIDE_SAMPLES = 64


def _check_array(value, name: str, shape: tuple, kinds: str, minimum=None, what: str = "") -> None:
    """Check one state entry: an array (or scalar, shape ``()``) of ``shape`` whose dtype kind is one of
    ``kinds`` ("b" bool, "iu" integer, "iuf" real), finite and at least ``minimum`` (numbers).

    Raises:
        ValueError: wrong shape (``what`` says what the length counts), not finite, below ``minimum``.
        TypeError: wrong dtype.
    """
    try:
        a = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value)
    except (TypeError, ValueError, RuntimeError) as error:
        raise ValueError(f"state {name} must be an array of shape {shape}, got {value!r} ({error})") from None
    expected = {"b": "bool", "iu": "integer", "iuf": "real number"}[kinds]
    for_what = f" ({what})" if what else ""
    if a.shape != shape:
        raise ValueError(f"state {name} must have shape {shape}{for_what}, got {a.shape}")
    if a.dtype.kind not in kinds:
        raise TypeError(f"state {name} must be of {expected} dtype, got {a.dtype}")
    if kinds != "b":
        if not np.all(np.isfinite(a)):
            raise ValueError(f"state {name} must be finite, got {a}")
        if minimum is not None and np.any(a < minimum):
            raise ValueError(f"state {name} must be >= {minimum}, got {a}")


def turn_toward(yaw, heading, dt):
    """Yaw after turning at most ``MAX_TURN_RATE * dt`` from ``yaw`` toward ``heading``."""
    step = MAX_TURN_RATE * dt
    return wrap_angle(yaw + np.clip(wrap_angle(heading - yaw), -step, step))


class PlanarWorld:
    """Robot and humans on the floor plan of one episode.

    Args:
        robot: limits, dt, disc radius, field of view.
        obstacles: static obstacles (the scene's plus the episode's occluders).
        robot_start: [3] world pose at step 0.
        paths: one [K, 2] waypoint array per human (target first).
        speeds: one [T] array of walking speeds (m/s) per human; step ``t`` (1-based)
            uses ``speeds[t - 1]``.
        start_yaw: [N] the humans' headings at step 0.
        noise: optional exploration noise of the expert's command (advanced every step,
            part of the state).
        contact: what a blocked move executes, one of :data:`CONTACT_MODES` (default ``"stop"``;
            see :meth:`step`). A setting of the world, like its obstacles, not part of the state;
            also the attribute ``contact_mode``.

    ``humans_held`` (default False) is an experiment switch, not part of the state: while it is
    True the humans stand where they are (their progress along the path, and so their gait
    phase, stays put) and only the robot moves; the offline diagnostics use it for the
    robot-motion-only measures (:func:`cstwm_torchrl.diagnostics.interventions.collect_held_still`).

    Example:
        >>> import numpy as np
        >>> from cstwm_envs.geometry import ObstacleMap
        >>> world = PlanarWorld(RobotConfig(), ObstacleMap(bounds=(0, 0, 10, 10)), np.array([2.0, 5.0, 0.0]),
        ...                     [np.array([[4.0, 5.0], [9.0, 5.0]])], [np.full(50, 0.5)], np.zeros(1))
        >>> _ = world.step(world.expert_action())
        >>> world.step_count, world.human_positions().shape
        (1, (1, 2))
    """

    def __init__(self, robot: RobotConfig, obstacles: ObstacleMap, robot_start, paths, speeds, start_yaw,
                 noise: ExplorationNoise | None = None, contact: str = "stop"):
        if len(paths) != len(speeds) or len(paths) != len(start_yaw) or len(paths) < 1:
            raise ValueError(f"need one path, speed array and start yaw per human (target first), got "
                             f"{len(paths)}, {len(speeds)}, {len(start_yaw)}")
        self.robot, self.obstacles, self.noise = robot, obstacles, noise
        self.contact_mode = contact
        self.humans_held = False
        self.robot_start = np.asarray(robot_start, dtype=np.float64).reshape(3)
        self.paths = [np.asarray(p, dtype=np.float64) for p in paths]
        self.speeds = [np.asarray(s, dtype=np.float64) for s in speeds]
        self.path_lengths = np.array([path_length(p) for p in self.paths])
        # the expert's whole trail sampled once: robot start, target start, the target's path
        trail = resample_path(np.concatenate([self.robot_start[None, :2], self.paths[0]]), TRAIL_SPACING)
        self._trail = trail
        self._trail_arcs = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(trail, axis=0), axis=1))])
        self._target_arc0 = float(np.linalg.norm(self.paths[0][0] - self.robot_start[:2]))
        self.load(dict(step=0, robot_pose=self.robot_start, prev_action=np.zeros(3),
                       human_progress=np.zeros(len(paths)), human_yaw=np.asarray(start_yaw, dtype=np.float64),
                       lost_steps=0, contact=False, action_limited=False, trail_arc=0.0,
                       noise={} if noise is None else noise.state()))

    @property
    def contact_mode(self) -> str:
        """What a blocked move executes: ``"stop"`` (the rotation only) or ``"slide"`` (the rotation and
        the part of the translation along the obstacle or person), see :meth:`step`."""
        return self._contact_mode

    @contact_mode.setter
    def contact_mode(self, mode: str) -> None:
        if not (isinstance(mode, str) and mode in CONTACT_MODES):
            raise ValueError(f"contact must be one of {CONTACT_MODES}, got {mode!r}")
        self._contact_mode = mode

    # ------------------------------------------------------------------ state
    def state(self) -> dict:
        """A copy of every state variable."""
        return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in
                zip(_STATE_KEYS, (self.step_count, self.robot_pose, self.prev_action, self.human_progress,
                                  self.human_yaw, self.lost_steps, self.contact, self.action_limited,
                                  self.trail_arc, {} if self.noise is None else self.noise.state()))}

    def check_state(self, state) -> None:
        """Check that ``state`` is a whole :meth:`state` of this world's episode, writing nothing.

        Every key of :meth:`state`; ``step`` and ``lost_steps`` non-negative integers; ``robot_pose`` and
        ``prev_action`` finite [3]; ``human_progress`` (non-negative) and ``human_yaw`` finite [N] for the
        N humans of this world; ``contact`` and ``action_limited`` bools; ``trail_arc`` a finite number;
        ``noise`` ``{}`` without exploration noise, else the noise state's arrays (same keys and shapes).

        Raises:
            TypeError: ``state`` (or ``noise``) is not a dict, or a value has the wrong dtype.
            ValueError: a key is missing, or a value has the wrong shape or range (not finite, negative).
        """
        if not isinstance(state, Mapping):
            raise TypeError(f"a world state must be a dict with keys {list(_STATE_KEYS)}, got {type(state).__name__}")
        missing = [k for k in _STATE_KEYS if k not in state]
        if missing:
            raise ValueError(f"world state lacks {missing} (a state has {list(_STATE_KEYS)})")
        n = len(self.paths)
        for key in ("step", "lost_steps"):
            _check_array(state[key], key, (), "iu", minimum=0)
        for key in ("robot_pose", "prev_action"):
            _check_array(state[key], key, (3,), "iuf")
        per_human = f"one per human, {n} here"
        _check_array(state["human_progress"], "human_progress", (n,), "iuf", minimum=0.0, what=per_human)
        _check_array(state["human_yaw"], "human_yaw", (n,), "iuf", what=per_human)
        for key in ("contact", "action_limited"):
            _check_array(state[key], key, (), "b")
        _check_array(state["trail_arc"], "trail_arc", (), "iuf")
        noise = state["noise"]
        if not isinstance(noise, Mapping):
            raise TypeError(f"noise must be a dict (empty without exploration noise), got {type(noise).__name__}")
        if bool(noise) != (self.noise is not None):
            raise ValueError("the state and the world disagree on whether the expert has exploration noise")
        if self.noise is not None:
            reference = self.noise.state()
            if set(noise) != set(reference):
                raise ValueError(f"noise state must have keys {sorted(reference)}, got {sorted(noise)}")
            for key, ref in reference.items():
                _check_array(noise[key], f"noise[{key!r}]", ref.shape, "iu" if ref.dtype.kind in "iu" else "iuf",
                             minimum=0 if ref.dtype.kind in "iu" else None)

    def load(self, state: dict) -> None:
        """Restore :meth:`state` (copies), after :meth:`check_state` (nothing is written when it raises)."""
        self.check_state(state)
        self.step_count = int(state["step"])
        self.robot_pose = np.array(state["robot_pose"], dtype=np.float64).reshape(3)
        self.prev_action = np.array(state["prev_action"], dtype=np.float64).reshape(3)
        self.human_progress = np.array(state["human_progress"], dtype=np.float64).reshape(len(self.paths))
        self.human_yaw = np.array(state["human_yaw"], dtype=np.float64).reshape(len(self.paths))
        self.lost_steps = int(state["lost_steps"])
        self.contact = bool(state["contact"])
        self.action_limited = bool(state["action_limited"])
        self.trail_arc = float(state["trail_arc"])
        if self.noise is not None:
            self.noise.load(state["noise"])
        self._positions = None

    # ------------------------------------------------------------------ queries
    def human_positions(self) -> np.ndarray:
        """Current positions [N, 2] of the humans (target first)."""
        if self._positions is None:  # cached until the humans move
            self._positions = np.stack([point_along_path(p, s)[0] for p, s in zip(self.paths, self.human_progress)])
        return self._positions.copy()

    def target_finished(self) -> bool:
        return bool(self.human_progress[0] >= self.path_lengths[0] - 1e-6)

    def target_distance_bearing(self) -> tuple[float, float]:
        """Robot-target distance (m) and bearing (rad, robot frame)."""
        rel = self.human_positions()[0] - self.robot_pose[:2]
        return float(np.hypot(*rel)), float(wrap_angle(math.atan2(rel[1], rel[0]) - self.robot_pose[2]))

    def target_in_fov(self) -> bool:
        """Whether the target's body (half width ``FOV_HALF_WIDTH``) overlaps the horizontal field of view."""
        d, bearing = self.target_distance_bearing()
        return bool(abs(bearing) <= self.robot.fov / 2 + math.atan2(FOV_HALF_WIDTH, max(d, 1e-6)))

    def target_line_of_sight(self) -> bool:
        """Whether some of three rays at the eye line, to the target's centre and ``BODY_HALF_WIDTH``
        to either side, is clear of obstacles taller than ``EYE_LINE`` (the field of view aside)."""
        here = self.robot_pose[:2]
        target = self.human_positions()[0]
        rel = target - here
        d = float(np.hypot(*rel))
        if d < 1e-6:
            return True
        side = np.array([-rel[1], rel[0]]) / d * BODY_HALF_WIDTH
        ends = np.stack([target, target + side, target - side])
        return bool(np.any(self.obstacles.line_of_sight(np.repeat(here[None], 3, 0), ends, EYE_LINE)))

    def expert_action(self) -> np.ndarray:
        """The noise-free privileged follower's command [3] (:func:`~cstwm_envs.policies.expert_command`)."""
        speeds = self.speeds[0]
        speed = 0.0 if self.target_finished() else float(speeds[min(self.step_count, len(speeds) - 1)])
        target_xy = self.human_positions()[0]
        target_arc = self._target_arc0 + float(self.human_progress[0])
        walked = self._trail_arcs < target_arc
        trail = np.concatenate([self._trail[walked], target_xy[None]])
        return expert_command(self.robot_pose, target_xy, speed, trail, target_arc, self.trail_arc, self.robot,
                              others_xy=self.human_positions()[1:], obstacles=self.obstacles,
                              prev_action=self.prev_action,
                              explore=None if self.noise is None else self.noise.perturb,
                              explore_raw=self.noise is not None and self.noise.in_raw_burst)

    def _update_trail_arc(self) -> None:
        """The robot's progress along the trail: its projection near the previous value (it moves
        < 0.35 m per step), or further on where the trail comes back within ``SHORTCUT`` metres of
        the robot in a clear straight line (the target's path looped back: skip the loop)."""
        reached = self._trail_arcs <= self._target_arc0 + self.human_progress[0]
        here = self.robot_pose[:2]
        near = reached & (self._trail_arcs >= self.trail_arc - 0.5) & (self._trail_arcs <= self.trail_arc + 1.0)
        if near.any():
            idx = np.flatnonzero(near)
            self.trail_arc = float(self._trail_arcs[idx[int(np.argmin(np.linalg.norm(self._trail[idx] - here, axis=1)))]])
        ahead = np.flatnonzero(reached & (self._trail_arcs > self.trail_arc + 1.0))
        if len(ahead):
            d = np.linalg.norm(self._trail[ahead] - here, axis=1)
            j = int(np.argmin(d))
            if d[j] < SHORTCUT:
                line = resample_path(np.stack([here, self._trail[ahead[j]]]), TRAIL_SPACING)
                if np.all(self.obstacles.signed_distance(line) > self.robot.radius):
                    self.trail_arc = float(self._trail_arcs[ahead[j]])

    def collides(self, xy, humans_xy) -> bool:
        """Whether the robot disc at ``xy`` [2] overlaps an obstacle or a human (the test of every
        executed position: a position where this is False is clear)."""
        r = self.robot.radius
        if self.obstacles.collides(np.asarray(xy)[None], r)[0]:
            return True
        return bool(np.any(np.linalg.norm(humans_xy - xy, axis=1) < r + HUMAN_RADIUS))

    def _collides_many(self, xy, humans_xy) -> np.ndarray:
        """:meth:`collides` of the robot disc at each of ``xy`` [n, 2] -> bool [n] (vectorised; the
        executed position is still checked with :meth:`collides` itself)."""
        r = self.robot.radius
        near = np.linalg.norm(xy[:, None, :] - humans_xy[None], axis=2) < r + HUMAN_RADIUS
        return self.obstacles.collides(xy, r) | near.any(axis=1)

    def clearance(self, xy=None) -> np.ndarray:
        """The robot disc's clearance (m) at ``xy`` [..., 2] (default: the robot's position) -> [...]:
        ``min(signed distance to the obstacles - radius, min_i |xy - human_i| - radius - HUMAN_RADIUS)``
        over every person at their current positions, the target included; <= 0 where the disc touches
        or overlaps something. A touch of the target is the episode's 0.5 m collision rule in slide mode
        (where the target does not block) and a contact in stop mode, so in both modes clearance > 0 is
        the robot's safe set. The labels of the planner's clearance term and of the clearance head."""
        xy = np.asarray(self.robot_pose[:2] if xy is None else xy, dtype=np.float64)
        if xy.shape[-1:] != (2,):
            raise ValueError(f"xy must be [..., 2] metres, got shape {xy.shape}")
        gap = self.obstacles.signed_distance(xy) - self.robot.radius
        humans_xy = self.human_positions()
        if len(humans_xy):
            centre = np.linalg.norm(xy[..., None, :] - humans_xy, axis=-1).min(-1)
            gap = np.minimum(gap, centre - self.robot.radius - HUMAN_RADIUS)
        return gap

    def contact_normal(self, xy, humans_xy) -> np.ndarray:
        """Unit normal [2] of the contact at ``xy`` [2]: the gradient of the robot disc's clearance
        ``min(signed distance to the obstacles - radius, min_i |xy - human_i| - radius - HUMAN_RADIUS)``,
        i.e. pointing away from the nearest obstacle (:meth:`ObstacleMap.signed_distance_gradient`) or,
        when a person is nearer, from that person's centre (an obstacle wins a tie)."""
        xy = np.asarray(xy, dtype=np.float64)
        normal = self.obstacles.signed_distance_gradient(xy[None])[0]
        if len(humans_xy):
            offset = xy - humans_xy
            centre = np.linalg.norm(offset, axis=1)
            gap = centre - self.robot.radius - HUMAN_RADIUS
            i = int(np.argmin(gap))
            if gap[i] < self.obstacles.signed_distance(xy[None])[0] - self.robot.radius and centre[i] > 0.0:
                normal = offset[i] / centre[i]
        return normal

    def _first_contact(self, start, delta, humans_xy) -> tuple[float, float | None]:
        """Where the disc moving from ``start`` (clear) by ``delta`` [2] first collides: ``(free, blocked)``,
        fractions of ``delta`` with ``start + free * delta`` clear and ``start + blocked * delta`` the
        first blocked sample, ``blocked - free <= 1 / SLIDE_SAMPLES**2``; ``(1.0, None)`` when no sample
        of the move collides. Two levels of ``SLIDE_SAMPLES`` evenly spaced samples (the move's, then
        those between the last clear one and the first blocked one), each level one vectorised test."""
        fractions = np.arange(1, SLIDE_SAMPLES + 1) / SLIDE_SAMPLES
        blocked = self._collides_many(start + fractions[:, None] * delta, humans_xy)
        if not blocked.any():
            return 1.0, None
        k = int(np.argmax(blocked))
        free, hit = (float(fractions[k - 1]) if k else 0.0), float(fractions[k])
        inner = free + (hit - free) * np.arange(1, SLIDE_SAMPLES) / SLIDE_SAMPLES
        blocked = self._collides_many(start + inner[:, None] * delta, humans_xy)
        if blocked.any():
            k = int(np.argmax(blocked))
            return (float(inner[k - 1]) if k else free), float(inner[k])
        return float(inner[-1]), hit

    def _slide(self, start, end, humans_xy) -> np.ndarray:
        """The position [2] a blocked translation ``start -> end`` reaches in slide mode (see :meth:`step`)."""
        if self.collides(start, humans_xy):  # never the case (executed positions are clear): keep the place
            return start.copy()
        delta = end - start
        free, hit = self._first_contact(start, delta, humans_xy)
        touch = start + free * delta
        if hit is None:  # every sample clear but the end blocked: a rounding-level graze, stay clear
            return touch if not self.collides(touch, humans_xy) else start.copy()
        normal = self.contact_normal(start + hit * delta, humans_xy)
        rest = end - touch
        into = float(rest @ normal)
        tangent = rest - into * normal if into < 0.0 else rest
        along, _ = self._first_contact(touch, tangent, humans_xy)
        for candidate in (touch + along * tangent, touch):  # the exact test of every executed position
            if not self.collides(candidate, humans_xy):
                return candidate
        return start.copy()

    # ------------------------------------------------------------------ dynamics
    def _walk_humans(self, t: int) -> None:
        """Advance every human by its speed of step ``t``; one whose next position would come within
        ``HUMAN_YIELD`` of the robot, where it is or where it is heading at its last velocity (and
        closer than now), waits instead: people do not walk into a robot, so only the robot's own
        motion can cause a robot-human contact. Nobody moves while ``humans_held``."""
        if self.humans_held:
            return
        dt = self.robot.dt
        robot_xy = np.stack([self.robot_pose[:2], integrate_pose(self.robot_pose, self.prev_action, dt)[:2]])
        for i, (path, speeds, now) in enumerate(zip(self.paths, self.speeds, self.human_positions())):
            s_next = min(self.human_progress[i] + speeds[min(t - 1, len(speeds) - 1)] * dt, self.path_lengths[i])
            xy_next, heading = point_along_path(path, s_next)
            gap_next = np.linalg.norm(xy_next - robot_xy, axis=1)
            if np.any((gap_next < np.linalg.norm(now - robot_xy, axis=1)) & (gap_next < HUMAN_YIELD)):
                continue
            if s_next > self.human_progress[i]:
                self.human_yaw[i] = turn_toward(self.human_yaw[i], heading, dt)
            self.human_progress[i] = s_next
        self._positions = None

    def step(self, action) -> np.ndarray:
        """One control step with the commanded ``action`` [3]; returns the executed action [3].

        The platform limits the command (the returned action), the humans walk, and the robot's
        exact arc (:func:`~cstwm_envs.robot.integrate_pose`) is executed when its disc ends clear of
        the obstacles and the humans (:meth:`collides`; in slide mode the humans but the target).
        Otherwise the move is blocked, ``contact`` is set, the rotation is executed, and of the
        translation (the chord ``d`` of the arc):

        * ``contact_mode == "stop"``: nothing (the robot turns in place);
        * ``contact_mode == "slide"`` (Habitat's navmesh sliding, as EVT-Bench runs it): the part along
          the obstacle or person. The target is no obstacle in this mode (EVT-Bench's navmesh has no
          people; the robot's disc and a person's touch at 0.5 m, EVT-Bench's collision distance, so a
          blocking target could never be reached): a move toward it is executed, and one that ends
          within 0.5 m of it ends the episode (the task's ``distance_collision``); the other people
          and the obstacles block. The robot moves to the first contact along ``d`` (the last clear of
          two levels of ``SLIDE_SAMPLES`` samples, within ``|d| / 4096``, under 0.1 mm); the contact
          normal ``n`` is the gradient of the disc's clearance at the first blocked sample
          (:meth:`contact_normal`: the nearest obstacle's signed-distance gradient, or the direction
          from the nearest person); the rest ``r`` of ``d`` loses its component into the contact,
          ``r - min(r . n, 0) n``, and the longest clear part of that tangential move (the same
          first-contact search) is executed as well. One projection per step: in an inside corner the
          tangential move meets the other wall at once and the robot stays at the first contact. The
          executed position is checked with :meth:`collides` (the test of every step), falling back to
          the first contact and then to the start, so the robot never ends inside an obstacle or
          person; deterministic (fixed samples, no randomness) and a function of the state, so a
          restored state replays exactly.

        Stop mode computes exactly what it always did (the slide code does not run there).
        """
        executed, limited = self.robot.saturate(action, self.prev_action)
        t = self.step_count + 1
        self._walk_humans(t)
        proposed = integrate_pose(self.robot_pose, executed, self.robot.dt)
        humans_xy = self.human_positions()
        slide = self._contact_mode == "slide"
        blocking = humans_xy[1:] if slide else humans_xy  # slide: the target is no obstacle (see above)
        blocked = self.collides(proposed[:2], blocking)
        if not blocked:
            new_pose = proposed
        elif slide:
            new_pose = np.array([*self._slide(self.robot_pose[:2], proposed[:2], blocking), proposed[2]])
        else:
            new_pose = np.array([*self.robot_pose[:2], proposed[2]])
        self.contact = bool(blocked)  # the move was cut; every executed position is clear (of `blocking`)
        self.step_count = t
        self.robot_pose, self.prev_action, self.action_limited = new_pose, executed, limited
        distance = float(np.linalg.norm(humans_xy[0] - new_pose[:2]))
        self.lost_steps = self.lost_steps + 1 if distance > _LOST_DISTANCE else 0
        self._update_trail_arc()
        if self.noise is not None:
            self.noise.advance()
        return executed
