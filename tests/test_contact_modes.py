"""The task option ``contact``: ``"slide"`` (the default, EVT-Bench: the robot slides along the obstacle or
person and goes on; the episode ends within 0.5 m of the target) and ``"stop"`` (a blocked move is not
translated and ends the episode). Hand-built planar worlds for the geometry, the rendered task
for the episode semantics and the exact restore."""

import math

import numpy as np
import pytest

import cstwm_envs
from cstwm_envs import RobotConfig, TaskConfig
from cstwm_envs.geometry import Box, ObstacleMap
from cstwm_envs.metrics import MetricThresholds
from cstwm_envs.robot import integrate_pose
from cstwm_envs.scenes import make_scene
from cstwm_envs.world import CONTACT_MODES, HUMAN_RADIUS, PlanarWorld

HALL = dict(scene_family="hall", image_size=32, num_distractors=1, max_episode_steps=30)
R = RobotConfig().radius
TOUCH = R + HUMAN_RADIUS   # robot-person centre distance at contact (m)


# --------------------------------------------------------------------------- the option
def test_contact_option_is_checked_and_slide_is_the_default():
    assert CONTACT_MODES == ("stop", "slide")
    assert TaskConfig().contact == "slide"
    assert TaskConfig(contact="slide").contact == "slide"
    # the last field: positional constructions of the other options keep working
    assert TaskConfig("hall", "val", "standard", 32, 1, 50) == TaskConfig("hall", "val", max_episode_steps=50,
                                                                          image_size=32, num_distractors=1)
    for bad in ("bounce", "Stop", None, 1):
        with pytest.raises(ValueError, match=r"contact must be one of \('stop', 'slide'\), got "):
            TaskConfig(contact=bad)
    with pytest.raises(ValueError, match="contact must be one of"):
        PlanarWorld(RobotConfig(), ObstacleMap(bounds=(0, 0, 10, 10)), np.array([2.0, 5.0, 0.0]),
                    [np.array([[8.0, 5.0], [9.0, 5.0]])], [np.zeros(5)], np.zeros(1), contact="bounce")
    assert MetricThresholds().collision_distance == 0.5


# --------------------------------------------------------------------------- hand-built worlds
WALL = ObstacleMap(boxes=[Box((5.0, 5.0), (0.1, 3.0))], bounds=(0.0, 0.0, 10.0, 10.0))  # face at x = 4.9


def _world(mode, start, people=(), target=(8.5, 1.0), obstacles=WALL):
    """A world whose humans stand still: the target at ``target``, distractors at ``people``."""
    spots = [np.asarray(target, float), *(np.asarray(p, float) for p in people)]
    return PlanarWorld(RobotConfig(), obstacles, np.asarray(start, float), [np.stack([p, p]) for p in spots],
                       [np.zeros(60)] * len(spots), np.zeros(len(spots)), contact=mode)


def _push(world, action):
    """Step with ``action`` as the previous action too (no rate limit); returns the proposed pose."""
    world.prev_action = np.asarray(action, float)
    proposed = integrate_pose(world.robot_pose, world.prev_action, world.robot.dt)
    world.step(np.asarray(action, float))
    return proposed


def test_world_wall_hit_slides_along_the_wall_and_stop_turns_in_place():
    action = [1.2, 0.6, 0.3]  # into the wall (+x) and along it (+y), turning
    stop = _world("stop", [4.5, 5.0, 0.0])
    proposed = _push(stop, action)
    assert stop.contact and np.array_equal(stop.robot_pose[:2], [4.5, 5.0])  # no translation
    assert stop.robot_pose[2] == proposed[2]                                  # the rotation is executed

    slide = _world("slide", [4.5, 5.0, 0.0])
    ys = [5.0]
    for _ in range(4):
        before = slide.robot_pose.copy()
        proposed = _push(slide, action)
        assert slide.contact                                                   # the motion was cut
        assert slide.robot_pose[2] == proposed[2]                              # the rotation is executed
        clearance = WALL.signed_distance(slide.robot_pose[None, :2])[0] - R
        assert 0.0 <= clearance < 1e-3                                         # at the wall, never in it
        # a flat wall: the projection of the proposed position onto the free side (Habitat's slide)
        assert slide.robot_pose[0] == pytest.approx(4.9 - R, abs=1e-3)
        assert slide.robot_pose[1] == pytest.approx(proposed[1], abs=1e-9)     # the tangential part, whole
        assert slide.robot_pose[1] - before[1] > 0.05
        ys.append(slide.robot_pose[1])
    assert np.all(np.diff(ys) > 0.05)                                          # it keeps moving along the wall


def test_world_move_into_a_person_slides_round_them():
    person = np.array([6.0, 2.0])
    start = person + np.array([-0.62, 0.12])
    stop = _world("stop", [*start, 0.0], people=[person])
    _push(stop, [1.2, 0.0, 0.0])
    assert stop.contact and np.array_equal(stop.robot_pose[:2], start)

    slide = _world("slide", [*start, 0.0], people=[person])
    proposed = _push(slide, [1.2, 0.0, 0.0])
    assert slide.contact
    gap = np.linalg.norm(slide.robot_pose[:2] - person)
    assert TOUCH <= gap < TOUCH + 0.02  # round the disc (a straight tangent leaves it by |t|^2 / 2 TOUCH)
    moved = slide.robot_pose[:2] - start
    assert moved[0] > 0.1 and moved[1] > 0.0                                   # on, and round the near side
    assert np.linalg.norm(moved) < np.linalg.norm(proposed[:2] - start)        # less than the whole move


def test_world_inside_corner_stops_at_the_first_contact():
    corner = ObstacleMap(bounds=(0.0, 0.0, 10.0, 10.0))
    slide = _world("slide", [9.6, 9.6, math.pi / 4], obstacles=corner)          # facing the corner (10, 10)
    for _ in range(3):
        _push(slide, [1.2, 0.0, 0.0])
        assert slide.contact
        assert not slide.collides(slide.robot_pose[:2], slide.human_positions()[1:])
    assert np.allclose(slide.robot_pose[:2], 10.0 - R, atol=1e-3)             # wedged in the corner, not out


def test_world_slide_target_is_no_obstacle_within_half_a_metre():
    target = np.array([6.0, 2.0])
    slide = _world("slide", [*(target - [0.62, 0.0]), 0.0], target=target)
    proposed = _push(slide, [1.2, 0.0, 0.0])
    assert not slide.contact and np.array_equal(slide.robot_pose, proposed)   # executed as commanded
    assert slide.target_distance_bearing()[0] < MetricThresholds().collision_distance
    stop = _world("stop", [*(target - [0.62, 0.0]), 0.0], target=target)
    _push(stop, [1.2, 0.0, 0.0])
    assert stop.contact and stop.target_distance_bearing()[0] > TOUCH         # stop: the target blocks


@pytest.mark.parametrize("family", ["apartment", "hall"])
def test_world_random_pushes_never_end_inside_and_replay_exactly(family):
    obstacles = make_scene(family, 3).obstacle_map
    rng = np.random.default_rng(0)
    start = obstacles.sample_free_point(rng, 0.3)
    people = [obstacles.sample_free_point(rng, 0.6) for _ in range(3)]
    actions = np.concatenate([np.full((300, 1), 1.2), rng.uniform(-1.2, 1.2, (300, 2))], axis=1)
    runs = []
    for _ in range(2):
        world = _world("slide", [*start, 0.0], people=people[1:], target=people[0], obstacles=obstacles)
        poses, contacts = [world.robot_pose.copy()], []
        for a in actions:
            world.step(a)
            assert not world.collides(world.robot_pose[:2], world.human_positions()[1:])
            poses.append(world.robot_pose.copy())
            contacts.append(world.contact)
        runs.append((np.array(poses), np.array(contacts)))
    (poses, contacts), (poses2, contacts2) = runs
    assert np.array_equal(poses, poses2) and np.array_equal(contacts, contacts2)   # deterministic
    moved = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)[contacts]
    assert contacts.mean() > 0.2 and np.mean(moved > 0.01) > 0.5                 # contacts, most of them slid


# --------------------------------------------------------------------------- the rendered task
def _envs(make_task):
    return {mode: make_task(**HALL, contact=mode) for mode in CONTACT_MODES}


def _wall_spot(world, distance=0.36):
    """A deterministic spot ``distance`` from a flat stretch of wall, far from every human:
    (xy [2], the wall's normal [2], its tangent [2])."""
    obstacles = world.obstacles
    x0, y0, x1, y1 = obstacles.bounds
    grid = np.stack(np.meshgrid(np.arange(x0 + 0.2, x1, 0.1), np.arange(y0 + 0.2, y1, 0.1)), -1).reshape(-1, 2)
    near = np.abs(obstacles.signed_distance(grid) - distance) < 0.02
    humans = world.human_positions()
    for xy in grid[near]:
        normal = obstacles.signed_distance_gradient(xy[None])[0]
        xy = xy + (distance - obstacles.signed_distance(xy[None])[0]) * normal
        tangent = np.array([-normal[1], normal[0]])
        along = xy + np.linspace(-0.8, 0.8, 17)[:, None] * tangent
        if (np.min(np.linalg.norm(humans - xy, axis=1)) > 2.0
                and np.allclose(obstacles.signed_distance(along), distance, atol=1e-9)
                and np.allclose(obstacles.signed_distance_gradient(along), normal, atol=1e-12)):
            return xy, normal, tangent
    raise AssertionError("no flat stretch of wall in this scene")


def _place(task, xy, yaw, action):
    """Restore the current state with the robot at ``xy, yaw`` and ``action`` as the previous action."""
    state = task.get_state_dict()
    state["task"]["robot_pose"] = np.array([*xy, yaw])
    state["task"]["prev_action"] = np.asarray(action, dtype=np.float64)
    task.set_state_dict(state)


def test_task_wall_hit_slides_and_goes_on_in_slide_mode_and_ends_in_stop_mode(make_task):
    envs = _envs(make_task)
    action = np.array([1.2, 0.0, 0.4], dtype=np.float32)
    for mode, env in envs.items():
        task = env.unwrapped
        env.reset(seed=0)
        xy, normal, tangent = _wall_spot(task.world)
        into = -normal * math.cos(0.8) + tangent * math.sin(0.8)   # 46 degrees off the wall's normal
        _place(task, xy, math.atan2(into[1], into[0]), action)
        steps = 1 if mode == "stop" else 4
        for k in range(steps):
            before = task.world.robot_pose.copy()
            proposed = integrate_pose(before, action.astype(np.float64), task.robot_config.dt)
            obs, _, terminated, truncated, info = env.step(action)
            pose = task.world.robot_pose
            assert bool(info["contact"][0]), (mode, k)
            assert pose[2] == proposed[2]                                       # the rotation, always
            if mode == "stop":
                assert bool(terminated[0]) and bool(info["ended_by_collision"][0]) and bool(info["fail"][0])
                assert np.array_equal(pose[:2], before[:2])                     # no translation
            else:
                assert not bool(terminated[0]) and not bool(truncated[0])
                assert not bool(info["ended_by_collision"][0]) and not bool(info["fail"][0])
                clearance = task.world.obstacles.signed_distance(pose[None, :2])[0] - R
                assert 0.0 <= clearance < 1e-3                                  # at the wall, not in it
                assert (pose[:2] - before[:2]) @ tangent > 0.05                 # along the wall
                assert (pose[:2] - before[:2]) @ tangent == pytest.approx((proposed[:2] - before[:2]) @ tangent,
                                                                         abs=2e-3)
            # odometry follows the executed (slid) pose
            start = task.spec_episode.robot_start
            c, s = math.cos(start[2]), math.sin(start[2])
            rel = pose[:2] - start[:2]
            assert np.allclose(obs["pose"][0, :2].numpy(), [c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]],
                               atol=1e-5)


def _person_spot(world, index, gap=0.62):
    """A spot ``gap`` from human ``index`` with open floor round it and the others far away: (xy, unit
    vector from the person to it)."""
    humans = world.human_positions()
    for angle in np.linspace(0.0, 2 * math.pi, 72, endpoint=False):
        u = np.array([math.cos(angle), math.sin(angle)])
        xy = humans[index] + gap * u
        others = np.delete(humans, index, axis=0)
        if (world.obstacles.signed_distance(xy[None])[0] > 1.0
                and np.min(np.linalg.norm(others - xy, axis=1)) > 1.5):
            return xy, u
    raise AssertionError("no open spot round this person")


def test_task_move_into_a_person_slides_in_slide_mode(make_task):
    envs = _envs(make_task)
    action = np.array([1.2, 0.0, 0.0], dtype=np.float32)
    for mode, env in envs.items():
        task = env.unwrapped
        env.reset(seed=1)
        task.hold_humans()
        xy, u = _person_spot(task.world, 1)                          # the distractor
        heading = -u * math.cos(0.35) + np.array([-u[1], u[0]]) * math.sin(0.35)
        _place(task, xy, math.atan2(heading[1], heading[0]), action)
        _, _, terminated, _, info = env.step(action)
        pose, person = task.world.robot_pose[:2], task.world.human_positions()[1]
        assert bool(info["contact"][0])
        if mode == "stop":
            assert bool(terminated[0]) and np.array_equal(pose, xy)
        else:
            assert not bool(terminated[0])
            assert TOUCH <= np.linalg.norm(pose - person) < TOUCH + 0.02   # round the person, not into them
            assert np.linalg.norm(pose - xy) > 0.1


def test_task_within_half_a_metre_of_the_target_ends_a_slide_episode(make_task):
    envs = _envs(make_task)
    action = np.array([1.2, 0.0, 0.0], dtype=np.float32)
    for mode, env in envs.items():
        task = env.unwrapped
        env.reset(seed=1)
        task.hold_humans()
        xy, u = _person_spot(task.world, 0, gap=0.7)                 # the target
        _place(task, xy, math.atan2(-u[1], -u[0]), action)           # straight at it: 0.24 m -> 0.46 m
        _, _, terminated, truncated, info = env.step(action)
        assert bool(terminated[0]) and not bool(truncated[0]) and bool(info["ended_by_collision"][0])
        if mode == "slide":   # EVT-Bench's collision: distance based, no contact
            assert bool(info["distance_collision"][0]) and float(info["distance"][0]) < 0.5
            assert not bool(info["contact"][0])
        else:                 # stop: the target blocks the move, the contact ends the episode
            assert bool(info["contact"][0]) and not bool(info["distance_collision"][0])


def test_slide_state_restores_bit_exactly(make_task):
    envs = _envs(make_task)
    env, task = envs["slide"], envs["slide"].unwrapped
    env.reset(seed=0)
    xy, normal, tangent = _wall_spot(task.world)
    into = -normal * math.cos(0.6) + tangent * math.sin(0.6)
    first = np.array([1.0, 0.2, 0.3], dtype=np.float32)
    _place(task, xy, math.atan2(into[1], into[0]), first)
    state = task.get_state_dict()
    assert state["task"]["contact_id"] == CONTACT_MODES.index("slide")
    actions = [first, np.array([1.2, 0.3, -0.2], np.float32), np.array([0.9, -0.4, 0.1], np.float32),
               np.array([1.2, 0.6, 0.5], np.float32), np.array([0.7, 0.1, -0.5], np.float32)]

    def run():
        out = []
        for a in actions:
            obs, _, terminated, truncated, info = env.step(a)
            out.append(({k: v.clone() for k, v in obs.items()},
                        {k: v.clone() for k, v in info.items() if hasattr(v, "clone")},
                        bool(terminated[0]), bool(truncated[0]), task.world.robot_pose.copy()))
        return out

    reference = run()
    assert sum(bool(info["contact"][0]) for _, info, *_ in reference) >= 2   # it slid
    task.set_state_dict(state)
    again = run()
    for (obs, info, term, trunc, pose), (obs2, info2, term2, trunc2, pose2) in zip(reference, again):
        assert (term, trunc) == (term2, trunc2) and np.array_equal(pose, pose2)
        for k in obs:
            assert np.array_equal(obs[k].numpy(), obs2[k].numpy()), k
        for k in info:
            assert np.array_equal(info[k].numpy(), info2[k].numpy()), k
    # a slide-mode state is another task for a stop-mode env
    stop = envs["stop"]
    stop.reset(seed=0)
    with pytest.raises(ValueError, match="its contact is 'slide', this env's is 'stop'"):
        stop.unwrapped.set_state_dict(state)


def test_gym_make_refuses_an_unknown_contact_mode():
    import gymnasium as gym
    with pytest.raises(ValueError, match=r"contact must be one of \('stop', 'slide'\), got 'bounce'"):
        gym.make(cstwm_envs.ENV_ID, contact="bounce")
