"""The tracking task on the real simulator: determinism, exact restore, collisions, protocols."""

import math

import numpy as np
import pytest

from cstwm_envs.evidence import read_evidence
from cstwm_envs.policies import make_policy
from cstwm_envs.protocols import OCCLUSION_WINDOWS, OUT_OF_VIEW_STEPS, rehearse
from cstwm_envs.robot import RobotConfig, integrate_pose, relative_pose

ACTIONS = np.array([[0.4, 0.1, 0.3], [0.6, -0.2, -0.2], [0.2, 0.0, 0.5], [0.8, 0.3, 0.0], [0.0, 0.0, -0.6]] * 2,
                   dtype=np.float32)


def rollout(env, actions):
    frames, infos = [], []
    for a in actions:
        obs, _, _, _, info = env.step(a)
        frames.append(obs["rgb"][0].numpy().copy())
        infos.append({k: v.numpy().copy() for k, v in info.items() if hasattr(v, "numpy")})
    return frames, infos


def assert_identical(frames_a, infos_a, frames_b, infos_b):
    """Two rollouts gave bit-identical frames and info values."""
    assert len(frames_a) == len(frames_b)
    for fa, fb in zip(frames_a, frames_b):
        assert np.array_equal(fa, fb)
    for ia, ib in zip(infos_a, infos_b):
        for k in ia:
            assert np.array_equal(ia[k], ib[k]), k


def test_observation_contract(make_task):
    env = make_task(scene_family="hall", split="val")
    obs, info = env.reset(seed=3)
    assert set(obs) == {"rgb", "pose", "prev_action"}
    assert obs["rgb"].shape == (1, 64, 64, 3) and str(obs["rgb"].dtype) == "torch.uint8"
    assert np.allclose(obs["pose"].numpy(), 0) and np.allclose(obs["prev_action"].numpy(), 0)
    for key in ("distance", "bearing", "target_pixel_fraction", "evidence_any", "evidence_target", "contact"):
        assert key in info


def test_seeded_determinism(make_task):
    env = make_task(scene_family="apartment", split="val")
    env.reset(seed=5)
    frames_a, infos_a = rollout(env, ACTIONS)
    env.reset(seed=6)  # another episode in between
    env.reset(seed=5)
    frames_b, infos_b = rollout(env, ACTIONS)
    assert_identical(frames_a, infos_a, frames_b, infos_b)


@pytest.mark.parametrize("noise", [{}, {"expert_noise_std": 0.3, "expert_burst_prob": 0.2}], ids=["clean", "noisy"])
def test_restore_and_replay_is_bit_exact(make_task, noise):
    """Frames and info (the noisy expert command included: its noise state is task state) replay exactly."""
    env = make_task(scene_family="hall", split="val", protocol="distractor_crossing", **noise)
    env.reset(seed=2)
    rollout(env, ACTIONS[:4])
    state = env.unwrapped.get_state_dict()
    frames_a, infos_a = rollout(env, ACTIONS)
    rollout(env, ACTIONS[::-1])  # wander off
    env.unwrapped.set_state_dict(state)
    frames_b, infos_b = rollout(env, ACTIONS)
    assert_identical(frames_a, infos_a, frames_b, infos_b)


def test_held_humans_stand_still_until_reset(make_task):
    """With every human held, a robot that does not move sees identical frames; the hold survives a
    restore (it is not state) and a reset lets the humans walk again."""
    env = make_task(scene_family="hall", split="val")
    env.reset(seed=2)
    rollout(env, ACTIONS[:3])
    task = env.unwrapped
    state = task.get_state_dict()
    task.hold_humans()
    task.set_state_dict(state)
    before = task.human_positions()
    rollout(env, np.zeros((10, 3), dtype=np.float32))                 # the rate limiter brings the robot to rest
    assert np.array_equal(task.human_positions(), before) and not task.world.prev_action.any()
    frames, _ = rollout(env, np.zeros((3, 3), dtype=np.float32))
    assert all(np.array_equal(frames[0], f) for f in frames[1:])
    rollout(env, ACTIONS[:3])                                         # the robot moves, nobody else
    assert np.array_equal(task.human_positions(), before)
    task.hold_humans(False)
    rollout(env, ACTIONS[:3])
    assert not np.array_equal(task.human_positions(), before)
    task.hold_humans()
    env.reset(seed=2)
    start = task.human_positions()
    rollout(env, ACTIONS[:3])
    assert not np.array_equal(task.human_positions(), start)


def test_state_of_another_episode_is_refused(make_task):
    env = make_task(scene_family="hall", split="val")
    env.reset(seed=1)
    state = env.unwrapped.get_state_dict()
    env.reset(seed=2)
    with pytest.raises(ValueError, match="reset"):
        env.unwrapped.set_state_dict(state)


def test_collision_blocks_translation_and_is_flagged(make_task):
    env = make_task(scene_family="hall", split="val", num_distractors=0, contact="stop")
    env.reset(seed=0)
    task = env.unwrapped
    x0, y0, x1, y1 = task.layout.bounds
    state = task.get_state_dict()
    # face the west wall, 0.27 m from it (disc radius 0.25): a forward step must be blocked
    state["task"]["robot_pose"] = np.array([x0 + 0.27, (y0 + y1) / 2, math.pi])
    state["task"]["prev_action"] = np.array([1.0, 0.0, 0.0])
    task.set_state_dict(state)
    obs, _, terminated, _, info = env.step(np.array([1.0, 0.0, 0.3], dtype=np.float32))
    assert bool(info["contact"][0]) and bool(terminated[0])
    assert np.allclose(task.world.robot_pose[:2], [x0 + 0.27, (y0 + y1) / 2])
    assert math.isclose(task.world.robot_pose[2], -math.pi + 0.3 * task.robot_config.dt, abs_tol=1e-9) or \
        math.isclose(task.world.robot_pose[2], math.pi + 0.3 * task.robot_config.dt - 2 * math.pi, abs_tol=1e-9)


def test_bad_actions_raise(make_task):
    env = make_task(scene_family="hall", split="val")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0, 0], dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4, dtype=np.float32))


def test_limits_and_odometry(make_task):
    env = make_task(scene_family="hall", split="val", num_distractors=0)
    env.reset(seed=7)
    task = env.unwrapped
    cfg = task.robot_config
    start = task.world.robot_pose.copy()
    obs, _, _, _, info = env.step(np.array([5.0, 0.0, 0.0], dtype=np.float32))
    assert bool(info["action_limited"][0])  # beyond v_max and beyond delta_max from rest
    pose = obs["pose"][0].numpy().astype(np.float64)
    for a in ACTIONS[:6]:
        obs, _, _, _, info = env.step(a)
        executed = obs["prev_action"][0].numpy().astype(np.float64)
        assert np.all(np.abs(executed) <= cfg.action_high + 1e-6) and not bool(info["contact"][0])
        pose = integrate_pose(pose, executed, cfg.dt)
    # odometry = pose in the episode-start frame = integration of the executed actions
    assert np.allclose(obs["pose"][0].numpy(), relative_pose(start, task.world.robot_pose), atol=1e-5)
    assert np.allclose(obs["pose"][0].numpy(), pose, atol=1e-4)


# every protocol on one family by default; the other family, the slower one of each pair, with `make test-slow`
SLOWER_FAMILY = {"short_occlusion": "hall", "long_occlusion": "apartment", "out_of_view": "apartment",
                 "distractor_crossing": "apartment"}


@pytest.mark.parametrize("protocol, family", [
    pytest.param(p, f, marks=[pytest.mark.slow] if SLOWER_FAMILY[p] == f else [])
    for p in SLOWER_FAMILY for f in ("apartment", "hall")])
def test_protocol_event_happens_to_the_expert(make_task, protocol, family):
    """Each protocol's event happens, in the rendered frames, to the noise-free expert, in its stated window."""
    env = make_task(scene_family=family, split="val", protocol=protocol)
    task = env.unwrapped
    robot = task.robot_config
    expert = make_policy("expert", robot)
    lo = OCCLUSION_WINDOWS.get(protocol, (0, 0))[0]
    for seed in range(2):
        obs, info = env.reset(seed=seed)
        expert.reset(seed)
        (name, start, end), = task.spec_episode.events
        assert name == protocol and 0 < start <= end < 120
        rehearsal = rehearse(task.spec_episode.world(task.layout, robot), end + 2)
        seen, crossing_distance, in_fov, robot_xy = [], [], [], []
        for t in range(1, end + 3):
            obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
            assert not terminated[0] and not truncated[0]
            seen.append(float(info["evidence_target"][0, 0]))  # 0: no target box (see cstwm_envs.evidence)
            in_fov.append(task.world.target_in_fov())
            robot_xy.append(task.world.robot_pose[:2].copy())
            humans = task.human_positions()
            a, b, p = robot_xy[-1], humans[0], humans[1]
            u = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
            crossing_distance.append(np.linalg.norm(a + u * (b - a) - p))
        # the generator's rehearsal is exactly what the expert did
        assert np.array_equal(np.array(robot_xy), rehearsal.robot_xy[1:])
        window = slice(start - 1, end)
        assert max(seen[:start - 1]) > 0, "the target is in view before the event"
        if protocol in OCCLUSION_WINDOWS:
            # no target box while an obstacle stands in the line of sight, for at least the stated steps
            occluded = [t for t in range(start - 1, end) if not rehearsal.clear[t + 1]]
            assert len(occluded) >= lo and all(seen[t] == 0.0 for t in occluded), (seed, seen[window])
        elif protocol == "distractor_crossing":
            assert min(crossing_distance[window]) < 0.4, (seed, crossing_distance[window])
        else:
            out = [t for t in range(start - 1, end) if not in_fov[t]]
            assert len(out) >= OUT_OF_VIEW_STEPS and all(seen[t] == 0.0 for t in out), (seed, seen[window])


def test_evidence_reading_on_hand_built_segmentation():
    seg = np.zeros((40, 50), dtype=np.int16)
    seg[10:30, 20:25] = 7          # target: 100 px = 5% of the image, box 5x20
    seg[0:2, 0:2] = 9              # a distractor with 4 px: below the box threshold
    reading = read_evidence(seg, [np.array([7]), np.array([9, 10])])
    assert reading["pixel_fraction"].tolist() == [0.05, 0.002]
    assert reading["top"] == 0
    assert np.isclose(reading["evidence_any"][0], 1 - np.exp(-5.0))
    assert np.isclose(reading["evidence_any"][1], 100 / 2000)
    assert np.allclose(reading["box_any"], [20 / 50, 10 / 40, 25 / 50, 30 / 40])
    assert np.all(reading["evidence"][1] == 0) and np.all(reading["box"][1] == -1)


def test_look_alike_can_win_the_any_humanoid_box():
    seg = np.zeros((40, 40), dtype=np.int16)
    seg[0:4, 0:4] = 1              # target, 1% of the image
    seg[10:30, 10:20] = 2          # distractor, 12.5%
    reading = read_evidence(seg, [np.array([1]), np.array([2])])
    assert reading["top"] == 1
    assert np.allclose(reading["box_any"], reading["box"][1])


def test_kinematics_exact_arc():
    cfg = RobotConfig()
    # half a turn at omega: the robot ends 2 v / omega away, facing back
    v, w = 0.5, 1.0
    steps = int(round(math.pi / (w * cfg.dt) * 1000))
    pose = integrate_pose(np.zeros(3), np.array([v, 0, w]), math.pi / w)
    assert np.allclose(pose, [0, 2 * v / w, math.pi], atol=1e-12) or np.allclose(pose, [0, 2 * v / w, -math.pi], atol=1e-12)
    fine = np.zeros(3)
    for _ in range(1000):
        fine = integrate_pose(fine, np.array([0.7, 0.3, 1.1]), cfg.dt / 1000)
    assert np.allclose(fine, integrate_pose(np.zeros(3), np.array([0.7, 0.3, 1.1]), cfg.dt), atol=1e-9)
    assert steps > 0


def test_robot_config_validates():
    with pytest.raises(ValueError, match="v_max"):
        RobotConfig(v_max=-1)
    with pytest.raises(ValueError, match="fov"):
        RobotConfig(fov=4.0)
    executed, limited = RobotConfig(v_max=1.0, delta_max=0.5).saturate(np.array([2.0, 0, 0]), np.zeros(3))
    assert limited and np.allclose(executed, [0.5, 0, 0])
