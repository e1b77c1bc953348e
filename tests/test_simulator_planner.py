"""CEM on the simulator (``sim-cem``): rollouts leave the episode untouched, and the returned plan
scores in the real episode exactly what the planner computed for it."""

import numpy as np
import pytest
import torch

from cstwm_torchrl.data.detectors import load_detector
from cstwm_torchrl.planning.belief import TargetMotion
from cstwm_torchrl.data.tracking_env import make_env, task_of
from cstwm_torchrl.evaluation import BenchmarkConfig, MethodSpec, build_method, run_episode
from cstwm_torchrl.planning.cem import PlannerBudget, PlannerConfig
from cstwm_torchrl.planning.objective import RewardConfig, TrackingReward, box_offset
from cstwm_torchrl.planning.simulator_cem import SimulatorCEMPlanner, SimulatorRollout
from cstwm_torchrl.planning.world_model_env import start_state

SIZE = 32  # small views: these tests step the simulator a few hundred times


def episode(steps=12):
    env = make_env("hall", "val", image_size=SIZE, num_distractors=1, max_episode_steps=steps, episode_seeds=[0])
    return env, env.reset()


def step(env, td, action):
    return env.step(td.set("action", torch.as_tensor(action, dtype=torch.float32)))["next"]


def test_rollout_restores_the_episode_and_reads_what_stepping_reads():
    actions = torch.tensor([[0.4, 0.0, 0.5], [0.8, 0.3, -0.5], [0.0, 0.0, 0.0]]).expand(2, 3, 3).clone()
    actions[1] *= -1
    env, td = episode()
    td = step(env, td, [0.3, 0.0, 0.0])
    rollout = SimulatorRollout(load_detector("segmentation"))
    with pytest.raises(RuntimeError, match="attach"):
        rollout(actions)
    rollout.attach(task_of(env))
    out = rollout(actions)
    assert out["evidence"].shape == (2, 3, 2) and out["pose"].shape == (2, 3, 3) and out["steps"] == 3
    after_rollout = step(env, td, [0.5, 0.0, 0.2])

    # a second copy of the episode, never rewound: the same step gives the identical frame
    twin, twin_td = episode()
    twin_td = step(twin, twin_td, [0.3, 0.0, 0.0])
    twin_task = task_of(twin)
    state = twin_task.get_state_dict()
    untouched = step(twin, twin_td.clone(), [0.5, 0.0, 0.2])
    assert torch.equal(after_rollout["rgb"], untouched["rgb"]) and torch.equal(after_rollout["pose"], untouched["pose"])
    # and stepping a candidate for real reads exactly what the rollout read for it (no state leaks between candidates)
    for index in (1, 0):
        twin_task.set_state_dict(state)
        seen = twin_td
        for t in range(3):
            seen = step(twin, seen, actions[index, t])
            torch.testing.assert_close(out["evidence"][index, t], seen["evidence_any"], rtol=0, atol=0)
            torch.testing.assert_close(out["pose"][index, t], seen["pose"], rtol=0, atol=0)
            # the privileged clearance and the box offset of the objective's extra terms, as the task reports them
            assert out["clearance"][index, t].item() == seen["clearance"].item() > 0
            assert out["target_offset"][index, t].item() == box_offset(seen["box_any"]).item()
    with pytest.raises(ValueError, match=r"\[N, T, 3\]"):
        rollout(actions[0])


@pytest.mark.parametrize("memories", [False, True])  # with the pursuit, range and blocked-motion terms, their memories
def test_plan_return_is_the_objective_of_the_plan_executed_for_real(memories):
    robot = task_of(make_env("hall", "val", image_size=SIZE, max_episode_steps=10)).robot_config
    reward = TrackingReward(RewardConfig.preset("tracking", clearance_weight=2.0, clearance_margin=2.0,  # every term counts
                                                pursuit_weight=float(memories), range_weight=float(memories),
                                                blocked_weight=float(memories)), robot)
    budget = PlannerBudget(horizon=3, candidates=6, elites=2, iterations=2, sampling_steps=1)
    planner = SimulatorCEMPlanner(load_detector("segmentation"), reward, budget, seed=1, rate_limit="project")
    assert planner.denoising_passes == 0
    env, td = episode()
    td = step(env, td, [0.2, 0.0, 0.1])
    planner.attach(task_of(env))
    state = start_state(torch.zeros(4, 16, 16), td["evidence_any"], td["pose"], td["prev_action"])
    # a last-seen point 3.6 m away for both the pursuit and range terms, walking at 0.5 m/s (the point moves)
    belief = torch.tensor([3.0, -2.0, 0.5, 0.0, 1.0, 1.0])
    planes = torch.tensor([[td["pose"][0] + 0.1, td["pose"][1], 1.0, 0.0, 1.0]])  # a remembered wall just ahead
    if memories:
        state.update({"target_belief": belief, "blocked_planes": planes})
        planner.env.size_memories({"blocked_planes": planes.shape})  # one remembered wall, not the default 4 slots
    out = planner(state)
    plan = out["plan_actions"]
    assert plan.shape == (3, 3) and out["plan_evidence"].shape == (3, 2)

    # execute the plan in the (restored) episode and score it with the same objective by hand
    evidence, poses, clearance, offset, seen = [], [td["pose"]], [], [], td
    for t in range(3):
        seen = step(env, seen, plan[t])
        evidence.append(seen["evidence_any"])
        poses.append(seen["pose"])
        clearance.append(seen["clearance"].reshape(()))
        offset.append(box_offset(seen["box_any"]))
    poses = torch.stack(poses)
    displacement = (poses[1:, :2] - poses[:-1, :2]).norm(dim=-1)
    previous = torch.cat([td["prev_action"][None], plan[:-1]])
    walked = TargetMotion(robot)(belief.expand(3, 6), torch.arange(1.0, 4.0))  # step k scores the point k + 1 steps on
    expected = reward(torch.stack(evidence), plan, previous, displacement, clearance=torch.stack(clearance),
                      target_offset=torch.stack(offset), pose=poses[1:], target_belief=walked,
                      blocked_planes=planes.expand(3, 1, 5)).sum()
    assert 0 < min(clearance) < 2.0  # within the (widened) margin: the clearance term is part of the return
    torch.testing.assert_close(out["plan_return"].reshape(()), expected, rtol=0, atol=1e-5)
    torch.testing.assert_close(out["plan_evidence"], torch.stack(evidence), rtol=0, atol=0)
    # projected samples are executed as planned: no step of the plan breaks the rate limit
    assert (plan - previous).abs().max() <= robot.delta_max + 1e-5
    with pytest.raises(ValueError, match="one start state"):
        planner.rollout_returns(state.unsqueeze(0).expand(2).clone(), torch.zeros(2, 6, 3, 3))


def test_near_the_step_limit_only_the_remaining_steps_are_simulated_and_scored():
    env, _ = episode()
    task = task_of(env)
    for _ in range(task.max_episode_steps - 1):  # the task's own limit (make_env's is a TimeLimit above it)
        task.step(np.zeros(3, dtype=np.float32))
    rollout = SimulatorRollout(load_detector("segmentation"))
    rollout.attach(task_of(env))
    out = rollout(torch.zeros(2, 4, 3))
    assert out["steps"] == 1 and out["evidence"].shape == (2, 4, 2)
    assert torch.equal(out["evidence"][:, 1:], out["evidence"][:, :1].expand(2, 3, 2))


def test_sim_cem_runs_as_a_benchmark_method():
    spec = MethodSpec.parse("sim-cem@robot")
    assert spec.plans and not spec.is_world_model and spec.label == "sim-cem@robot" and spec.denoising_passes == 0
    with pytest.raises(ValueError, match="built-in method without a checkpoint"):
        MethodSpec.parse("sim-cem=runs/x")
    with pytest.raises(ValueError, match="rate_limit"):
        BenchmarkConfig(methods=["sim-cem"], rate_limit="clip")
    env = make_env("hall", "val", image_size=64, max_episode_steps=10, episode_seeds=[0])
    policy = build_method(MethodSpec.parse("sim-cem"), task_of(env).robot_config, "segmentation",
                          PlannerConfig(rate_limit="project"))
    record = run_episode(env, policy, 2)
    assert record["steps"] == 2 and record["states"]["action"].shape == (2, 3)
    assert policy.planner.simulator.task is task_of(env)
    assert np.isfinite(record["metrics"]["F"])


def test_sim_cem_keeps_the_seen_memories_of_the_real_views():
    from cstwm_torchrl.evaluation.methods import method_weights
    from cstwm_torchrl.planning.belief import SeenObstacleMemory, SeenViewMemory
    from cstwm_torchrl.world_model.latent_head import SHIPPED_FREE_SPACE_HEAD

    spec = MethodSpec.parse("sim-cem@robot:tracking,seen_weight=1,unseen_weight=0.5")
    assert spec.free_space_head == SHIPPED_FREE_SPACE_HEAD and "free_space_head" in method_weights(spec, "segmentation")
    assert MethodSpec.parse("sim-cem:tracking").free_space_head is None  # no seen term: no head
    env = make_env("hall", "val", image_size=64, max_episode_steps=10, episode_seeds=[0])
    policy = build_method(spec, task_of(env).robot_config, "segmentation", PlannerConfig(rate_limit="project"))
    assert [type(m) for m in policy.memories] == [SeenObstacleMemory, SeenViewMemory]
    record = run_episode(env, policy, 2)
    assert record["steps"] == 2 and np.isfinite(record["metrics"]["F"])
    views = policy.memories[1].views  # [1, memory, 4 + rays]: the two real views, newest first, then empty rows
    assert views.shape[0] == 1 and (views[0, :2, 3] == 1).all() and (views[0, 2:] == 0).all()
