"""Closed-loop checks of the reference policies (slow: `make test-slow`)."""

import numpy as np
import pytest

from cstwm_torchrl.data.tracking_env import make_env, task_of
from cstwm_torchrl.evaluation import MethodSpec, build_method, run_episode

pytestmark = pytest.mark.slow


def mean_metric(policy_name, protocol, family, episodes, key):
    # the strict semantics of the table these episodes are in (docs/benchmark.md#episodes-you-can-look-at)
    env = make_env(family, "val", protocol, max_episode_steps=200, episode_seeds=range(episodes), contact="stop")
    # the PID tracker reads the shipped RGB detector, as in the benchmark
    policy = build_method(MethodSpec(policy_name), task_of(env).robot_config)
    values = [run_episode(env, policy, 200)["metrics"][key] for _ in range(episodes)]
    env.close()
    return float(np.nanmean(values))


@pytest.mark.parametrize("family", ["apartment", "hall"])
def test_expert_tracks_standard_val_episodes(family):
    tr = mean_metric("expert", "standard", family, 10, "TR")
    print(f"expert TR on {family}/val/standard: {tr:.3f}")
    assert tr >= 0.8


@pytest.mark.parametrize("family", ["apartment", "hall"])
def test_pid_reacquires_less_often_than_expert_under_long_occlusion(family):
    expert = mean_metric("expert", "long_occlusion", family, 10, "Re-acq")
    pid = mean_metric("pid", "long_occlusion", family, 10, "Re-acq")
    print(f"Re-acq on {family}/val/long_occlusion: expert {expert:.3f}, pid {pid:.3f}")
    assert pid < expert
