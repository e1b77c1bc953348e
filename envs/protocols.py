"""Seeded episode generators: where the humans walk, where the robot starts, what happens when.

An episode is an :class:`EpisodeSpec`, generated once at ``reset`` from the episode
seed: every human's whole trajectory (position, heading, gait phase per control step)
is precomputed, so a human's state at step ``t`` is a lookup, the simulator holds no
hidden random state during the episode, and a saved state restores exactly.

Protocols (``protocol=`` option of the task):

- ``standard``: the target starts 1.5-3 m in front of the robot, in view, and walks a
  collision-free path (A* on the occupancy grid around the obstacles, shortcut-smoothed)
  through random waypoints at a per-episode speed v in [0.4, 0.8] m/s; the speed of each
  step follows a smooth random process in [v/3, 1.2 v] (EVT-Bench resamples it per step
  in that range; we smooth it so the gait stays plausible).
- ``short_occlusion``: a standard walk in which the target jogs (2.0-2.6 m/s, people
  hurry round obstacles) for 1.5-3 s from a random step, so that it gets past the
  scene's own walls, doorways, shelves or wardrobes out of the following robot's sight.
  Kept only when the expert (below) loses line of sight for at least 3 steps within a
  window of at most 12 steps (0.6-2.4 s at dt = 0.2 s).
- ``long_occlusion``: either the same with a 3-6 s jog, or a loop round a free-standing
  block (the task's ``loop_block`` actor, 2.5 x 0.9 x 2.2 m): along its near side, round
  its near end, back along its far side and round its far end, jogging from the near
  end on. Kept when the expert loses line of sight for at least 15 steps within a window
  of at most 45 steps (3-9 s).
  Both occlusion windows may contain glimpses of up to ``GLIMPSE`` = 3 steps (the robot
  seeing down the block's far side as it rounds the near end), and must end with the
  target back in sight and the expert's episode still running.
- ``out_of_view``: after a straight lead-in the target dashes (2.4-3.0 m/s, 2-3.2 m)
  sideways and a little back, then walks on. Kept when the target's body leaves the
  field of view of the expert, which turns toward it as fast as the platform allows,
  for at least 2 steps. Window: those steps.
- ``distractor_crossing``: a look-alike of the target (same colours) walks across the
  line of sight between the expert and the target at a sampled step (15-60), through
  its midpoint, at 1.0-1.4 m/s. Window: the steps at which it is within 0.6 m of the
  robot-target segment around its closest pass (which must come within 0.3 m).

Windows are measured, not assumed: the generator *rehearses* the episode with the
noise-free privileged expert on the task's own planar dynamics
(:class:`~cstwm_envs.world.PlanarWorld`, the code the task steps, with float32 actions
as the task hands them to a policy), first with the target alone and then with every
human, and keeps the episode only when the event happens there as stated. Running the
expert without exploration noise in the task therefore reproduces the
rehearsal exactly (tested), and the tests check on the rendered frames that the target
has no evidence box while occluded / out of view. Sight is geometric
(:meth:`~cstwm_envs.world.PlanarWorld.target_line_of_sight`,
:meth:`~cstwm_envs.world.PlanarWorld.target_in_fov`). A rehearsal in which the expert
collides or loses the target is rejected. Event windows are ``(name, first_step,
last_step)``, inclusive, and go to ``info``. A noisy logging expert or another policy
sees the same scenery but its own event.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cstwm_envs.geometry import Box, ObstacleMap, path_length, point_along_path, resample_path
from cstwm_envs.metrics import MetricThresholds
from cstwm_envs.policies import ExplorationNoise
from cstwm_envs.robot import RobotConfig
from cstwm_envs.scenes import EYE_LINE, Scene
from cstwm_envs.world import HUMAN_RADIUS, PlanarWorld, turn_toward

PROTOCOLS = ("standard", "short_occlusion", "long_occlusion", "out_of_view", "distractor_crossing")
PATH_CLEARANCE = 0.45          # humans keep this far from obstacles
JOG_SPEED = (2.0, 2.6)         # the occlusion protocols: the target's jogging speed (m/s)
DASH_SPEED = (2.4, 3.0)        # out_of_view: the target's sideways dash (m/s)
# Hidden steps of the expert's rehearsal (min hidden, max window length) of each occlusion protocol.
OCCLUSION_WINDOWS = {"short_occlusion": (3, 12), "long_occlusion": (15, 45)}
GLIMPSE = 3                    # an occlusion window may contain glimpses of up to this many steps
OUT_OF_VIEW_STEPS = 2          # out_of_view: the target leaves the expert's view for at least this many steps
CROSSING_STEPS = (15, 60)      # distractor_crossing: the crossing happens in this step range
ATTEMPTS = {"standard": 400, "short_occlusion": 400, "long_occlusion": 400, "out_of_view": 400,
            "distractor_crossing": 100}
# Per-episode occluders, name -> half sizes (m); the task builds one kinematic actor of each.
LOOP_BLOCK = (1.25, 0.45)      # the free-standing block the long occlusion loops round
OCCLUDERS = {"loop_block": LOOP_BLOCK}
OCCLUDER_HEIGHT = 2.2

class EpisodeGenerationError(RuntimeError):
    """The protocol's maneuver does not fit in this scene (the task then tries the next scene)."""


PALETTE = np.array([
    [0.85, 0.15, 0.12], [0.12, 0.35, 0.8], [0.1, 0.6, 0.25], [0.9, 0.7, 0.1], [0.55, 0.2, 0.65],
    [0.95, 0.45, 0.1], [0.1, 0.65, 0.7], [0.15, 0.15, 0.18], [0.92, 0.92, 0.9], [0.6, 0.35, 0.2],
])


@dataclass
class HumanTrack:
    """A human's whole episode: arrays over control steps 0..T (T = max_episode_steps)."""

    xy: np.ndarray          # [T+1, 2]
    yaw: np.ndarray         # [T+1]
    phase: np.ndarray       # [T+1] gait phase (rad)
    progress: np.ndarray    # [T+1] arc length walked (m)
    finished: np.ndarray    # [T+1] bool, reached the end of its path
    path: np.ndarray        # [K, 2] waypoints of its path (for maps)
    speeds: np.ndarray      # [T] nominal walking speed of each step (m/s), 0 while waiting
    shirt_rgb: tuple
    trouser_rgb: tuple


@dataclass
class EpisodeSpec:
    protocol: str
    scene_seed: int
    episode_seed: int
    robot_start: np.ndarray                 # [3] world pose
    target: HumanTrack
    distractors: list[HumanTrack]
    occluders: dict[str, Box] = field(default_factory=dict)   # "corner_block" / "wall_panel" -> placed box
    events: list[tuple[str, int, int]] = field(default_factory=list)
    target_speed: float = 0.0

    @property
    def tracks(self) -> list[HumanTrack]:
        return [self.target] + self.distractors

    def obstacle_map(self, scene: Scene) -> ObstacleMap:
        """Static obstacles of the scene plus this episode's occluders."""
        return with_occluders(scene.obstacle_map, self.occluders)

    def world(self, scene: Scene, robot: RobotConfig, noise_std: float = 0.0, burst_prob: float = 0.0,
              raw_bursts: bool = False, walk_prob: float = 0.0) -> PlanarWorld:
        """The episode's planar world at step 0 (what the task steps and renders); with
        exploration noise of the expert seeded by the episode seed if ``noise_std``, ``burst_prob``
        or ``walk_prob`` is set (``raw_bursts``, ``walk_prob``: of :class:`~cstwm_envs.policies.ExplorationNoise`)."""
        tracks = self.tracks
        noise = None
        if noise_std > 0 or burst_prob > 0 or walk_prob > 0:
            noise = ExplorationNoise(robot.action_high, noise_std, burst_prob, seed=self.episode_seed,
                                     raw_bursts=raw_bursts, walk_prob=walk_prob)
        return PlanarWorld(robot, self.obstacle_map(scene), self.robot_start, [t.path for t in tracks],
                           [t.speeds for t in tracks], [t.yaw[0] for t in tracks], noise=noise)


def with_occluders(obstacles: ObstacleMap, occluders: dict) -> ObstacleMap:
    if not occluders:
        return obstacles
    return ObstacleMap(boxes=list(obstacles.boxes) + list(occluders.values()), cylinders=obstacles.cylinders,
                       bounds=obstacles.bounds)


@dataclass
class Rehearsal:
    """The noise-free expert's run of an episode on the planar world, steps 0..L."""

    robot_xy: np.ndarray     # [L+1, 2]
    humans_xy: np.ndarray    # [L+1, N, 2]
    clear: np.ndarray        # [L+1] bool, :meth:`PlanarWorld.target_line_of_sight`
    in_fov: np.ndarray       # [L+1] bool, :meth:`PlanarWorld.target_in_fov`
    failed: bool             # the expert's episode would have ended (contact or lost)


def rehearse(world: PlanarWorld, steps: int) -> Rehearsal:
    """Run the noise-free expert for ``steps`` control steps on ``world`` (modified in place)."""
    robot_xy, humans_xy, clear, in_fov, failed = [], [], [], [], False
    lost_steps = MetricThresholds().lost_steps
    for t in range(steps + 1):
        if t > 0:
            # float32, as the task hands the expert's command to a policy: the rehearsal is then exact
            world.step(world.expert_action().astype(np.float32))
            failed |= world.contact or world.lost_steps > lost_steps
        robot_xy.append(world.robot_pose[:2].copy())
        humans_xy.append(world.human_positions())
        clear.append(world.target_line_of_sight())
        in_fov.append(world.target_in_fov())
    return Rehearsal(np.array(robot_xy), np.array(humans_xy), np.array(clear), np.array(in_fov), failed)


STRIDE = 1.1         # metres per gait cycle


def speed_profile(rng, v: float, steps: int) -> np.ndarray:
    """Smooth random walking speeds [steps] in [v/3, 1.2 v] (an AR(1) process, clipped)."""
    out = np.empty(steps)
    s = v
    for t in range(steps):
        s = 0.85 * s + 0.15 * v + rng.normal(0.0, 0.12 * v)
        s = float(np.clip(s, v / 3.0, 1.2 * v))
        out[t] = s
    return out


def make_track(path: np.ndarray, speeds: np.ndarray, dt: float, shirt, trouser, start_delay: int = 0,
               stride: float = STRIDE) -> HumanTrack:
    """Walk ``path`` [K,2] with per-step ``speeds`` [T] (m/s); returns arrays over T+1 steps.

    The heading follows the path direction, turned at most ``MAX_TURN_RATE`` so corners
    look like turns, not snaps. ``start_delay`` steps of standing still come first. These
    arrays are the *nominal* walk (a human never blocked by the robot); the task walks the
    same path and speeds but lets a human wait while the robot stands in its way.
    """
    steps = len(speeds)
    ds = speeds * dt
    ds[:start_delay] = 0.0
    s = np.concatenate([[0.0], np.cumsum(ds)])
    length = path_length(path)
    s = np.minimum(s, length)
    xy, heading = point_along_path(path, s)
    yaw = np.empty(steps + 1)
    yaw[0] = heading[0]
    for t in range(1, steps + 1):
        yaw[t] = turn_toward(yaw[t - 1], heading[t], dt)
    return HumanTrack(xy=xy, yaw=yaw, phase=2 * np.pi * s / stride, progress=s, finished=s >= length - 1e-6,
                      path=np.asarray(path, dtype=np.float64), speeds=ds / dt, shirt_rgb=shirt, trouser_rgb=trouser)



def random_path(obstacles: ObstacleMap, rng, start: np.ndarray, min_length: float, first_heading=None,
                max_waypoints: int = 8) -> np.ndarray:
    """A collision-free path from ``start`` through random waypoints, at least ``min_length`` long."""
    points = [np.asarray(start, dtype=np.float64)]
    total = 0.0
    for _ in range(max_waypoints * 4):
        if total >= min_length or len(points) > max_waypoints:
            break
        goal = obstacles.sample_free_point(rng, PATH_CLEARANCE + 0.05)
        if np.linalg.norm(goal - points[-1]) < 2.0:
            continue
        if first_heading is not None and len(points) == 1:
            d = goal - points[0]
            if np.cos(math.atan2(d[1], d[0]) - first_heading) < 0.3:
                continue
        leg = obstacles.plan_path(points[-1], goal, inflate=PATH_CLEARANCE, resolution=0.1)
        if leg is None:
            continue
        points += list(leg[1:])
        total += path_length(leg)
    return np.asarray(points)


def hidden_runs(visible: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs (first, last) inclusive of False in a bool array."""
    runs, start = [], None
    for t, v in enumerate(visible):
        if not v and start is None:
            start = t
        if v and start is not None:
            runs.append((start, t - 1))
            start = None
    if start is not None:
        runs.append((start, len(visible) - 1))
    return runs


def merged_runs(hidden: np.ndarray, glimpse: int) -> list[tuple[int, int]]:
    """Runs (first, last) of True in ``hidden`` [L], merging runs separated by at most ``glimpse`` False."""
    out: list[tuple[int, int]] = []
    for a, b in hidden_runs(~np.asarray(hidden, dtype=bool)):
        if out and a - out[-1][1] - 1 <= glimpse:
            out[-1] = (out[-1][0], b)
        else:
            out.append((a, b))
    return out


class EpisodeGenerator:
    """Builds :class:`EpisodeSpec` s for one scene.

    Args:
        scene: the scene (from :func:`~cstwm_envs.scenes.make_scene`).
        robot: the robot config (dt, radius).
        max_steps: episode length T.
        num_distractors: other humans (0-3).
    """

    def __init__(self, scene: Scene, robot: RobotConfig, max_steps: int, num_distractors: int):
        self.scene, self.robot, self.max_steps, self.num_distractors = scene, robot, max_steps, num_distractors

    def generate(self, protocol: str, episode_seed: int) -> EpisodeSpec:
        """The episode of ``episode_seed``: the target's walk (the protocol's maneuver), the robot's start,
        the distractors, and the event windows measured on a rehearsal with the noise-free expert.

        Raises:
            EpisodeGenerationError: when no maneuver fits this scene within the attempt budget.
        """
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        if protocol == "distractor_crossing" and self.num_distractors < 1:
            raise ValueError("protocol 'distractor_crossing' needs num_distractors >= 1")
        rng = np.random.default_rng([int(episode_seed), PROTOCOLS.index(protocol), 11])
        shirt, trouser = self._colours(rng)
        maneuver = getattr(self, "_" + protocol)
        for _ in range(ATTEMPTS[protocol]):
            v = float(rng.uniform(0.4, 0.8))
            made = maneuver(rng, speed_profile(rng, v, self.max_steps), shirt, trouser)
            if made is None:
                continue
            target, robot_start, occluders, horizon = made
            spec = EpisodeSpec(protocol, self.scene.seed, int(episode_seed), robot_start, target, [], occluders,
                               target_speed=v)
            if protocol == "standard":  # no event: nothing to rehearse
                self._add_distractors(rng, spec, shirt, trouser, follower=None)
                return spec
            # the target alone first (cheap, and most maneuvers fail here), then with every human
            alone = self._rehearse(spec, horizon, with_distractors=False)
            if self._events(spec, alone) is None:
                continue
            if not self._add_distractors(rng, spec, shirt, trouser, alone.robot_xy):
                continue
            events = self._events(spec, self._rehearse(spec, horizon)) if spec.distractors else self._events(spec, alone)
            if events is not None:
                spec.events = events
                return spec
        raise EpisodeGenerationError(f"could not generate a {protocol} episode in scene {self.scene.family}/{self.scene.seed}")

    # -- helpers ------------------------------------------------------------------------
    def _colours(self, rng, avoid=None):
        idx = rng.permutation(len(PALETTE))
        if avoid is not None:
            idx = [i for i in idx if np.abs(PALETTE[i] - np.asarray(avoid)).sum() > 0.3]
        return tuple(PALETTE[idx[0]]), tuple(PALETTE[idx[1]] * 0.8)

    def _robot_behind(self, rng, obstacles, start, heading):
        """Robot start 1.5-3 m behind the target, facing it, clear and with line of sight."""
        for _ in range(30):
            d = rng.uniform(1.5, 3.0)
            ang = heading + math.pi + rng.uniform(-0.5, 0.5)
            p = start + d * np.array([math.cos(ang), math.sin(ang)])
            if obstacles.signed_distance(p[None])[0] < self.robot.radius + 0.2:
                continue
            if not obstacles.line_of_sight(p[None], start[None], EYE_LINE)[0]:
                continue
            # the robot's first stretch of trail (to the target's start) must be drivable
            if np.any(obstacles.signed_distance(resample_path(np.stack([p, start]), 0.05)) < self.robot.radius + 0.15):
                continue
            yaw = math.atan2(start[1] - p[1], start[0] - p[0])
            return np.array([p[0], p[1], yaw])
        return None

    def _rehearse(self, spec: EpisodeSpec, steps: int, with_distractors: bool = True) -> Rehearsal:
        world = spec.world(self.scene, self.robot)
        if not with_distractors:
            world = PlanarWorld(self.robot, world.obstacles, spec.robot_start, world.paths[:1], world.speeds[:1],
                                world.human_yaw[:1])
        return rehearse(world, min(steps, self.max_steps))

    def _add_distractors(self, rng, spec: EpisodeSpec, shirt, trouser, follower: np.ndarray | None) -> bool:
        """Add the distractors to ``spec``; ``follower`` [L+1, 2] is the rehearsed expert's path (used by
        the crossing only). False when the crossing cannot be placed."""
        obstacles = spec.obstacle_map(self.scene)
        crossing = spec.protocol == "distractor_crossing"
        for i in range(self.num_distractors):
            look_alike = (crossing and i == 0) or rng.random() < 0.3
            colours = (shirt, trouser) if look_alike else self._colours(rng, avoid=shirt)
            if crossing and i == 0:
                track = self._crossing_track(rng, spec, follower, colours, obstacles)
                if track is None:
                    return False
            else:
                start = obstacles.sample_free_point(rng, PATH_CLEARANCE + 0.1)
                dv = float(rng.uniform(0.4, 0.9))
                # enough waypoints to walk the whole episode: a person standing in a doorway blocks it
                path = random_path(obstacles, rng, start, dv * self.robot.dt * self.max_steps, max_waypoints=24)
                track = make_track(path, speed_profile(rng, dv, self.max_steps), self.robot.dt, *colours)
            spec.distractors.append(track)
        return True

    def _events(self, spec: EpisodeSpec, r: Rehearsal) -> list[tuple[str, int, int]] | None:
        """The protocol's event window, measured on ``r``, a rehearsal of the episode's start with the
        noise-free expert; None when the event does not happen as the protocol requires."""
        protocol = spec.protocol
        if protocol == "standard":
            return []
        if r.failed:
            return None
        walking = ~spec.target.finished[: len(r.clear)]
        if protocol in OCCLUSION_WINDOWS:
            lo, hi = OCCLUSION_WINDOWS[protocol]
            runs = [w for w in merged_runs(~r.clear, GLIMPSE) if w[1] - w[0] >= 1]
            if len(runs) != 1:
                return None
            first, last = runs[0]
            hidden = int((~r.clear[first:last + 1]).sum())
            # one window, the target walking through it, visible before it and again after it
            if not (lo <= hidden and last - first + 1 <= hi and first >= 3 and walking[last]
                    and last < len(r.clear) - 1):
                return None
            return [(protocol, first, last)]
        if protocol == "out_of_view":
            runs = [w for w in merged_runs(~r.in_fov, 1) if w[0] >= 3]
            if len(runs) != 1 or runs[0][1] - runs[0][0] + 1 < OUT_OF_VIEW_STEPS or runs[0][1] >= len(r.in_fov) - 1:
                return None
            return [(protocol, *runs[0])]
        if len(spec.distractors) == 0:  # distractor_crossing, before the crosser is placed
            return []
        # the crosser's pass within 0.6 m of the robot-target segment that comes closest (within 0.3 m)
        gap = _segment_distance(r.humans_xy[:, 1], r.robot_xy, r.humans_xy[:, 0])
        closest = int(np.argmin(gap))
        if gap[closest] > 0.3:
            return None
        first, last = closest, closest
        while first > 0 and gap[first - 1] < 0.6:
            first -= 1
        while last < len(gap) - 1 and gap[last + 1] < 0.6:
            last += 1
        return None if first < 3 else [(protocol, first, last)]

    def _standard(self, rng, speeds, shirt, trouser):
        obstacles = self.scene.obstacle_map
        start = obstacles.sample_free_point(rng, PATH_CLEARANCE + 0.1)
        heading = float(rng.uniform(-math.pi, math.pi))
        path = random_path(obstacles, rng, start, float(speeds.sum() * self.robot.dt), first_heading=heading)
        if len(path) < 2:
            return None
        d0 = path[1] - path[0]
        robot_start = self._robot_behind(rng, obstacles, start, math.atan2(d0[1], d0[0]))
        if robot_start is None:
            return None
        return make_track(path, speeds, self.robot.dt, shirt, trouser), robot_start, {}, CROSSING_STEPS[1] + 25

    def _local_frame(self, rng):
        """A random origin and an axis-aligned (jittered) direction for a maneuver."""
        origin = self.scene.obstacle_map.sample_free_point(rng, 1.0)
        u = rng.integers(4) * math.pi / 2 + rng.uniform(-0.15, 0.15)
        side = 1.0 if rng.random() < 0.5 else -1.0
        ex = np.array([math.cos(u), math.sin(u)])
        ey = side * np.array([-math.sin(u), math.cos(u)])
        return origin, u, ex, ey

    def _place_maneuver(self, rng, local_path, occluders):
        """Check a maneuver's local path and occluders against the scene; place the robot behind it.

        Returns (obstacles with the occluders, robot start) or None when it does not fit.
        """
        obstacles = self.scene.obstacle_map
        for box in occluders.values():  # occluders stand clear of the scene's own obstacles
            if np.any(obstacles.signed_distance(_box_corners(box)) < 0.1):
                return None
        full = with_occluders(obstacles, occluders)
        if np.any(full.signed_distance(resample_path(local_path, 0.05)) < PATH_CLEARANCE):
            return None
        d0 = local_path[1] - local_path[0]
        robot_start = self._robot_behind(rng, full, local_path[0], math.atan2(d0[1], d0[0]))
        return None if robot_start is None else (full, robot_start)

    def _finish_path(self, rng, speeds, shirt, trouser, local_path, obstacles):
        """The maneuver followed by random waypoints for the rest of the episode."""
        rest = random_path(obstacles, rng, local_path[-1],
                           max(0.0, speeds.sum() * self.robot.dt - path_length(local_path)))
        return make_track(np.concatenate([local_path, rest[1:]]), speeds, self.robot.dt, shirt, trouser)

    def _hurry(self, rng, speeds, first_step: int, distance: float, speed_range=JOG_SPEED):
        """``speeds`` with a jog at a sampled speed over ``distance`` metres from ``first_step``."""
        speeds = speeds.copy()
        jog = float(rng.uniform(*speed_range))
        last = min(len(speeds), first_step + int(math.ceil(distance / (jog * self.robot.dt))))
        speeds[first_step:last] = jog
        return speeds, last

    def _jog_behind_scenery(self, rng, speeds, shirt, trouser, jog_seconds):
        """A standard walk with a jog of ``jog_seconds`` (s) from a random step: past the scene's own walls,
        shelves and doorways the target then gets out of the following expert's sight (checked later)."""
        made = self._standard(rng, speeds, shirt, trouser)
        if made is None:
            return None
        track, robot_start, _, _ = made
        first = int(rng.integers(10, 40))
        seconds = float(rng.uniform(*jog_seconds))
        speeds, last = self._hurry(rng, track.speeds, first, seconds * JOG_SPEED[0])
        return make_track(track.path, speeds, self.robot.dt, shirt, trouser), robot_start, {}, last + 45

    def _short_occlusion(self, rng, speeds, shirt, trouser):
        return self._jog_behind_scenery(rng, speeds, shirt, trouser, (1.5, 3.0))

    def _long_occlusion(self, rng, speeds, shirt, trouser):
        if rng.random() < 0.5:
            return self._jog_behind_scenery(rng, speeds, shirt, trouser, (3.0, 6.0))
        # A loop round a free-standing block: along its near side, round its near end, back along
        # its far side and round its far end, jogging from the near end on.
        origin, u, ex, ey = self._local_frame(rng)
        lead = rng.uniform(1.5, 3.0)
        hx, hy = LOOP_BLOCK
        gap = rng.uniform(0.45, 0.55)
        width = 2 * (gap + hy)
        far = origin - (2 * hx + gap) * ex
        local = np.stack([origin - lead * ex, origin + gap * ex, origin + gap * ex + width * ey,
                          far + width * ey, far, far - ey])
        occluders = {"loop_block": Box(tuple(origin - hx * ex + (gap + hy) * ey), LOOP_BLOCK, float(u), OCCLUDER_HEIGHT)}
        placed = self._place_maneuver(rng, local, occluders)
        if placed is None:
            return None
        full, robot_start = placed
        first = int(np.searchsorted(np.cumsum(speeds * self.robot.dt), lead)) + 1
        speeds, last = self._hurry(rng, speeds, first, path_length(local[1:5]))
        return self._finish_path(rng, speeds, shirt, trouser, local, full), robot_start, occluders, last + 45

    def _out_of_view(self, rng, speeds, shirt, trouser):
        # After a straight lead-in the target dashes to one side and slightly back, then walks on.
        origin, u, ex, ey = self._local_frame(rng)
        lead = rng.uniform(1.5, 3.0)
        angle = rng.uniform(1.6, 2.2)   # dash direction from the heading (rad), toward ey
        dash = float(rng.uniform(2.0, 3.2))
        direction = math.cos(angle) * ex + math.sin(angle) * ey
        end = origin + dash * direction
        onward = math.cos(angle - 1.2) * ex + math.sin(angle - 1.2) * ey
        local = np.stack([origin - lead * ex, origin, end, end + 1.5 * onward])
        first = int(np.searchsorted(np.cumsum(speeds * self.robot.dt), lead)) + 1
        speeds, last = self._hurry(rng, speeds, first, dash, DASH_SPEED)
        if last >= len(speeds) - 10:
            return None
        placed = self._place_maneuver(rng, local, {})
        if placed is None:
            return None
        obstacles, robot_start = placed
        return self._finish_path(rng, speeds, shirt, trouser, local, obstacles), robot_start, {}, last + 25

    def _distractor_crossing(self, rng, speeds, shirt, trouser):
        return self._standard(rng, speeds, shirt, trouser)

    def _crossing_track(self, rng, spec: EpisodeSpec, follower: np.ndarray, colours, obstacles) -> HumanTrack | None:
        """A look-alike that crosses the line of sight from the rehearsed expert ``follower`` [L+1, 2]
        to the target at a sampled step, through its midpoint, at 1.0-1.4 m/s."""
        dt = self.robot.dt
        target_xy = spec.target.xy
        for _ in range(20):
            t_cross = int(rng.integers(CROSSING_STEPS[0], min(CROSSING_STEPS[1], len(follower) - 1)))
            mid = 0.5 * (follower[t_cross] + target_xy[t_cross])
            los = target_xy[t_cross] - follower[t_cross]
            if np.linalg.norm(los) < 0.8:
                continue
            normal = np.array([-los[1], los[0]]) / np.linalg.norm(los) * (1 if rng.random() < 0.5 else -1)
            half = rng.uniform(1.3, 2.5)
            a, b = mid - half * normal, mid + half * normal
            if np.any(obstacles.signed_distance(resample_path(np.stack([a, b]), 0.05)) < HUMAN_RADIUS + 0.1):
                continue
            speed = rng.uniform(1.0, 1.4)
            delay = t_cross - int(round(half / (speed * dt)))
            if delay < 1:
                continue
            rest = random_path(obstacles, rng, b, speed * dt * self.max_steps)
            path = np.concatenate([np.stack([a, b]), rest[1:]])
            return make_track(path, np.full(self.max_steps, speed), dt, *colours, start_delay=delay)
        return None


def _segment_distance(p, a, b):
    """Distance [T] from points p [T,2] to segments a->b [T,2]."""
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def _box_corners(box: Box) -> np.ndarray:
    hx, hy = box.half_size
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    local = np.array([[hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy], [0, 0]])
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(box.center)
