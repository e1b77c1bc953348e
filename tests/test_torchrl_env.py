"""The TorchRL side: specs, rollouts, and several simulator processes through ParallelEnv."""

import functools

import torch
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from cstwm_torchrl import INFO_KEYS, make_env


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
