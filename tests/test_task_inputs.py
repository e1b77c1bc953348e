"""Issue 21 at the task's boundary: every bad input raises a clear error, nothing is silently accepted.

The step limit reaches the task whichever way it is given, seeds are non-negative integers, unknown
reset and constructor options are refused, actions are real and finite, and ``set_state_dict`` checks
the whole state before it writes anything.
"""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch

import cstwm_envs
from cstwm_envs import SPLITS, TaskConfig
from cstwm_envs.task import check_action, check_seed

HALL = dict(scene_family="hall", split="val")  # the env of most tests in test_task.py (built once per session)
STILL = np.zeros(3, dtype=np.float32)


def assert_same_state(a, b, where="state"):
    """Two get_state_dict() states are equal, key by key, value by value (bit-exact)."""
    assert set(a) == set(b), where
    for key in a:
        if isinstance(a[key], dict):
            assert_same_state(a[key], b[key], f"{where}[{key!r}]")
        else:
            assert np.array_equal(np.asarray(a[key]), np.asarray(b[key])), f"{where}[{key!r}]"


def observe(env, action=STILL):
    obs, _, terminated, truncated, info = env.step(action)
    return {k: v.numpy().copy() for k, v in obs.items()}, bool(terminated[0]), bool(truncated[0])


# ---------------------------------------------------------------------- max_episode_steps
def test_gym_make_max_episode_steps_reaches_the_task(make_task):
    env = make_task(**HALL, max_episode_steps=50)
    task = env.unwrapped
    assert task.max_episode_steps == 50 and task.config.max_episode_steps == 50
    assert env.spec.kwargs["max_episode_steps"] == 50  # gym.make(env.spec) rebuilds the same task
    assert not any(isinstance(w, gym.wrappers.TimeLimit) for w in _wrappers(env))
    env.reset(seed=0)
    assert len(task.spec_episode.target.speeds) == 50  # the episode is generated for 50 steps
    task.hold_humans()  # nobody walks away: the episode can only end by the step limit
    for t in range(1, 51):
        _, terminated, truncated = observe(env)
        assert not terminated and truncated == (t == 50), t
    with pytest.raises(RuntimeError, match="max_episode_steps"):
        env.step(STILL)


def test_too_short_step_limit_is_refused_by_gym_make():
    with pytest.raises(ValueError, match=r"max_episode_steps must be an int >= 10, got 5"):
        gym.make(cstwm_envs.ENV_ID, **HALL, num_distractors=0, image_size=16, max_episode_steps=5)


def test_default_step_limit_truncates(make_task):
    """Without max_episode_steps the task truncates at its own 200 (ManiSkill's time limit used to
    report truncated=False there, and the next step raised)."""
    env = make_task(**HALL)
    task = env.unwrapped
    assert task.max_episode_steps == TaskConfig.max_episode_steps == 200
    env.reset(seed=0)
    state = task.get_state_dict()
    state["task"]["step"] = 198
    task.set_state_dict(state)
    assert not observe(env)[2] and observe(env)[2]
    env.reset(seed=0)


def _wrappers(env):
    while isinstance(env, gym.Wrapper):
        yield env
        env = env.env


# ---------------------------------------------------------------------- constructor options
def test_unknown_constructor_option_is_refused():
    with pytest.raises(TypeError, match=r"unknown option\(s\) 'num_distractor' \(did you mean 'num_distractors'\?\)"):
        gym.make(cstwm_envs.ENV_ID, **HALL, num_distractor=1)
    with pytest.raises(TypeError, match="config must be a TaskConfig"):
        gym.make(cstwm_envs.ENV_ID, config=dict(HALL))
    with pytest.raises(TypeError, match="robot must be a RobotConfig"):
        gym.make(cstwm_envs.ENV_ID, robot=1.2)
    with pytest.raises(ValueError, match="num_envs must be 1"):
        gym.make(cstwm_envs.ENV_ID, num_envs=2)


# ---------------------------------------------------------------------- seeds and reset options
def test_check_seed():
    assert check_seed(np.int64(7)) == 7 and check_seed(3.0) == 3 and check_seed(torch.tensor(5)) == 5
    assert check_seed(2**32 - 1) == 2**32 - 1
    for bad, error, match in [(-1, ValueError, r"\[0, 2\*\*32 - 1\], got -1"), (2**32, ValueError, "got 4294967296"),
                              (2.5, ValueError, "non-negative integer, got 2.5"), (float("nan"), ValueError, "nan"),
                              (True, TypeError, "bool"), (np.bool_(False), TypeError, "bool"),
                              ("3", TypeError, "got str '3'"), (object(), TypeError, "non-negative integer")]:
        with pytest.raises(error, match=match):
            check_seed(bad)


def test_reset_refuses_bad_seeds_and_options(make_task):
    env = make_task(**HALL)
    task = env.unwrapped
    env.reset(seed=4)
    before = task.get_state_dict()
    cases = [(dict(seed=-1), ValueError, r"seed must be an integer in \[0, 2\*\*32 - 1\], got -1"),
             (dict(seed=2.5), ValueError, "seed must be a non-negative integer, got 2.5"),
             (dict(seed=True), TypeError, "got the bool True"),
             (dict(seed="3"), TypeError, "got str '3'"),
             (dict(seed=[1, 2]), ValueError, "exactly one seed"),
             (dict(seed=0, options={"scene_sed": 1000}), ValueError,
              r"unknown reset option\(s\) \['scene_sed'\]; "
              r"CSTWM-Track-v0 takes \['scene_seed', 'reconfigure', 'env_idx'\]"),
             (dict(seed=0, options={"reset_to_env_states": {}}), ValueError, "unknown reset option"),
             (dict(seed=0, options={"scene_seed": -3}), ValueError, r"options\['scene_seed'\] must be an integer"),
             (dict(seed=0, options={"scene_seed": 1.5}), ValueError, r"options\['scene_seed'\] must be a non-negative"),
             (dict(seed=0, options={"scene_seed": "1000"}), TypeError, r"options\['scene_seed'\]"),
             (dict(seed=0, options={"scene_seed": 10**6}), ValueError, "not in the val split"),
             (dict(seed=0, options={"reconfigure": 1}), TypeError, r"options\['reconfigure'\] must be a bool"),
             (dict(seed=0, options={"env_idx": [1]}), ValueError, r"env_idx must select the single env"),
             (dict(seed=0, options=["scene_seed"]), TypeError, "reset options must be a dict")]
    for kwargs, error, match in cases:
        with pytest.raises(error, match=match):
            env.reset(**kwargs)
        assert_same_state(task.get_state_dict(), before)  # a refused reset changes nothing
    # valid forms: numpy integers, integral floats, ManiSkill's one-seed list, a pinned scene
    for seed in (np.int64(4), 4.0, [4], np.array([4]), torch.tensor(4)):
        env.reset(seed=seed)
        assert task._task_seed == 4
        assert_same_state(task.get_state_dict(), before)
    scene = SPLITS["val"][1]
    _, info = env.reset(seed=np.uint32(4), options={"scene_seed": np.int64(scene), "reconfigure": False,
                                                     "env_idx": torch.tensor([0])})
    assert int(info["scene_seed"][0]) == scene and int(info["episode_seed"][0]) == 4
    env.reset(seed=4)


# ---------------------------------------------------------------------- actions
def test_check_action():
    assert check_action([[1, 0, 0]]).dtype == np.float64  # integers are real numbers
    assert np.array_equal(check_action(torch.tensor([0.5, 0.0, 0.25], dtype=torch.bfloat16)), [0.5, 0.0, 0.25])
    expected = r"float \[3\] or \[1, 3\] \(vx, vy, omega\)"
    for bad, dtype in [(np.array([1 + 1j, 0, 0]), "complex128"), (np.array([True, False, True]), "bool"),
                       (np.array(["0.1", "0", "0"]), "<U3"), (np.array([0.1, None, 0], dtype=object), "object"),
                       (torch.zeros(3, dtype=torch.complex64), "torch.complex64"),
                       (torch.zeros(3, dtype=torch.bool), "torch.bool")]:
        with pytest.raises(TypeError, match=rf"action must be real numbers, {expected}; got dtype {dtype}"):
            check_action(bad)
    for bad in ([np.nan, 0, 0], [0, np.inf, 0], torch.tensor([[0.0, 0.0, -np.inf]])):
        with pytest.raises(ValueError, match=rf"action must be finite, {expected}"):
            check_action(bad)
    for bad, match in [(None, "needs an action"), (np.zeros(4), r"shape \[3\] or \[1, 3\]"),
                       ([[1, 2], [3]], "not an array")]:
        with pytest.raises(ValueError, match=match):
            check_action(bad)


def test_task_refuses_bad_actions_and_takes_integers(make_task):
    env = make_task(**HALL)
    task = env.unwrapped
    env.reset(seed=0)
    state = task.get_state_dict()
    for bad, error in [(np.array([1 + 0j, 0, 0]), TypeError), (np.array([1, 0, 0], dtype=bool), TypeError),
                       (np.array(["1", "0", "0"]), TypeError), (np.array([np.nan, 0, 0], dtype=np.float32), ValueError),
                       (torch.tensor([0.0, np.inf, 0.0]), ValueError)]:
        with pytest.raises(error, match="dtype|finite"):
            env.step(bad)
        assert_same_state(task.get_state_dict(), state)  # nothing was executed
    as_float, _, _ = observe(env, np.array([1.0, 0.0, 1.0], dtype=np.float32))
    task.set_state_dict(state)
    as_int, _, _ = observe(env, np.array([1, 0, 1]))
    for key in as_float:
        assert np.array_equal(as_float[key], as_int[key]), key


# ---------------------------------------------------------------------- set_state_dict
def _set(state, path, value):
    node = state
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return state


def test_bad_states_are_refused_before_anything_is_written(make_task):
    env = make_task(**HALL)
    task = env.unwrapped
    env.reset(seed=2)
    for a in ([0.4, 0.1, 0.3], [0.6, -0.2, -0.2]):
        env.step(np.array(a, dtype=np.float32))
    good = task.get_state_dict()
    assert good["task"]["protocol_id"] == cstwm_envs.PROTOCOLS.index("standard") and good["task"]["num_humans"] == 3
    action = np.array([0.5, 0.2, -0.4], dtype=np.float32)
    reference = observe(env, action)
    task.set_state_dict(good)
    rig = good["sim"]["actors"]["camera_rig"]
    cases = {
        "nan pose": (("task", "robot_pose"), np.array([1.0, np.nan, 0.0]), ValueError, "robot_pose must be finite"),
        "inf prev_action": (("task", "prev_action"), np.array([0.0, 0.0, np.inf]), ValueError,
                            "prev_action must be finite"),
        "nan yaw": (("task", "human_yaw"), np.array([0.0, np.nan, 0.0]), ValueError, "human_yaw must be finite"),
        "short progress": (("task", "human_progress"), np.zeros(2), ValueError,
                           r"human_progress must have shape \(3,\) \(one per human, 3 here\), got \(2,\)"),
        "float step": (("task", "step"), 2.0, TypeError, "step must be of integer dtype"),
        "step beyond limit": (("task", "step"), 201, ValueError, "beyond max_episode_steps 200"),
        "bool as int": (("task", "contact"), 1, TypeError, "contact must be of bool dtype"),
        "wrong-shape sim tensor": (("sim", "actors", "camera_rig"), rig[:, :12].clone(), ValueError,
                                   r"state\['sim'\]\['actors'\]\['camera_rig'\] must have shape \(1, 13\), "
                                   r"got \(1, 12\)"),
        "nan sim tensor": (("sim", "actors", "camera_rig"), torch.full_like(rig, float("nan")), ValueError,
                           r"\['camera_rig'\] must be finite"),
        "complex sim tensor": (("sim", "actors", "camera_rig"), rig.to(torch.complex64), TypeError, "real numbers"),
        "other seed": (("task", "episode_seed"), 99, ValueError, r"call reset\(seed=99\) first"),
        "old protocol id": (("task", "protocol_id"), 42, ValueError, "its protocol is 42"),
    }
    missing_human = copy.deepcopy(good)
    del missing_human["sim"]["articulations"]["human_2"]
    missing_key = copy.deepcopy(good)
    del missing_key["task"]["human_yaw"]
    extras = {"missing articulation": (missing_human, ValueError, r"missing \['human_2'\]"),
              "missing key": (missing_key, ValueError, r"lacks \['human_yaw'\]"),
              "no sim": ({"task": good["task"]}, ValueError, r"lacks \['sim'\]"),
              "not a dict": ([good], TypeError, "state must be a dict")}
    bad_states = {name: (_set(copy.deepcopy(good), path, value), error, match)
                  for name, (path, value, error, match) in cases.items()} | extras
    for name, (bad, error, match) in bad_states.items():
        with pytest.raises(error, match=match):
            task.set_state_dict(bad)
        assert_same_state(task.get_state_dict(), good, name)  # nothing was written
        assert np.array_equal(task.world.robot_pose, good["task"]["robot_pose"]), name
        obs, terminated, truncated = observe(env, action)  # and the env goes on as if nothing happened
        assert (terminated, truncated) == reference[1:], name
        for key in obs:
            assert np.array_equal(obs[key], reference[0][key]), (name, key)
        task.set_state_dict(good)
    # a state of the format before the identity keys still loads (and replays)
    old = copy.deepcopy(good)
    for key in ("scene_family_id", "protocol_id", "num_humans", "max_episode_steps"):
        del old["task"][key]
    task.set_state_dict(old)
    obs, _, _ = observe(env, action)
    assert all(np.array_equal(obs[k], reference[0][k]) for k in obs)


@pytest.mark.parametrize("other, match", [
    (dict(protocol="distractor_crossing"), "its protocol is 'distractor_crossing', this env's is 'standard'"),
    (dict(num_distractors=0), r"its num_humans is 1, this env's number of humans \(target \+ distractors\) is 3"),
], ids=["protocol", "distractors"])
def test_state_of_another_task_is_refused(make_task, other, match):
    env = make_task(**HALL)
    task = env.unwrapped
    foreign = make_task(**HALL, **other)
    env.reset(seed=0)
    foreign.reset(seed=0)
    state = foreign.unwrapped.get_state_dict()
    before = task.get_state_dict()
    with pytest.raises(ValueError, match=match):
        task.set_state_dict(state)
    assert_same_state(task.get_state_dict(), before)
    # the same refusal from the shapes alone, for a state without the identity keys
    for key in ("scene_family_id", "protocol_id", "num_humans", "max_episode_steps"):
        del state["task"][key]
    if "num_distractors" in other:
        with pytest.raises(ValueError, match=r"human_progress must have shape \(3,\)"):
            task.set_state_dict(state)
        assert_same_state(task.get_state_dict(), before)
