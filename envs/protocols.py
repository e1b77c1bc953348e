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
- ``short_occlusion``: the target walks round a corner formed by a tall block placed on
  the inside of a 90 degree turn. Seen from a robot that follows well, the target is
  hidden for a short window: the generator keeps an episode only when the ideal
  follower (see below) loses line of sight for 3-12 steps (0.6-2.4 s at dt = 0.2 s).
- ``long_occlusion``: the target makes a U-turn round the end of a long wall panel and
  hurries (1.4-1.7 m/s) back along its far side: hidden for 15-45 steps (3-9 s) from
  the ideal follower.
- ``out_of_view``: after a straight lead-in the target side-steps fast (1.7-2.2 m/s for
  1.2-1.8 s) perpendicular to its heading, leaving the camera's field of view of a robot
  that does not turn at once, then walks on. Window: the fast move plus 5 steps.
- ``distractor_crossing``: a look-alike of the target (same colours) walks across the
  line of sight between the ideal follower and the target, through the midpoint, at
  1.0-1.4 m/s. Window: the steps at which it is within 0.6 m of that line of sight.

The *ideal follower* is a point that walks the target's own trail a fixed arc length
(``FOLLOW_LAG`` = 2.0 m) behind it, at most at 0.8 v_max, and looks at it; the privileged ``expert`` policy
does the same with the robot's limits, so the windows are what a good tracker sees.
Event windows are ``(name, first_step, last_step)``, inclusive, and go to ``info``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cstwm_envs.geometry import Box, ObstacleMap, path_length, point_along_path, resample_path
from cstwm_envs.robot import RobotConfig, wrap_angle
from cstwm_envs.scenes import EYE_LINE, Scene

PROTOCOLS = ("standard", "short_occlusion", "long_occlusion", "out_of_view", "distractor_crossing")
HUMAN_RADIUS = 0.25
PATH_CLEARANCE = 0.45          # humans keep this far from obstacles
FOLLOW_LAG = 2.0               # arc length (m) behind the target of the ideal follower / expert
FOLLOWER_SPEED = 0.8           # the ideal follower moves at most at this fraction of v_max
HURRY_SPEED = (1.4, 1.7)       # long occlusion: the target's speed behind the panel (m/s)
OCCLUSION_WINDOWS = {"short_occlusion": (3, 12), "long_occlusion": (15, 45)}
# Fixed sizes of the per-episode occluders (the task builds one actor of each).
CORNER_BLOCK = (0.8, 0.8)      # half sizes of the block on the inside of a corner
WALL_PANEL = (2.0, 0.15)       # half sizes of the panel of a U-turn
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

    def obstacle_map(self, scene: Scene) -> ObstacleMap:
        """Static obstacles of the scene plus this episode's occluders."""
        if not self.occluders:
            return scene.obstacle_map
        m = scene.obstacle_map
        return ObstacleMap(boxes=list(m.boxes) + list(self.occluders.values()), cylinders=m.cylinders, bounds=m.bounds)


MAX_TURN_RATE = 3.0  # rad/s, how fast a walking human's body turns toward its path direction
STRIDE = 1.1         # metres per gait cycle


def turn_toward(yaw, heading, dt):
    """Yaw after turning at most MAX_TURN_RATE * dt from ``yaw`` toward ``heading``."""
    step = MAX_TURN_RATE * dt
    return wrap_angle(yaw + np.clip(wrap_angle(heading - yaw), -step, step))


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


def ideal_follower(target_xy: np.ndarray, trail_prefix: np.ndarray, lag: float = FOLLOW_LAG,
                   max_step: float = np.inf) -> np.ndarray:
    """Positions [T+1, 2] of a point that walks the target's trail ``lag`` metres behind it.

    ``trail_prefix`` [K, 2] is the stretch from the robot start to the target start, so
    the follower has a trail to walk before the target has walked ``lag`` metres. It
    advances at most ``max_step`` metres per step (a robot's speed limit), so a target
    that hurries away opens a larger gap.
    """
    trail = np.concatenate([trail_prefix, target_xy], axis=0)
    dense = resample_path(trail, 0.02)
    s_trail = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    s_prefix = path_length(trail_prefix)
    target_s = s_prefix + np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(target_xy, axis=0), axis=1))])
    goal = np.clip(target_s - lag, 0.0, s_trail[-1])
    arc = np.empty_like(goal)
    arc[0] = goal[0]
    for t in range(1, len(goal)):
        arc[t] = min(goal[t], arc[t - 1] + max_step)
    xy, _ = point_along_path(dense, arc)
    return xy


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
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        if protocol == "distractor_crossing" and self.num_distractors < 1:
            raise ValueError("protocol 'distractor_crossing' needs num_distractors >= 1")
        rng = np.random.default_rng([int(episode_seed), PROTOCOLS.index(protocol), 11])
        shirt, trouser = self._colours(rng)
        for _ in range(400):
            v = float(rng.uniform(0.4, 0.8))
            speeds = speed_profile(rng, v, self.max_steps)
            made = getattr(self, "_" + protocol)(rng, speeds, shirt, trouser)
            if made is not None:
                spec_target, robot_start, occluders, events, prefix = made
                break
        else:
            raise EpisodeGenerationError(f"could not generate a {protocol} episode in scene {self.scene.family}/{self.scene.seed}")
        spec = EpisodeSpec(protocol, self.scene.seed, int(episode_seed), robot_start, spec_target, [], occluders,
                           events, target_speed=v)
        obstacles = spec.obstacle_map(self.scene)
        crossing = protocol == "distractor_crossing"
        for i in range(self.num_distractors):
            look_alike = (crossing and i == 0) or rng.random() < 0.3
            colours = (shirt, trouser) if look_alike else self._colours(rng, avoid=shirt)
            if crossing and i == 0:
                track, window = self._crossing_track(rng, spec, prefix, colours, obstacles)
                spec.events.append(("distractor_crossing", *window))
            else:
                start = obstacles.sample_free_point(rng, PATH_CLEARANCE + 0.1)
                dv = float(rng.uniform(0.4, 0.9))
                path = random_path(obstacles, rng, start, dv * self.robot.dt * self.max_steps)
                track = make_track(path, speed_profile(rng, dv, self.max_steps), self.robot.dt, *colours)
            spec.distractors.append(track)
        return spec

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

    def _visible_from_follower(self, track: HumanTrack, robot_start, obstacles) -> np.ndarray:
        prefix = np.stack([robot_start[:2], track.xy[0]])
        follower = ideal_follower(track.xy, prefix, max_step=FOLLOWER_SPEED * self.robot.v_max * self.robot.dt)
        return obstacles.line_of_sight(follower, track.xy, EYE_LINE), prefix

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
        track = make_track(path, speeds, self.robot.dt, shirt, trouser)
        return track, robot_start, {}, [], np.stack([robot_start[:2], start])

    def _local_frame(self, rng):
        """A random origin and an axis-aligned (jittered) direction for a maneuver."""
        origin = self.scene.obstacle_map.sample_free_point(rng, 1.0)
        u = rng.integers(4) * math.pi / 2 + rng.uniform(-0.15, 0.15)
        side = 1.0 if rng.random() < 0.5 else -1.0
        ex = np.array([math.cos(u), math.sin(u)])
        ey = side * np.array([-math.sin(u), math.cos(u)])
        return origin, u, ex, ey, side

    def _place_maneuver(self, rng, local_path, occluders):
        """Check a maneuver's local path and occluders against the scene; place the robot behind it.

        Returns (obstacles with the occluders, robot start) or None when it does not fit.
        """
        obstacles = self.scene.obstacle_map
        for box in occluders.values():  # occluders stand clear of the scene's own obstacles
            if np.any(obstacles.signed_distance(_box_corners(box)) < 0.1):
                return None
        full = ObstacleMap(boxes=list(obstacles.boxes) + list(occluders.values()),
                           cylinders=obstacles.cylinders, bounds=obstacles.bounds)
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

    def _occlusion(self, rng, speeds, shirt, trouser, protocol):
        origin, u, ex, ey, side = self._local_frame(rng)
        lead = rng.uniform(1.5, 3.0)
        if protocol == "short_occlusion":
            # Corner at origin: walk along ex, turn towards ey; the block fills the inside of the turn.
            margin = rng.uniform(0.45, 0.6)
            hx, hy = CORNER_BLOCK
            centre = origin - (margin + hx) * ex + (margin + hy) * ey
            local = np.stack([origin - lead * ex, origin, origin + rng.uniform(2.5, 3.5) * ey])
            occluders = {"corner_block": Box(tuple(centre), CORNER_BLOCK, float(u), OCCLUDER_HEIGHT)}
        else:
            # U-turn round the end of a panel lying along ex, on the ey side of the first leg.
            gap = rng.uniform(0.5, 0.6)
            hx, hy = WALL_PANEL
            centre = origin - hx * ex + (gap + hy) * ey
            width = 2 * (gap + hy)
            local = np.stack([origin - lead * ex, origin + 0.5 * ex, origin + 0.5 * ex + width * ey,
                              origin - rng.uniform(3.0, 4.5) * ex + width * ey])
            occluders = {"wall_panel": Box(tuple(centre), WALL_PANEL, float(u), OCCLUDER_HEIGHT)}
        placed = self._place_maneuver(rng, local, occluders)
        if placed is None:
            return None
        full, robot_start = placed
        if protocol == "long_occlusion":  # it hurries from the panel's end until the end of the maneuver
            speeds = speeds.copy()
            walked = np.cumsum(speeds * self.robot.dt)
            first = int(np.searchsorted(walked, lead)) + 1
            last = first + int(path_length(local[1:]) / (HURRY_SPEED[1] * self.robot.dt))
            speeds[first:last] = rng.uniform(*HURRY_SPEED)
        # The hidden window depends only on the maneuver: check it before planning the rest.
        local_track = make_track(local, speeds, self.robot.dt, shirt, trouser)
        walking = ~local_track.finished
        visible, prefix = self._visible_from_follower(local_track, robot_start, full)
        lo, hi = OCCLUSION_WINDOWS[protocol]
        runs = [r for r in hidden_runs(visible) if r[0] > 0]
        # exactly one hidden window, over before the maneuver ends (the rest is planned later)
        if len(runs) != 1 or not lo <= runs[0][1] - runs[0][0] + 1 <= hi or not walking[runs[0][1]]:
            return None
        track = self._finish_path(rng, speeds, shirt, trouser, local, full)
        return track, robot_start, occluders, [(protocol, *runs[0])], prefix

    def _short_occlusion(self, rng, speeds, shirt, trouser):
        return self._occlusion(rng, speeds, shirt, trouser, "short_occlusion")

    def _long_occlusion(self, rng, speeds, shirt, trouser):
        return self._occlusion(rng, speeds, shirt, trouser, "long_occlusion")

    def _out_of_view(self, rng, speeds, shirt, trouser):
        origin, u, ex, ey, side = self._local_frame(rng)
        lead = rng.uniform(2.0, 3.0)
        fast_speed, fast_time = rng.uniform(1.7, 2.2), rng.uniform(1.2, 1.8)
        dt = self.robot.dt
        fast_steps = int(round(fast_time / dt))
        local = np.stack([origin - lead * ex, origin, origin + fast_speed * fast_time * ey,
                          origin + fast_speed * fast_time * ey + 1.5 * ex])
        speeds = speeds.copy()
        # steps to walk the lead-in at the sampled speeds, then the fast side-step
        start = int(np.searchsorted(np.cumsum(speeds * dt), lead)) + 1
        if start + fast_steps >= len(speeds) - 10:
            return None
        speeds[start:start + fast_steps] = fast_speed
        placed = self._place_maneuver(rng, local, {})
        if placed is None:
            return None
        obstacles, robot_start = placed
        track = self._finish_path(rng, speeds, shirt, trouser, local, obstacles)
        return track, robot_start, {}, [("out_of_view", start, start + fast_steps + 5)], np.stack([robot_start[:2], track.xy[0]])

    def _distractor_crossing(self, rng, speeds, shirt, trouser):
        return self._standard(rng, speeds, shirt, trouser)

    def _crossing_track(self, rng, spec: EpisodeSpec, prefix, colours, obstacles):
        """A look-alike that crosses the follower-target line of sight at a sampled step."""
        follower = ideal_follower(spec.target.xy, prefix)
        dt = self.robot.dt
        for _ in range(200):
            t_cross = int(rng.integers(15, max(16, min(60, self.max_steps - 20))))
            mid = 0.5 * (follower[t_cross] + spec.target.xy[t_cross])
            los = spec.target.xy[t_cross] - follower[t_cross]
            if np.linalg.norm(los) < 0.8:
                continue
            normal = np.array([-los[1], los[0]]) / np.linalg.norm(los) * (1 if rng.random() < 0.5 else -1)
            half = rng.uniform(1.3, 2.5)
            a, b = mid - half * normal, mid + half * normal
            line = resample_path(np.stack([a, b]), 0.05)
            if np.any(obstacles.signed_distance(line) < HUMAN_RADIUS + 0.1):
                continue
            speed = rng.uniform(1.0, 1.4)
            delay = t_cross - int(round(half / (speed * dt)))
            if delay < 1:
                continue
            rest = random_path(obstacles, rng, b, speed * dt * self.max_steps)
            path = np.concatenate([np.stack([a, b]), rest[1:]])
            track = make_track(path, np.full(self.max_steps, speed), dt, *colours, start_delay=delay)
            # window: steps at which the crosser is within 0.6 m of the follower-target segment
            near = _segment_distance(track.xy, follower, spec.target.xy) < 0.6
            steps = np.flatnonzero(near)
            if len(steps) == 0:
                continue
            return track, (int(steps[0]), int(steps[-1]))
        raise EpisodeGenerationError("could not place the crossing distractor")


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
