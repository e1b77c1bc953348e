"""Closed-loop checks of the reference policies (slow: `make test-slow`)."""

import gymnasium as gym
import numpy as np
import pytest

import cstwm_envs
from cstwm_envs import metrics
from cstwm_envs.episodes import run_episode
from cstwm_envs.policies import make_policy
from cstwm_torchrl.evidence import load_detector

pytestmark = pytest.mark.slow


def mean_metric(policy_name, protocol, family, episodes, key):
    env = gym.make(cstwm_envs.ENV_ID, scene_family=family, split="val", protocol=protocol, max_episode_steps=200)
    # the PID tracker reads the shipped RGB detector, as at test time in the episode recipe
    kwargs = {"detector": load_detector("learned").read_frame} if policy_name == "pid" else {}
    policy = make_policy(policy_name, env.unwrapped.robot_config, **kwargs)
    values = []
    for seed in range(episodes):
        log, _ = run_episode(env, policy, seed)
        values.append(metrics.episode_metrics(log)[key])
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
