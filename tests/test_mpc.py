"""The MPC policy on the real simulator: inside a TorchRL collector, and through the episode recipe."""

import json
import runpy
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from cstwm_envs.visualize import draw_plan_panel
from cstwm_torchrl.planning.cem import PlannerBudget
from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig, save_transition

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "run_episodes.py"
TINY_BUDGET = PlannerBudget(horizon=2, candidates=4, elites=2, iterations=1, sampling_steps=1)


@pytest.fixture(scope="module")
def cpu_checkpoint(tmp_path_factory):
    """An untrained transition at the ``cpu`` preset (the shipped VAE's 4x16x16 latents), saved to disk."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("world_model")
    save_transition(CausalTransition(TransitionConfig.preset("cpu")), path)
    return path


def test_mpc_policy_runs_inside_a_torchrl_collector_on_the_simulator(cpu_checkpoint):
    from torchrl.collectors import Collector
    from torchrl.envs import InitTracker, TransformedEnv

    from cstwm_torchrl import make_env, task_of
    from cstwm_torchrl.planning.mpc import MPCPolicy

    policy = MPCPolicy.from_checkpoint(cpu_checkpoint, TINY_BUDGET)
    env = TransformedEnv(make_env("hall", "val", episode_seeds=[0, 1], max_episode_steps=10), InitTracker())
    collector = Collector(env, policy, frames_per_batch=11, total_frames=11, auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["action"].shape == (11, 3) and batch["plan_actions"].shape == (11, 2, 3)
    assert batch["plan_evidence"].shape == (11, 2, 2) and batch["plan_return"].shape == (11, 1)
    assert batch["latent"].shape == (11, 4, 16, 16) and batch["evidence"].shape == (11, 2)
    high = torch.as_tensor(task_of(env).robot_config.action_high)
    assert torch.all(batch["action"].abs() <= high + 1e-6)
    # the first action is the first step of the chosen sequence; episodes restart after 10 steps
    torch.testing.assert_close(batch["action"], batch["plan_actions"][:, 0])
    assert batch["is_init"].reshape(-1).tolist() == [True] + [False] * 9 + [True]
    env.close()


def test_a_budget_with_prior_candidates_adds_the_bc_prior_and_plans_around_it(cpu_checkpoint):
    from dataclasses import replace

    from cstwm_torchrl import make_env
    from cstwm_torchrl.baselines.reactive import ReactivePolicy
    from cstwm_torchrl.evaluation.methods import MethodSpec, method_checkpoints
    from cstwm_torchrl.planning.mpc import MPCPolicy

    budget = replace(TINY_BUDGET, candidates=6, prior_candidates=2)
    policy = MPCPolicy.from_checkpoint(cpu_checkpoint, budget)
    env = make_env("hall", "val", episode_seeds=[0], max_episode_steps=10)
    td = env.rollout(3, policy)
    bc = ReactivePolicy.load()
    expected = bc.actions(td["rgb"], td["prev_action"])
    torch.testing.assert_close(td["prior_action"], expected)   # the shipped BC baseline's executed action
    env.close()
    with pytest.raises(ValueError, match="needs a budget with prior candidates"):
        MPCPolicy.from_checkpoint(cpu_checkpoint, TINY_BUDGET, prior="cstwm_torchrl/checkpoints/bc_cpu")
    assert "prior" in method_checkpoints(MethodSpec.parse("cst-wm@cpu,prior_candidates=8"))
    assert "prior" not in method_checkpoints(MethodSpec.parse("cst-wm"))


def test_a_world_model_planner_keeps_the_target_belief_and_its_imagined_steps_move_the_point(cpu_checkpoint):
    from cstwm_torchrl import make_env
    from cstwm_torchrl.planning.mpc import MPCPolicy
    from cstwm_torchrl.planning.objective import RewardConfig

    reward = RewardConfig.parse("paper,pursuit_weight=1,range_weight=1,belief_velocity_window=2,belief_coast=1")
    policy = MPCPolicy.from_checkpoint(cpu_checkpoint, TINY_BUDGET, reward=reward)
    assert policy.planner.carried_keys == ("target_belief",)
    assert (policy.memories[0].velocity_window, policy.memories[0].coast) == (10, 5)
    env = make_env("hall", "val", episode_seeds=[0], max_episode_steps=10)
    td = env.rollout(3, policy)
    env.close()
    assert td["target_belief"].shape == (3, 6) and torch.isfinite(td["plan_return"]).all()
    # one imagined step of the planner's world model: the robot and the belief's point both move
    state = td[-1].select("latent", "evidence", "pose", "prev_action").unsqueeze(0).clone()
    state["target_belief"] = torch.tensor([[2.0, 0.0, 1.0, -0.5, 0.0, 1.0]])
    state["action"] = torch.tensor([[0.5, 0.0, 0.0]])
    out = policy.planner.env.world_model(state.clone())
    torch.testing.assert_close(out["target_belief"], torch.tensor([[2.2, -0.1, 1.0, -0.5, 0.0, 1.0]]))
    assert not torch.equal(out["pose"], state["pose"]) and out["reward"].shape == (1, 1)


def test_mpc_recipe_writes_results_and_a_video_with_the_plan(cpu_checkpoint, tmp_path, monkeypatch):
    out = tmp_path / "mpc"
    method = f"tiny={cpu_checkpoint}@cpu,candidates=8,elites=2,iterations=1"  # a quarter of the cpu budget's candidates
    monkeypatch.setattr(sys, "argv", ["run_episodes.py", "--method", method, "--family", "hall", "--split", "val",
                                      "--episodes", "1", "--max-steps", "10", "--out", str(out)])
    runpy.run_path(str(RECIPE), run_name="__main__")
    episodes = json.loads((out / "episodes.json").read_text())["episodes"]
    assert len(episodes) == 1 and 0 <= episodes[0]["action_limited_rate"] <= 1
    assert "CST-WM" in (out / "summary.md").read_text()
    video = cv2.VideoCapture(str(out / "videos" / "seed_0000.mp4"))
    ok, frame = video.read()
    # egocentric view + map (256 each) + evidence bars (64) + the plan panel (96)
    assert ok and frame.shape[1] == 256 + 256 + 64 + 96
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == episodes[0]["metrics"]["length"] + 1


def test_plan_panel_draws_one_column_per_imagined_step():
    empty = draw_plan_panel(None, height=64)
    full = draw_plan_panel(np.array([[1.0, 1.0], [1.0, 1.0]]), height=64)
    none = draw_plan_panel(np.array([[0.0, 0.0], [0.0, 0.0]]), height=64)
    assert empty.shape == full.shape == (64, 96, 3) and empty.dtype == np.uint8
    assert np.array_equal(empty, none)                # zero evidence draws no bars
    assert (full != empty).any(axis=2).sum() > 500    # full bars fill both tracks
    with pytest.raises(ValueError, match=r"\[T, 2\]"):
        draw_plan_panel(np.zeros((3, 3)), height=64)


def test_a_world_model_planner_with_the_seen_term_remembers_what_the_shipped_heads_read(cpu_checkpoint):
    from cstwm_torchrl import make_env
    from cstwm_torchrl.planning.belief import SeenObstacleMemory
    from cstwm_torchrl.planning.mpc import MPCPolicy
    from cstwm_torchrl.planning.objective import RewardConfig
    from cstwm_torchrl.world_model.latent_head import SHIPPED_FREE_SPACE_HEAD, SHIPPED_PEOPLE_SPACE_HEAD

    reward = RewardConfig.parse("paper,seen_weight=1,seen_memory=2,people_memory=1")
    with pytest.raises(ValueError, match="need a free-space head"):
        MPCPolicy.from_checkpoint(cpu_checkpoint, TINY_BUDGET, reward=reward)
    policy = MPCPolicy.from_checkpoint(cpu_checkpoint, TINY_BUDGET, reward=reward,
                                       free_space_head=SHIPPED_FREE_SPACE_HEAD,
                                       people_space_head=SHIPPED_PEOPLE_SPACE_HEAD)
    [memory] = policy.memories
    assert isinstance(memory, SeenObstacleMemory) and policy.planner.carried_keys == ("seen_obstacles",)
    # 2 s of obstacle points, then 1 s of person points, 8 columns a step: the planner's env is sized to it
    assert memory.entry_shape == (10 * 8 + 5 * 8, 3) == tuple(policy.planner.env.state_spec["seen_obstacles"].shape)
    env = make_env("apartment", "val", episode_seeds=[0], max_episode_steps=10)
    td = env.rollout(3, policy)
    env.close()
    points = td["seen_obstacles"]
    assert points.shape == (3, *memory.entry_shape) and torch.isfinite(td["plan_return"]).all()
    # what one step saw is still there, where it was, two steps later (the points are in the odometry frame)
    torch.testing.assert_close(points[2, 16:24], points[0, :8])
    policy.reset()
    assert memory.points is None
