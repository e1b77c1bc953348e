"""The objective's terms beyond the paper: the robot's clearance (labels from the scene geometry, the
clearance term), the target's centring and the blind motion; the named objectives; and planners that the
clearance term turns away from a wall and the blind-motion term keeps from backing blind, in hand-built states."""

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from cstwm_envs.geometry import Box, Cylinder, ObstacleMap
from cstwm_envs.robot import RobotConfig
from cstwm_envs.world import HUMAN_RADIUS, PlanarWorld
from cstwm_torchrl.evaluation import MethodSpec
from cstwm_torchrl.planning.cem import PlannerBudget, TrackingCEMPlanner
from cstwm_torchrl.planning.objective import (OBJECTIVES, TASK_TARGET_SCALE, RewardConfig, TrackingReward,
                                              box_offset)
from cstwm_torchrl.planning.world_model_env import (ImaginedTrackingEnv, Kinematics, objective_modules,
                                                    start_state, world_model_modules)
from cstwm_torchrl.world_model.diffusion import DiffusionTransition
from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig

ROBOT = RobotConfig()
R = ROBOT.radius
# a wall whose face is at x = 4.9, a pillar of radius 0.3 at (2, 8), in a 10 m square
SCENE = ObstacleMap(boxes=[Box((5.0, 5.0), (0.1, 3.0))], cylinders=[Cylinder((2.0, 8.0), 0.3)], bounds=(0, 0, 10, 10))


def world(start, people=((8.5, 1.0),)):
    spots = [np.asarray(p, float) for p in people]
    return PlanarWorld(ROBOT, SCENE, np.asarray([*start, 0.0], float), [np.stack([p, p]) for p in spots],
                       [np.zeros(20)] * len(spots), np.zeros(len(spots)))


# --------------------------------------------------------------------------- clearance labels
def test_clearance_equals_the_geometry_of_a_hand_built_scene():
    w = world((4.0, 5.0))
    assert w.clearance() == pytest.approx(0.9 - R)                    # the wall face, 0.9 m away
    points = np.array([[4.0, 5.0], [2.0, 7.0], [0.5, 1.0], [4.9 - R, 5.0], [8.0, 1.0]])
    expected = [0.9 - R, 0.7 - R, 0.5 - R, 0.0, 0.5 - R - HUMAN_RADIUS]  # wall, pillar, bounds, touch, the target
    np.testing.assert_allclose(w.clearance(points), expected, atol=1e-12)
    assert w.clearance(points.reshape(5, 1, 2)).shape == (5, 1)
    # every person counts, the target included; the nearest one wins
    crowded = world((4.0, 5.0), people=((8.5, 1.0), (3.0, 5.0)))
    assert crowded.clearance() == pytest.approx(1.0 - R - HUMAN_RADIUS)
    with pytest.raises(ValueError, match=r"xy must be \[\.\.\., 2\]"):
        w.clearance(np.zeros(3))


def test_task_reports_the_clearance_of_every_step(make_task):
    env = make_task(scene_family="hall", image_size=32, num_distractors=1, max_episode_steps=12)
    _, info = env.reset(seed=0)
    task = env.unwrapped
    for _ in range(3):
        assert info["clearance"].item() == pytest.approx(task.world.clearance(), abs=1e-6)
        assert info["clearance"].item() > 0
        _, _, _, _, info = env.step(np.array([0.6, 0.2, 0.3], dtype=np.float32))


# --------------------------------------------------------------------------- the terms and the presets
def test_named_objectives_paper_is_the_papers_equation_and_tracking_adds_the_terms():
    assert RewardConfig.preset("paper") == RewardConfig(target_scale=TASK_TARGET_SCALE)
    assert RewardConfig.preset("paper").inputs == ("evidence", "action", "prev_action", "displacement")
    tracking = RewardConfig.preset("tracking")  # the val sweep's choice: the centring term, the clearance term off
    assert tracking.clearance_weight == 0 and tracking.centring_weight > 0 and tracking.clearance_margin > 0
    assert TrackingReward(tracking).in_keys == ["evidence", "action", "prev_action", "displacement", "target_offset"]
    both = RewardConfig.preset("tracking", clearance_weight=2.0)
    assert TrackingReward(both).in_keys == ["evidence", "action", "prev_action", "displacement", "clearance",
                                            "target_offset"]
    assert RewardConfig.preset("tracking", clearance_weight=2.0, centring_weight=0).inputs[-1] == "clearance"
    assert set(OBJECTIVES) == {"paper", "tracking"}
    with pytest.raises(ValueError, match="unknown objective 'nice'; choose one of"):
        RewardConfig.preset("nice")
    for bad in (dict(clearance_weight=-1.0), dict(centring_weight=float("nan")), dict(clearance_margin=0.0),
                dict(clearance_weight=True)):
        with pytest.raises(ValueError, match="RewardConfig.clearance_margin|must be a finite number >= 0"):
            RewardConfig(**bad)


def test_each_term_on_hand_made_inputs():
    n = 5
    evidence = torch.tensor([[1.0, TASK_TARGET_SCALE ** 2]]).expand(n, 2)  # visible at the reference scale
    zeros = torch.zeros(n, 3)
    clearance = torch.tensor([0.0, 0.15, 0.3, 1.0, -0.1])
    offset = torch.tensor([0.0, 0.5, -1.0, 0.2, 0.0])
    base = TrackingReward(RewardConfig.preset("paper"))(evidence, zeros, zeros, torch.zeros(n))[:, 0]
    torch.testing.assert_close(base, torch.ones(n))
    term = TrackingReward(RewardConfig.preset("paper", clearance_weight=2.0, clearance_margin=0.3))
    got = term(evidence, zeros, zeros, torch.zeros(n), clearance=clearance)[:, 0] - base
    torch.testing.assert_close(got, torch.tensor([-2.0, -1.0, 0.0, 0.0, -2.0 * 0.4 / 0.3]))
    centring = TrackingReward(RewardConfig.preset("paper", centring_weight=0.5))
    got = centring(evidence, zeros, zeros, torch.zeros(n), target_offset=offset)[:, 0] - base
    torch.testing.assert_close(got, -0.5 * offset.abs())
    # an unseen target costs no centring: the term is weighted by H_vis
    unseen = centring(torch.zeros(n, 2), zeros, zeros, torch.zeros(n), target_offset=offset)
    torch.testing.assert_close(unseen[:, 0], torch.full((n,), -TASK_TARGET_SCALE))
    with pytest.raises(ValueError, match="clearance term is on but no clearance was given"):
        term(evidence, zeros, zeros, torch.zeros(n))
    with pytest.raises(ValueError, match=r"target_offset must be \[\.\.\.\] = \(5,\)"):
        centring(evidence, zeros, zeros, torch.zeros(n), target_offset=offset[:3])


def test_box_offset_is_the_box_centre_from_the_image_centre():
    boxes = torch.tensor([[0.4, 0.1, 0.6, 0.9], [0.0, 0.0, 0.2, 0.5], [0.8, 0.2, 1.0, 0.6], [-1.0, -1.0, -1.0, -1.0]])
    torch.testing.assert_close(box_offset(boxes), torch.tensor([0.0, -0.8, 0.8, 0.0]))
    with pytest.raises(ValueError, match=r"box must be \[\.\.\., 4\]"):
        box_offset(torch.zeros(3, 2))


# --------------------------------------------------------------------------- in a planner
class WallClearance(nn.Module):
    """A stand-in for a clearance read-out: the robot disc's clearance to the wall face at x = 4.9 of
    :data:`SCENE` (the odometry is the world position here), from the imagined pose."""

    def forward(self, pose):
        return torch.as_tensor(SCENE.signed_distance(pose[..., :2].double().numpy()), dtype=pose.dtype) - R


def wall_planner(reward_config, seed=0):
    reward = TrackingReward(reward_config, ROBOT)
    kinematics, reward_module, carry = objective_modules(ROBOT, reward)
    clearance = TensorDictModule(WallClearance(), in_keys=["pose"], out_keys=["clearance"])
    env = ImaginedTrackingEnv(TensorDictSequential(kinematics, clearance, reward_module, carry), (1, 1, 1), ROBOT)
    return TrackingCEMPlanner(env, PlannerBudget(horizon=3, candidates=64, elites=8, iterations=3), seed=seed)


def test_the_clearance_term_turns_the_planner_away_from_a_wall():
    # facing the wall 0.05 m from a touch, the target in view at the reference scale whatever the robot does
    state = start_state(torch.zeros(1, 1, 1), torch.tensor([1.0, TASK_TARGET_SCALE ** 2]),
                        torch.tensor([4.9 - R - 0.05, 5.0, 0.0]), torch.zeros(3))
    paper = wall_planner(RewardConfig.preset("paper"))(state.clone())
    assert paper["plan_return"].item() == pytest.approx(3.0)  # every candidate scores alike: no wall in the Eq.
    for seed in range(3):
        out = wall_planner(RewardConfig.preset("paper", clearance_weight=2.0, clearance_margin=0.3), seed)(state.clone())
        assert out["action"][0] < -0.2  # backs off the wall at once
        final = Kinematics(ROBOT)(state["pose"], out["plan_actions"][0])[0]
        for action in out["plan_actions"][1:]:
            final = Kinematics(ROBOT)(final, action)[0]
        assert WallClearance()(final).item() > 0.3  # and ends the plan beyond the margin


def tiny_world_model():
    config = TransitionConfig(latent_size=8, patch_size=2, hidden=32, depth=2, heads=2, ffn=64)
    return DiffusionTransition(CausalTransition(config, ROBOT)).eval()


def test_a_world_model_without_the_read_outs_is_refused_the_extra_terms():
    with pytest.raises(ValueError, match=r"the objective reads \['clearance', 'target_offset'\], which this world "
                                         r"model's imagined state does not have"):
        world_model_modules(tiny_world_model(), 2, reward=TrackingReward(
            RewardConfig.preset("tracking", clearance_weight=2.0), ROBOT))
    with pytest.raises(ValueError, match=r"reads \['clearance'\]"):
        ImaginedTrackingEnv.from_world_model(tiny_world_model(), 2, reward=TrackingReward(
            RewardConfig.preset("paper", clearance_weight=1.0), ROBOT))


def test_a_methods_objective_is_part_of_its_label():
    spec = MethodSpec.parse("sim-cem@robot:tracking")
    assert (spec.objective, spec.budget, spec.label, str(spec)) == ("tracking", "robot", "sim-cem@robot:tracking",
                                                                   "sim-cem@robot:tracking")
    assert MethodSpec.parse("cst-wm:paper") == MethodSpec.parse("cst-wm") and MethodSpec("cst-wm").label == "cst-wm"
    assert MethodSpec.parse("no_mask=runs/x:tracking").label == "no_mask:tracking"
    with pytest.raises(ValueError, match="'pid' does not plan; ':tracking' applies to planners only"):
        MethodSpec.parse("pid:tracking")
    with pytest.raises(ValueError, match="unknown objective 'fast'"):
        MethodSpec.parse("sim-cem:fast")
    with pytest.raises(ValueError, match="':' must be followed by an objective name"):
        MethodSpec.parse("sim-cem:")


def test_an_objective_is_written_as_a_preset_with_fields_replaced():
    assert RewardConfig.parse("tracking") == RewardConfig.preset("tracking")
    assert RewardConfig.parse("tracking,centring_weight=0,clearance_margin=0.5") == RewardConfig.preset(
        "tracking", centring_weight=0.0, clearance_margin=0.5)
    spec = MethodSpec.parse("cst-wm:tracking,centring_weight=0,clearance_weight=2")
    assert spec.label == "cst-wm:tracking,centring_weight=0,clearance_weight=2" and spec.clearance_head is not None
    assert MethodSpec.parse("cst-wm:tracking").clearance_head is not None  # the centring term's offset
    assert MethodSpec.parse("cst-wm:tracking,centring_weight=0").clearance_head is None  # no term left to read
    assert MethodSpec.parse("sim-cem:tracking").clearance_head is None  # the simulator reads both itself
    spec = MethodSpec.parse("cst-wm@cpu,horizon=6:tracking,scale_weight=3")  # a budget written the same way
    assert (spec.budget, spec.objective, spec.denoising_passes) == ("cpu,horizon=6", "tracking,scale_weight=3", 36)
    assert spec.label == "cst-wm@cpu,horizon=6:tracking,scale_weight=3"
    for bad, message in (("tracking,speed=1", "'speed=1' is not FIELD=VALUE with a field of RewardConfig"),
                         ("tracking,centring_weight", "is not FIELD=VALUE"),
                         ("tracking,centring_weight=lots", "centring_weight must be a number, got 'lots'"),
                         ("tracking,centring_weight=-1", "must be a finite number >= 0")):
        with pytest.raises(ValueError, match=message):
            RewardConfig.parse(bad)


def test_the_reward_module_reads_its_in_keys_in_order_whichever_terms_are_on():
    """Positional inputs follow in_keys, as a TensorDictModule passes them: with only the centring term on,
    the fifth input is the target offset, not a clearance."""
    from tensordict import TensorDict

    n = 4
    state = TensorDict(evidence=torch.tensor([[1.0, TASK_TARGET_SCALE ** 2]]).expand(n, 2), action=torch.zeros(n, 3),
                       prev_action=torch.zeros(n, 3), displacement=torch.zeros(n), clearance=torch.zeros(n),
                       target_offset=torch.tensor([0.0, 0.5, -1.0, 1.0]), batch_size=[n])
    for overrides, expected in (({}, 1 - 0.5 * state["target_offset"].abs()),
                                (dict(clearance_weight=2.0, centring_weight=0.0), torch.full((n,), 1 - 2.0)),
                                (dict(clearance_weight=2.0), 1 - 2.0 - 0.5 * state["target_offset"].abs())):
        reward = TrackingReward(RewardConfig.preset("tracking", **overrides), ROBOT)
        module = TensorDictModule(reward, in_keys=reward.in_keys, out_keys=["reward"])
        torch.testing.assert_close(module(state.clone())["reward"][:, 0], expected)
    with pytest.raises(ValueError, match="6 inputs were given"):
        TrackingReward(RewardConfig.preset("tracking"))(*[state[k] for k in reward.in_keys])


def test_the_blind_cost_is_the_part_of_the_move_outside_the_cameras_view():
    v = ROBOT.v_max
    s = v / np.sqrt(2)
    actions = torch.tensor([[v, 0.0, 0.0], [s, s, 1.0], [0.0, v, 0.0], [-s, s, 0.0], [-0.6, 0.0, 0.0],
                            [0.0, -0.6, -1.0], [0.0, 0.0, 1.2]])
    reward = TrackingReward(RewardConfig.preset("paper", blind_weight=2.0), ROBOT)
    # ahead and at the view's 45-degree edge: nothing; a strafe: sin 45 of it; beyond 135 degrees or back: all
    torch.testing.assert_close(reward.blind_cost(actions),
                               torch.tensor([0.0, 0.0, np.sin(np.pi / 4), 1.0, 0.5, 0.5 * np.sin(np.pi / 4), 0.0]))
    evidence = torch.tensor([[1.0, TASK_TARGET_SCALE ** 2]]).expand(7, 2)
    base = TrackingReward(RewardConfig.preset("paper"), ROBOT)(evidence, actions, actions, torch.zeros(7))
    got = reward(evidence, actions, actions, torch.zeros(7)) - base
    torch.testing.assert_close(got[:, 0], -2.0 * reward.blind_cost(actions))
    # an objective without it keeps its digest (the committed records of earlier objectives stay valid)
    assert "blind_weight" not in RewardConfig.preset("tracking").digest_dict()


def test_the_blind_term_keeps_the_planner_from_backing_away_blind():
    # the target detected 0.5 m ahead, far inside the following distance: the range term asks to back away
    belief = torch.tensor([0.5, 0.0, 0.0, 0.0, 0.0, 1.0])
    state = start_state(torch.zeros(1, 1, 1), torch.tensor([1.0, TASK_TARGET_SCALE ** 2]), torch.zeros(3),
                        torch.zeros(3))
    state.set("target_belief", belief)

    def blind_metres(config, seed):
        env = ImaginedTrackingEnv(TensorDictSequential(*objective_modules(ROBOT, TrackingReward(config, ROBOT))),
                                  (1, 1, 1), ROBOT)
        planner = TrackingCEMPlanner(env, PlannerBudget(horizon=4, candidates=64, elites=8, iterations=3), seed=seed)
        actions = planner(state.clone())["plan_actions"]
        return float(TrackingReward(config, ROBOT).blind_cost(actions).sum() * ROBOT.v_max * ROBOT.dt)

    config = RewardConfig.preset("paper", range_weight=1.0)
    for seed in range(3):
        # metres commanded outside the view over the horizon: it backs blind without the term, hardly with it
        assert blind_metres(config, seed) > 0.3
        assert blind_metres(RewardConfig.preset("paper", range_weight=1.0, blind_weight=2.0), seed) < 0.05
