"""Policies that run on the tracking task: the privileged logging expert, the PID tracker, random.

All take ``act(obs, info) -> action [3]`` on the raw (batch-1) gymnasium outputs and
``reset(seed)`` at episode start.

- ``expert`` (privileged; the behaviour policy for logging, paper Sec. 3.2.2). The task
  computes its command as ``info["expert_action"]`` (:func:`expert_command`): walk the
  target's own trail (collision-free, so this goes round corners and through doors)
  holding a gap of ``FOLLOW_LAG`` = 2 m along it, turn toward the target, and keep away
  from people and obstacles. With the task options ``expert_noise_std`` /
  ``expert_burst_prob`` the command carries exploration noise
  (:class:`ExplorationNoise`): an Ornstein-Uhlenbeck perturbation (a fraction of each
  limit), random bursts (probability per step) of 3-8 steps of one uniformly drawn
  action, and random-walk segments (``expert_walk_prob``) of 10-30 steps whose action starts
  uniform in the box and then walks by at most ``WALK_STEP`` of each limit per step. The noise perturbs the trail-following command *before* the keep-away and
  braking rules, so that exploration does not drive the robot into furniture, and its
  state is part of the task state (seeded by the episode seed, restored exactly).
  :class:`ExpertPolicy` returns that command. Because the expert turns toward a target drifting out of
  view and slows near it, its action and the next target evidence share a cause (the
  target's position): this is the confounding of the logged data that the paper's
  masked transition is built against. The bursts make forward speed independent of the
  target's distance for part of the data; the walks do the same for every component over longer
  stretches, with actions that change within a segment (``info["exploring"]`` marks both). No noise (the default) gives the
  upper-bound reference used in evaluation.
- ``pid`` (reactive, reads only the current frame's evidence box, no privileged state):
  EVT-Bench GT-box / OA-VAT style PID. The box comes from ``detector`` (a callable from the
  view ``obs["rgb"]`` to (evidence [2], box [4]), e.g. the learned RGB detector's
  ``read_frame`` in :mod:`cstwm_torchrl.data.detectors`, the default of the episode recipe) or,
  without one, from the segmentation labels ``info["evidence_any"]`` / ``info["box_any"]``
  (the privileged GT-box reference). Yaw
  rate from the box centre error (0.5 - cx), forward speed from the error of the square
  root of the box area to the set-point sqrt(``target_area``) (the G1's box at about
  2 m with the default camera), zeroed inside a dead band. When no box is seen it keeps
  its last command for ``coast_steps`` steps (a constant-velocity predictor), then turns
  on the spot toward the side where the target was last seen at half the yaw limit.
- ``random``: uniform in the action box (the platform's rate limit then smooths it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cstwm_envs.robot import RobotConfig, integrate_pose

FOLLOW_LAG = 2.0   # gap along the trail the expert holds (m)
LOOK_AHEAD = 0.6  # pure-pursuit look-ahead along the trail (m)
PERSON_RADIUS = 0.3  # a person's disc (0.25 m) plus a margin, for braking
WALK_STEP = 0.2  # a random walk's largest change per step, as a fraction of each limit (within delta_max)
WALK_STEPS = (10, 30)  # a random-walk segment's length range (steps, inclusive)


def expert_command(robot_pose, target_xy, target_speed: float, trail: np.ndarray, target_arc: float, robot_arc: float,
                   robot: RobotConfig, others_xy=np.zeros((0, 2)), obstacles=None, keep_away: float = 1.3,
                   pass_by: float = 0.9, prev_action=None, explore=None, explore_raw: bool = False) -> np.ndarray:
    """The privileged follower's command [3] (vx, vy, omega), within the velocity limits.

    The robot walks the target's own trail (collision-free by construction) by pure
    pursuit of a point ``LOOK_AHEAD`` ahead of its projection on the trail, at the
    target's speed plus a correction that holds the gap along the trail at
    ``FOLLOW_LAG``, and turns toward the target.

    Args:
        robot_pose: [3] world pose of the robot.
        target_xy: [2] target position; target_speed: its current speed (m/s).
        trail: [M, 2] densely sampled trail, from the robot's start through the target's
            start to the target's current position (the last point).
        target_arc: arc length of the target along ``trail`` (its end).
        robot_arc: the robot's progress along ``trail`` (arc length of its projection; the
            caller tracks it, because a trail that loops back makes the nearest point ambiguous).
        robot: limits.
        others_xy: [M, 2] the other humans (not the target). Within ``keep_away`` metres of
            the target, or ``pass_by`` metres of another human, the velocity component toward
            them is removed and a push away is added (the humans' yield distance is 0.9 m, so
            backing off to 1.3 m lets a waiting target walk on, while passing others at 0.9 m
            keeps doorways passable).
        obstacles: an :class:`~cstwm_envs.geometry.ObstacleMap`; within 0.3 m of the
            robot's disc, the velocity component into the nearest obstacle is removed.
        prev_action: [3] the last executed action, or None. With it, a command whose executed
            (rate-limited) move would close in on a person to within ``PERSON_RADIUS`` of the
            disc, or on an obstacle to within 0.03 m, brakes as hard as the platform allows.
        explore: optional map of the trail-following command [3] (body frame) to the one
            to pursue instead (:meth:`ExplorationNoise.perturb`), applied before the
            keep-away and braking rules.
        explore_raw: the explored command is returned as it is (within the velocity box), past the
            keep-away and braking rules (:attr:`ExplorationNoise.in_raw_burst`).
    """
    from cstwm_envs.geometry import point_along_path

    x, y, yaw = robot_pose
    here = np.array([x, y])
    c, s = np.cos(yaw), np.sin(yaw)
    to_world = np.array([[c, -s], [s, c]])
    mine = float(robot_arc)
    gap = target_arc - mine
    along = np.clip(target_speed + 1.0 * (gap - FOLLOW_LAG), 0.0, robot.v_max) if gap > 1.0 else 0.0
    aim, _ = point_along_path(trail, min(mine + LOOK_AHEAD, target_arc))
    to_aim = aim - here
    v_world = along * to_aim / max(np.linalg.norm(to_aim), 1e-6) + 1.0 * (aim - here) * (np.linalg.norm(to_aim) > LOOK_AHEAD)
    rel = np.asarray(target_xy) - here
    omega = 2.0 * ((np.arctan2(rel[1], rel[0]) - yaw + np.pi) % (2 * np.pi) - np.pi)
    if explore is not None:
        desired = np.asarray(explore(np.array([*(to_world.T @ v_world), omega])), dtype=np.float64)
        v_world, omega = to_world @ desired[:2], float(desired[2])
        if explore_raw:
            return np.clip(desired, -robot.action_high, robot.action_high)
    people = np.concatenate([np.asarray(target_xy, dtype=np.float64).reshape(1, 2),
                             np.asarray(others_xy, dtype=np.float64).reshape(-1, 2)])
    for i, h in enumerate(people):
        away = here - h
        dist = float(np.linalg.norm(away))
        radius = keep_away if i == 0 else pass_by
        if dist < 1e-6:
            continue
        away /= dist
        if dist < radius:
            v_world = v_world - min(0.0, float(v_world @ away)) * away + 1.5 * (radius - dist) * away
        # brake early: the speed toward a person at most halves the gap to touching per step,
        # so the rate-limited platform stops in time
        toward, limit = -float(v_world @ away), max(dist - robot.radius - PERSON_RADIUS, 0.0) / (2 * robot.dt)
        if toward > limit:
            v_world = v_world + (toward - limit) * away
    if obstacles is not None:
        eps = 1e-3
        sd = obstacles.signed_distance(here + np.array([[0, 0], [eps, 0], [0, eps]]))
        if sd[0] < robot.radius + 0.3:
            normal = np.array([sd[1] - sd[0], sd[2] - sd[0]]) / eps
            normal /= max(np.linalg.norm(normal), 1e-9)
            v_world = v_world - min(0.0, float(v_world @ normal)) * normal
    v_body = to_world.T @ v_world
    high = robot.action_high
    command = np.clip(np.array([v_body[0], v_body[1], omega]), -high, high)
    if prev_action is None:
        return command
    executed, _ = robot.saturate(command, np.asarray(prev_action, dtype=np.float64))
    proposed = integrate_pose(np.asarray(robot_pose, dtype=np.float64), executed, robot.dt)[:2]
    gap_now, gap_next = np.linalg.norm(people - here, axis=1), np.linalg.norm(people - proposed, axis=1)
    too_close = np.any((gap_next < robot.radius + PERSON_RADIUS) & (gap_next < gap_now))
    if obstacles is not None:
        sd_next = obstacles.signed_distance(proposed[None])[0]
        too_close |= bool(sd_next < robot.radius + 0.03 and sd_next < obstacles.signed_distance(here[None])[0])
    if too_close:  # closing in on a person or an obstacle: brake as hard as the rate limit allows
        command[:2] = 0.0
    return command


class ExplorationNoise:
    """The logging expert's exploration noise: OU perturbation, random-action bursts and random walks.

    Args:
        high: [3] the action limits (the noise is a fraction of each).
        noise_std: OU noise scale as a fraction of each limit (0 = none).
        burst_prob: per-step probability of starting a 3-8 step burst of one action drawn
            uniformly in the box (0 = none).
        seed: the noise seed (the task uses the episode seed).
        raw_bursts: a burst's action is executed as drawn, past the expert's keep-away and braking
            rules (:func:`expert_command`), so the robot runs into walls, furniture and people: the
            near-contact views a clearance read-out learns from (collect them with the task's
            ``contact="slide"``, where a contact does not end the episode). False: bursts obey the rules.
            The walks follow the same setting.
        walk_prob: per-step probability (outside a burst or walk) of starting a random-walk segment of
            ``WALK_STEPS`` steps: its first action is drawn uniformly in the box, each next one moves by
            a uniform step of at most ``WALK_STEP`` of each limit, reflected at the box (0 = none; no
            random numbers are drawn for walks then, so older collections replay exactly).

    :meth:`perturb` is a pure function of the state; :meth:`advance` moves to the next
    step; :meth:`state` / :meth:`load` copy the whole state, the RNG's included.
    """

    def __init__(self, high, noise_std: float = 0.0, burst_prob: float = 0.0, seed: int = 0,
                 raw_bursts: bool = False, walk_prob: float = 0.0):
        if not (np.isfinite(noise_std) and noise_std >= 0) or not 0 <= burst_prob <= 1:
            raise ValueError(f"need noise_std >= 0 and burst_prob in [0, 1], got {noise_std}, {burst_prob}")
        if not 0 <= walk_prob <= 1:
            raise ValueError(f"need walk_prob in [0, 1], got {walk_prob}")
        if not isinstance(raw_bursts, (bool, np.bool_)):
            raise ValueError(f"raw_bursts must be a bool, got {raw_bursts!r}")
        self.high = np.asarray(high, dtype=np.float64).reshape(3)
        self.noise_std, self.burst_prob, self.raw_bursts = float(noise_std), float(burst_prob), bool(raw_bursts)
        self.walk_prob = float(walk_prob)
        self.rng = np.random.default_rng([int(seed), 101])
        self.ou, self.burst_left, self.burst_action = np.zeros(3), 0, np.zeros(3)
        self.walk_left, self.walk_action = 0, np.zeros(3)
        self.advance()

    def perturb(self, command: np.ndarray) -> np.ndarray:
        """The command [3] to pursue this step instead of ``command`` [3]."""
        if self.burst_left > 0:
            return self.burst_action.copy()
        if self.walk_left > 0:
            return self.walk_action.copy()
        return np.asarray(command, dtype=np.float64) + self.ou * self.high

    @property
    def exploring(self) -> bool:
        """This step's command is a burst's or a walk's: drawn independently of the target."""
        return self.burst_left > 0 or self.walk_left > 0

    @property
    def in_raw_burst(self) -> bool:
        """This step's command is a raw burst's or walk's (``raw_bursts``): executed past the expert's safety rules."""
        return self.raw_bursts and self.exploring

    def advance(self) -> None:
        if self.burst_left > 0:
            self.burst_left -= 1
        if self.walk_left > 0:
            self.walk_left -= 1
            step = self.walk_action + self.rng.uniform(-WALK_STEP, WALK_STEP, 3) * self.high
            self.walk_action = np.where(step > self.high, 2 * self.high - step,
                                        np.where(step < -self.high, -2 * self.high - step, step))
        if self.burst_left == 0 and self.walk_left == 0:
            if self.rng.random() < self.burst_prob:
                self.burst_left = int(self.rng.integers(3, 9))
                self.burst_action = self.rng.uniform(-self.high, self.high)
            elif self.walk_prob > 0 and self.rng.random() < self.walk_prob:  # no draw without walks: older data replays
                self.walk_left = int(self.rng.integers(WALK_STEPS[0], WALK_STEPS[1] + 1))
                self.walk_action = self.rng.uniform(-self.high, self.high)
        self.ou = self.ou - 0.3 * self.ou + self.noise_std * np.sqrt(0.6) * self.rng.normal(size=3)

    def state(self) -> dict:
        """Numpy arrays only (ManiSkill turns task states into tensors); the PCG64 generator's
        128-bit state and increment are stored as 64-bit halves."""
        rng = self.rng.bit_generator.state
        halves = [v >> shift & (2**64 - 1) for v in (rng["state"]["state"], rng["state"]["inc"]) for shift in (0, 64)]
        return {"ou": self.ou.copy(), "burst_left": np.array(self.burst_left), "burst_action": self.burst_action.copy(),
                "walk_left": np.array(self.walk_left), "walk_action": self.walk_action.copy(),
                "rng": np.array(halves + [rng["has_uint32"], rng["uinteger"]], dtype=np.uint64)}

    def load(self, state: dict) -> None:
        self.ou, self.burst_action = np.array(state["ou"], dtype=np.float64), np.array(state["burst_action"], dtype=np.float64)
        self.burst_left = int(state["burst_left"])
        self.walk_left, self.walk_action = int(state["walk_left"]), np.array(state["walk_action"], dtype=np.float64)
        r = [int(v) for v in np.asarray(state["rng"], dtype=np.uint64)]
        self.rng.bit_generator.state = {"bit_generator": "PCG64", "state": {"state": r[0] | r[1] << 64, "inc": r[2] | r[3] << 64},
                                        "has_uint32": r[4], "uinteger": r[5]}


class ExpertPolicy:
    """The privileged logging policy: ``info["expert_action"]`` (noisy when the task was made with
    ``expert_noise_std`` / ``expert_burst_prob``)."""

    name = "expert"

    def __init__(self, robot: RobotConfig):
        self.robot = robot

    def reset(self, seed: int = 0):
        pass

    def act(self, obs, info) -> np.ndarray:
        return np.asarray(info["expert_action"]).reshape(3).astype(np.float32)


@dataclass
class PIDGains:
    kp: float
    ki: float
    kd: float


class PIDPolicy:
    """Reactive tracker on the current evidence box (see module docstring).

    Args:
        robot: limits.
        yaw_gains: PID on the box-centre error (0.5 - cx) in image widths -> omega / omega_max.
        forward_gains: PID on sqrt(target_area) - sqrt(area) -> vx / v_max.
        target_area: box-area set-point (fraction of the image).
        dead_band: |sqrt-area error| below which forward speed is zero.
        coast_steps: steps to keep the last command after losing the box.
        detector: ``frame -> (evidence [2], box [4])`` on the view; None reads the
            segmentation labels from ``info`` (privileged reference). If it (or, for a bound
            method, its object) has ``reset()``, :meth:`reset` calls it: a tracking detector's track
            starts with the episode. If it has ``describe(view, box)``, the first :meth:`act` of an
            episode calls it with the first view and ``info["box_target"]``: a re-identifying
            detector is told its target so.
    """

    name = "pid"

    def __init__(self, robot: RobotConfig, yaw_gains=PIDGains(2.4, 0.0, 0.4), forward_gains=PIDGains(8.0, 0.0, 1.0),
                 target_area: float = 0.04, dead_band: float = 0.015, coast_steps: int = 5, detector=None):
        self.robot, self.yaw_gains, self.forward_gains = robot, yaw_gains, forward_gains
        self.target_area, self.dead_band, self.coast_steps = target_area, dead_band, coast_steps
        self.detector = detector
        self.reset()

    def reset(self, seed: int = 0):
        # a tracking detector (or its bound read_frame) keeps the episode's last box: start it afresh too
        owner = getattr(self.detector, "__self__", self.detector)
        if callable(getattr(owner, "reset", None)):
            owner.reset()
        self.described = not callable(getattr(owner, "describe", None))
        self.integral = np.zeros(2)
        self.prev_error = None
        self.last_command = np.zeros(3)
        self.last_side = 1.0
        self.unseen = 0

    def act(self, obs, info) -> np.ndarray:
        if self.detector is None:
            evidence, box = info["evidence_any"], info["box_any"]
        else:
            if not self.described:  # the episode names its target: its box in the first view
                getattr(self.detector, "__self__", self.detector).describe(obs["rgb"], info["box_target"])
                self.described = True
            evidence, box = self.detector(obs["rgb"])
        box = np.asarray(box).reshape(4)
        h_vis, h_area = np.asarray(evidence).reshape(2)
        r = self.robot
        if h_vis <= 0:
            self.unseen += 1
            self.prev_error = None
            if self.unseen <= self.coast_steps:
                return self.last_command.astype(np.float32)
            return np.array([0.0, 0.0, 0.5 * r.omega_max * self.last_side], dtype=np.float32)
        self.unseen = 0
        cx = 0.5 * (box[0] + box[2])
        error = np.array([0.5 - cx, np.sqrt(self.target_area) - np.sqrt(h_area)])
        self.last_side = 1.0 if error[0] > 0 else -1.0
        d_error = np.zeros(2) if self.prev_error is None else (error - self.prev_error) / r.dt
        self.prev_error = error
        self.integral += error * r.dt
        g_y, g_f = self.yaw_gains, self.forward_gains
        yaw = g_y.kp * error[0] + g_y.ki * self.integral[0] + g_y.kd * d_error[0]
        fwd = g_f.kp * error[1] + g_f.ki * self.integral[1] + g_f.kd * d_error[1]
        if abs(error[1]) < self.dead_band:
            fwd = 0.0
        command = np.array([np.clip(fwd, -1, 1) * r.v_max, 0.0, np.clip(yaw, -1, 1) * r.omega_max])
        self.last_command = command
        return command.astype(np.float32)


class UniformRandomPolicy:
    """Uniform actions in the box."""

    name = "random"

    def __init__(self, robot: RobotConfig, seed: int = 0):
        self.robot = robot
        self.reset(seed)

    def reset(self, seed: int = 0):
        self.rng = np.random.default_rng([seed, 202])

    def act(self, obs, info) -> np.ndarray:
        high = self.robot.action_high
        return self.rng.uniform(-high, high).astype(np.float32)


def make_policy(name: str, robot: RobotConfig, **kwargs):
    """``"expert"``, ``"pid"`` or ``"random"`` by name."""
    table = {"expert": ExpertPolicy, "pid": PIDPolicy, "random": UniformRandomPolicy}
    if name not in table:
        raise ValueError(f"policy must be one of {sorted(table)}, got {name!r}")
    return table[name](robot, **kwargs)
