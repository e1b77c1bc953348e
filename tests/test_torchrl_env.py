"""The TorchRL side: specs, rollouts, and several simulator processes through ParallelEnv."""

import functools

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from cstwm_envs import TaskConfig
from cstwm_torchrl import INFO_KEYS, make_env, task_of
from cstwm_torchrl.data.tracking_env import UnbatchedTrackingEnv


def test_make_env_passes_check_env_specs():
    env = make_env("hall", "val", max_episode_steps=20)
    try:
        assert env.batch_size == torch.Size([])
        check_env_specs(env, seed=0)
        torch.manual_seed(0)  # the random actions: independent of the tests that ran before
        td = env.rollout(4, break_when_any_done=False)  # a random action may collide; the shapes hold anyway
        assert td["next", "rgb"].shape == (4, 64, 64, 3) and td["next", "rgb"].dtype == torch.uint8
        assert td["next", "pose"].shape == (4, 3)
        for key, (shape, dtype) in INFO_KEYS.items():
            assert td["next", key].shape == (4, *shape) and td["next", key].dtype == dtype, key
        # odometry starts at zero and the executed action becomes prev_action
        assert torch.allclose(td["pose"][0], torch.zeros(3))
        assert torch.all(td["next", "prev_action"].abs() <= torch.tensor([1.2, 1.2, 1.2]) + 1e-6)
    finally:
        env.close()


def test_parallel_env_with_spawned_simulators():
    env = ParallelEnv(2, functools.partial(make_env, "apartment", "val", max_episode_steps=20), mp_start_method="spawn")
    try:
        env.set_seed(0)
        td = env.rollout(5, break_when_any_done=False)
        assert td.batch_size == torch.Size([2, 5])
        # two processes, two different episodes
        assert not torch.equal(td["next", "rgb"][0], td["next", "rgb"][1])
    finally:
        env.close()


def test_make_env_step_limit_reaches_the_task():
    """make_env builds the task from one TaskConfig: max_episode_steps reaches it (episodes generated and
    truncated at 50); bad options raise before anything is built."""
    with pytest.raises(ValueError, match="max_episode_steps must be an int >= 10, got 5"):
        make_env("hall", "val", max_episode_steps=5)
    with pytest.raises(TypeError, match=r"unknown option\(s\) 'num_distractor' \(did you mean 'num_distractors'\?\)"):
        make_env("hall", "val", num_distractor=1)
    env = make_env(config=TaskConfig(scene_family="hall", split="val", max_episode_steps=40), max_episode_steps=50,
                   episode_seeds=[3])
    try:
        task = task_of(env)
        assert (task.scene_family, task.split, task.max_episode_steps) == ("hall", "val", 50)

        def hold_still(td):  # humans held: the episode can only end by the step limit
            task.hold_humans()
            return td.set("action", torch.zeros(3))

        td = env.rollout(60, hold_still, break_when_any_done=True)
        assert td.shape == (50,) and len(task.spec_episode.target.speeds) == 50
        assert td["next", "truncated"][-1].item() and not td["next", "truncated"][:-1].any()
        assert not td["next", "terminated"].any() and td["next", "episode_seed"][0].item() == 3
    finally:
        env.close()


def test_adapter_refuses_bad_seeds_and_actions():
    env = make_env("hall", "val", max_episode_steps=20, image_size=16, num_distractors=0)
    try:
        task = task_of(env)
        for seeds, error, match in [
                ([0, -1], ValueError, r"episode_seeds\[1\] must be an integer in \[0, 2\*\*32 - 1\]"),
                ([0, True], TypeError, r"episode_seeds\[1\] must be a non-negative integer, got the bool"),
                ([1.5], ValueError, r"episode_seeds\[0\] must be a non-negative integer, got 1.5"),
                ("12", TypeError, "episode_seeds must be a sequence of integer seeds"),
                (7, TypeError, "episode_seeds must be a sequence"), ([], ValueError, "at least one")]:
            with pytest.raises(error, match=match):
                UnbatchedTrackingEnv(task, seeds)
        adapter = UnbatchedTrackingEnv(task, np.array([2, 5], dtype=np.int64))
        assert adapter.episode_seeds == [2, 5] and all(type(s) is int for s in adapter.episode_seeds)
        with pytest.raises(ValueError, match="seed must be an integer"):
            adapter.reset(seed=-4)
        with pytest.raises(ValueError, match="unknown reset option"):
            adapter.reset(options={"seed": 1})
        adapter.reset()
        assert task._task_seed == 2
        for bad, error, match in [(np.array([True, False, False]), TypeError, "got dtype bool"),
                                  (np.array([0.1, 0, 0], dtype=complex), TypeError, "got dtype complex128"),
                                  (["0.1", "0", "0"], TypeError, "got dtype <U3"),
                                  (np.array([np.nan, 0, 0]), ValueError, "finite"),
                                  (np.zeros(2), ValueError, "shape")]:
            with pytest.raises(error, match=match):
                adapter.step(bad)
        assert task.world.step_count == 0
        obs, *_ = adapter.step(np.array([1, 0, 0]))  # integers are real numbers
        assert obs["prev_action"][0] > 0
    finally:
        env.close()
