"""The pursuit, range and blocked-motion terms beyond the paper: the target belief's point and memory on
hand-built detections (its velocity fit on a walking target), the terms' values, planners that they turn toward
a hidden target's last-seen point, hold at the following distance from a detected one (and keep up with a walking
one) and keep off a wall just met, the MPC chain that keeps the memories, and the record digests."""

import math
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictSequential

from cstwm_envs.robot import RobotConfig
from cstwm_torchrl.planning.belief import GATE_RANGE_ERROR, MAX_TARGET_SPEED, RANGE_CONSTANT, TargetBelief, TargetMotion
from cstwm_torchrl.planning.cem import PlannerBudget, TrackingCEMPlanner
from cstwm_torchrl.planning.objective import RewardConfig, TrackingReward
from cstwm_torchrl.planning.world_model_env import ImaginedTrackingEnv, Kinematics, objective_modules, start_state

ROBOT = RobotConfig()
HIDDEN = (torch.zeros(2), -torch.ones(4))  # no detection: evidence 0, the detectors' empty box


def belief_at(x, y, hidden=0.0, seen=0.0, vx=0.0, vy=0.0):
    """A hand-built target_belief [6] = (g_x, g_y, v_x, v_y, hidden, seen)."""
    return torch.tensor([x, y, vx, vy, hidden, seen])


def box_at(u, width=0.1):
    """A box whose centre has horizontal offset u in [-1, 1] (image x = (u + 1) / 2)."""
    centre = (u + 1) / 2
    return torch.tensor([centre - width / 2, 0.2, centre + width / 2, 0.8])


def test_the_belief_places_a_detection_by_its_box_and_scale_in_the_odometry_frame():
    belief = TargetBelief(ROBOT, memory=3)
    scale = 0.2  # sqrt(H_area): RANGE_CONSTANT / 0.2 metres away
    # a box at the right edge of a 90-degree view is 45 degrees to the right of the heading
    out = belief(torch.tensor([0.9, scale ** 2]), box_at(1.0), torch.tensor([1.0, 2.0, math.pi / 2]))
    r, heading = RANGE_CONSTANT / scale, math.pi / 2 - math.pi / 4
    torch.testing.assert_close(out, belief_at(1.0 + r * math.cos(heading), 2.0 + r * math.sin(heading), seen=1.0))
    # hidden: the point stays and the belief is active for `memory` steps, then silent
    active = [belief(*HIDDEN, torch.tensor([5.0, 5.0, 0.0])) for _ in range(4)]
    assert [a[4:].tolist() for a in active] == [[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 0.0]]
    assert all(torch.equal(a[:2], out[:2]) for a in active)
    # a detection below the visibility threshold is not one
    assert belief(torch.tensor([0.3, scale ** 2]), box_at(0.0), torch.zeros(3))[4:].tolist() == [0.0, 0.0]
    # seen again at the image centre, straight ahead, then hidden: active about the new point
    belief(torch.tensor([0.9, 0.25]), box_at(0.0), torch.zeros(3))
    torch.testing.assert_close(belief(*HIDDEN, torch.zeros(3)), belief_at(RANGE_CONSTANT / 0.5, 0.0, hidden=1.0))
    belief.reset()  # a new episode: nothing remembered
    assert torch.equal(belief(*HIDDEN, torch.zeros(3)), torch.zeros(6))


def feet_at(distance, robot=ROBOT):
    """The bottom edge y1 of the box of a person whose centre stands ``distance`` m straight ahead: the nearest foot,
    a person's radius nearer, on the floor, seen from the camera's height and pitch."""
    from cstwm_envs.world import HUMAN_RADIUS

    below_axis = math.atan(robot.camera_height / (distance - HUMAN_RADIUS)) - robot.camera_pitch
    return (math.tan(below_axis) / math.tan(robot.fov / 2) + 1) / 2


def test_the_feet_range_reads_the_boxs_bottom_edge_on_the_floor():
    from cstwm_torchrl.planning.belief import FEET_IN_VIEW, target_range

    area = torch.tensor([0.9, (RANGE_CONSTANT / 2.0) ** 2])  # 2 m by the box's area
    for distance in (1.3, 1.6, 2.5):   # nearer than about 1.2 m the frame cuts the feet off
        box = torch.tensor([0.45, 0.2, 0.55, feet_at(distance)])
        assert float(box[3]) < FEET_IN_VIEW
        torch.testing.assert_close(target_range(area, box, ROBOT, feet_weight=1.0), torch.tensor(distance))
        torch.testing.assert_close(target_range(area, box, ROBOT, feet_weight=0.5), torch.tensor((distance + 2.0) / 2))
        assert torch.equal(target_range(area, box, ROBOT), RANGE_CONSTANT / area[1].sqrt())   # w = 0: the area alone
    # feet the frame may cut off, or no box: the area alone
    cut = torch.tensor([0.45, 0.2, 0.55, 0.99])
    torch.testing.assert_close(target_range(area, cut, ROBOT, feet_weight=1.0), torch.tensor(2.0))
    torch.testing.assert_close(target_range(torch.tensor([0.9, 0.0]), -torch.ones(4), ROBOT, feet_weight=1.0),
                               torch.tensor(8.0))   # MAX_RANGE
    # batched, and the belief places the point at the estimate
    boxes = torch.stack([torch.tensor([0.45, 0.2, 0.55, feet_at(d)]) for d in (1.3, 2.5)])
    torch.testing.assert_close(target_range(area.expand(2, 2), boxes, ROBOT, 1.0), torch.tensor([1.3, 2.5]))
    belief = TargetBelief(ROBOT, memory=3, feet_weight=1.0)
    torch.testing.assert_close(belief(area, torch.tensor([0.45, 0.2, 0.55, feet_at(1.3)]), torch.zeros(3))[:2],
                               torch.tensor([1.3, 0.0]))
    with pytest.raises(ValueError, match=r"feet_weight must lie in \[0, 1\]"):
        target_range(area, cut, ROBOT, feet_weight=1.5)
    with pytest.raises(ValueError, match=r"evidence \[\.\.\., 2\] and box \[\.\.\., 4\]"):
        target_range(area, cut[:3], ROBOT)
    with pytest.raises(ValueError, match=r"feet_weight must lie in \[0, 1\]"):
        TargetBelief(ROBOT, feet_weight=-0.1)
    # the objective's setting: a share of the belief's estimate, with a term that reads the belief; off, the
    # digest of every earlier objective is kept
    tracking = "tracking,pursuit_weight=1,range_weight=1,target_scale=0.3"
    assert RewardConfig.parse(f"{tracking},range_feet_weight=0.5").range_feet_weight == 0.5
    assert "range_feet_weight" not in RewardConfig.parse(tracking).digest_dict()
    with pytest.raises(ValueError, match="range_feet_weight is a share"):
        RewardConfig.parse(f"{tracking},range_feet_weight=2")
    with pytest.raises(ValueError, match="range_feet_weight sets the target belief"):
        RewardConfig.parse("tracking,range_feet_weight=0.5")


def test_the_gate_takes_a_detection_beyond_the_targets_reach_for_another_person():
    belief = TargetBelief(ROBOT, memory=3, gate_speed=3.0)  # 0.6 m per 0.2 s step
    ahead = lambda r: (torch.tensor([0.9, (RANGE_CONSTANT / r) ** 2]), box_at(0.0), torch.zeros(3))
    torch.testing.assert_close(belief(*ahead(2.0)), belief_at(2.0, 0.0, seen=1.0))  # the first: accepted
    # 1 m nearer a step later: beyond 0.6 m + GATE_RANGE_ERROR * 1 m, so another person's; the point stays
    assert 0.6 + GATE_RANGE_ERROR * 1.0 < 1.0
    torch.testing.assert_close(belief(*ahead(1.0)), belief_at(2.0, 0.0, hidden=1.0))
    # two steps since the last accepted one reach 1.2 m + 0.3 m: the same detection is now the target's
    torch.testing.assert_close(belief(*ahead(1.0)), belief_at(1.0, 0.0, seen=1.0))
    # after the memory has run out, any detection is the target's again
    for _ in range(4):
        belief(*HIDDEN, torch.zeros(3))
    torch.testing.assert_close(belief(*ahead(6.0)), belief_at(6.0, 0.0, seen=1.0))
    ungated = TargetBelief(ROBOT, memory=3)
    ungated(*ahead(2.0))
    assert ungated(*ahead(1.0))[5] == 1.0  # no gate: every detection is the target's
    with pytest.raises(ValueError, match="gate_speed must be >= 0"):
        TargetBelief(ROBOT, gate_speed=-1.0)
    with pytest.raises(ValueError, match="belief_gate_speed sets the target belief"):
        RewardConfig.preset("tracking", belief_gate_speed=3.0)


def test_the_belief_fits_a_walking_targets_velocity_and_the_imagined_steps_move_its_point():
    belief = TargetBelief(ROBOT, memory=3, velocity_window=6)
    walker = lambda t: torch.tensor([2.0 + 0.6 * ROBOT.dt * t, 1.0 - 0.3 * ROBOT.dt * t])  # (0.6, -0.3) m/s
    offset = lambda point: -math.tan(math.atan2(point[1], point[0])) / math.tan(ROBOT.fov / 2)  # u of its bearing
    seen_at = lambda point: (torch.tensor([0.9, (RANGE_CONSTANT / point.norm()) ** 2]), box_at(offset(point)),
                             torch.zeros(3))
    outs = [belief(*seen_at(walker(t))) for t in range(5)]
    assert all(torch.equal(o[2:4], torch.zeros(2)) for o in outs[:2])  # under half the window: no fit yet
    for out in outs[2:]:
        torch.testing.assert_close(out[2:4], torch.tensor([0.6, -0.3]), rtol=0, atol=1e-4)
    torch.testing.assert_close(outs[-1][:2], walker(4), rtol=0, atol=1e-5)  # g is the newest detection
    # hidden: the point stays where it was seen and no velocity is reported
    hidden = belief(*HIDDEN, torch.zeros(3))
    assert torch.equal(hidden[:2], outs[-1][:2]) and torch.equal(hidden[2:4], torch.zeros(2)) and hidden[4] == 1
    # a detection one step after the gap: the fit runs over the points in the window, the missed step left out
    torch.testing.assert_close(belief(*seen_at(walker(6)))[2:4], torch.tensor([0.6, -0.3]), rtol=0, atol=1e-4)
    # a jump of 1 m a step is faster than anyone walks: the fit is scaled down to MAX_TARGET_SPEED
    runner = TargetBelief(ROBOT, memory=3, velocity_window=2)
    runner(*seen_at(torch.tensor([2.0, 0.0])))
    assert runner(*seen_at(torch.tensor([3.0, 0.0])))[2:4].norm() == pytest.approx(MAX_TARGET_SPEED)
    # the imagined steps: g moves k dt v, the rest stays; with v = 0 the belief is the same to the bit
    motion, start = TargetMotion(ROBOT), belief_at(2.0, 1.0, seen=1.0, vx=0.5, vy=-1.0)
    torch.testing.assert_close(motion(start), belief_at(2.1, 0.8, seen=1.0, vx=0.5, vy=-1.0))
    torch.testing.assert_close(motion(start.expand(3, 6), torch.arange(1.0, 4.0))[:, :2],
                               torch.tensor([[2.1, 0.8], [2.2, 0.6], [2.3, 0.4]]))
    still = belief_at(2.0, 1.0, seen=1.0)
    assert torch.equal(motion(motion(still)), still)
    with pytest.raises(ValueError, match=r"target_belief must be \[..., 6\]"):
        motion(torch.zeros(4))
    with pytest.raises(ValueError, match="velocity_window must be an integer >= 2"):
        TargetBelief(ROBOT, velocity_window=1)
    with pytest.raises(ValueError, match="belief_velocity_window sets the target belief"):
        RewardConfig.preset("tracking", belief_velocity_window=2.0)


def test_a_coasting_belief_moves_a_hidden_targets_point_along_its_last_velocity_for_the_coast():
    walker = lambda t: torch.tensor([2.0 + 0.6 * ROBOT.dt * t, 1.0 - 0.3 * ROBOT.dt * t])  # (0.6, -0.3) m/s
    offset = lambda point: -math.tan(math.atan2(point[1], point[0])) / math.tan(ROBOT.fov / 2)
    seen_at = lambda point: (torch.tensor([0.9, (RANGE_CONSTANT / point.norm()) ** 2]), box_at(offset(point)),
                             torch.zeros(3))
    coasting, still = (TargetBelief(ROBOT, memory=6, velocity_window=4, coast=coast) for coast in (2, 0))
    for t in range(4):
        assert torch.equal(coasting(*seen_at(walker(t))), still(*seen_at(walker(t))))  # the same while detected
    velocity = torch.tensor([0.6, -0.3])
    for t in (4, 5):  # hidden, within the coast: g walks on as the target would, and v is reported
        out = coasting(*HIDDEN, torch.zeros(3))
        torch.testing.assert_close(out[:2], walker(t), rtol=0, atol=1e-4)
        torch.testing.assert_close(out[2:4], velocity, rtol=0, atol=1e-4)
        assert out[4:].tolist() == [1.0, 0.0]
    past = coasting(*HIDDEN, torch.zeros(3))  # past the coast: g stays where the coast ended, v is 0
    torch.testing.assert_close(past[:2], walker(5), rtol=0, atol=1e-4)
    assert torch.equal(past[2:4], torch.zeros(2)) and past[4] == 1.0
    # without a coast the hidden point stays at the last detection (as before the coast existed)
    for _ in range(3):
        out = still(*HIDDEN, torch.zeros(3))
    torch.testing.assert_close(out[:2], walker(3), rtol=0, atol=1e-5)
    assert torch.equal(out[2:4], torch.zeros(2))
    with pytest.raises(ValueError, match="coast must be an integer >= 0"):
        TargetBelief(ROBOT, coast=3)  # no velocity to coast along
    with pytest.raises(ValueError, match="belief_coast .* needs pursuit_weight > 0 and belief_velocity_window > 0"):
        RewardConfig.preset("tracking", pursuit_weight=1.0, belief_coast=2.0)
    with pytest.raises(ValueError, match="belief_coast .* needs pursuit_weight > 0"):
        RewardConfig.preset("tracking", range_weight=1.0, belief_velocity_window=1.0, belief_coast=2.0)


def test_the_belief_keeps_one_memory_per_batch_element_and_checks_shapes():
    belief = TargetBelief(ROBOT, memory=5)
    evidence = torch.tensor([[0.9, 0.04], [0.0, 0.0]])
    boxes = torch.stack([box_at(0.0), -torch.ones(4)])
    belief(evidence, boxes, torch.zeros(2, 3))
    out = belief(torch.zeros(2, 2), -torch.ones(2, 4), torch.zeros(2, 3))
    torch.testing.assert_close(out, torch.stack([belief_at(RANGE_CONSTANT / 0.2, 0.0, hidden=1.0), torch.zeros(6)]))
    with pytest.raises(ValueError, match=r"evidence \[\*B, 2\], evidence_box \[\*B, 4\] and pose \[\*B, 3\]"):
        belief(torch.zeros(2, 2), -torch.ones(2, 4), torch.zeros(3))
    with pytest.raises(ValueError, match="memory must be an integer >= 1"):
        TargetBelief(ROBOT, memory=0)


def assert_the_reward_is_the_papers_less(reward, cost, term, poses, belief):
    """``reward`` over 4 steps with nothing in view is the paper's less ``cost``, and refuses a missing belief;
    returns the paper's four inputs."""
    args = (torch.zeros(4, 2), torch.zeros(4, 3), torch.zeros(4, 3), torch.zeros(4))
    paper = TrackingReward(RewardConfig.preset("paper"), ROBOT)
    torch.testing.assert_close(reward(*args, pose=poses, target_belief=belief)[:, 0], paper(*args)[:, 0] - cost)
    with pytest.raises(ValueError, match=f"{term} term is on but no target_belief was given"):
        reward(*args, pose=poses)
    return args


def test_the_pursuit_cost_is_the_distance_beyond_the_stand_off_and_the_heading_away():
    config = RewardConfig.preset("paper", pursuit_weight=2.0, pursuit_stop=0.5)
    assert config.inputs[-2:] == ("pose", "target_belief") and config.memory_steps(config.pursuit_memory, ROBOT) == 30
    assert config.optional_steps(0.0, ROBOT) == 0 and config.optional_steps(1.0, ROBOT) == 5  # off stays off
    reward = TrackingReward(config, ROBOT)
    point = belief_at(3.0, 0.0, hidden=1.0)
    poses = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi], [0.0, 0.0, math.pi / 2], [2.7, 0.0, math.pi]])
    cost = reward.pursuit_cost(poses, point.expand(4, 6), torch.zeros(4, 3))
    torch.testing.assert_close(cost, torch.tensor([2.5, 2.5 + 1.0, 2.5 + 0.5, 0.0]))  # within d_stop: nothing
    inactive = reward.pursuit_cost(poses, belief_at(3.0, 0.0, seen=1.0).expand(4, 6), torch.zeros(4, 3))
    assert torch.equal(inactive, torch.zeros(4))  # a detected target is not pursued
    args = assert_the_reward_is_the_papers_less(reward, 2.0 * cost, "pursuit", poses, point.expand(4, 6))
    with pytest.raises(ValueError, match=r"target_belief must be \[..., 6\]"):
        reward(*args, pose=poses, target_belief=point[:4].expand(4, 4))
    with pytest.raises(ValueError, match="pursuit_memory must be > 0"):
        RewardConfig.preset("paper", pursuit_memory=0.0)


def test_the_range_cost_is_the_distance_off_the_following_distance_and_the_heading_away():
    from cstwm_torchrl.planning.objective import TASK_TARGET_SCALE

    config = RewardConfig.preset("paper", range_weight=2.0)
    assert config.inputs[-2:] == ("pose", "target_belief")
    reward = TrackingReward(config, ROBOT)
    assert reward.following_distance == pytest.approx(RANGE_CONSTANT / TASK_TARGET_SCALE)  # 1.56 m
    r = reward.following_distance
    detected = belief_at(3.0, 0.0, seen=1.0)
    poses = torch.tensor([[3.0 - r, 0.0, 0.0], [0.0, 0.0, 0.0], [2.5, 0.0, 0.0], [3.0 - r, 0.0, math.pi / 2]])
    cost = reward.range_cost(poses, detected.expand(4, 6), torch.zeros(4, 3))
    # at r* facing it: nothing; too far and too close alike; r* away, facing 90 degrees off: half
    torch.testing.assert_close(cost, torch.tensor([0.0, 3.0 - r, r - 0.5, 0.5]))
    hidden = reward.range_cost(poses, belief_at(3.0, 0.0, hidden=1.0).expand(4, 6), torch.zeros(4, 3))
    assert torch.equal(hidden, torch.zeros(4))  # a hidden target is the pursuit term's
    assert_the_reward_is_the_papers_less(reward, 2.0 * cost, "range", poses, detected.expand(4, 6))
    with pytest.raises(ValueError, match="range_weight needs target_scale > 0"):
        RewardConfig.preset("paper", range_weight=1.0, target_scale=0.0)


@pytest.mark.parametrize("ahead", [3.0, 0.8])
def test_the_range_term_closes_in_on_a_far_target_and_backs_off_a_near_one(ahead):
    # the target is detected straight ahead; the imagined views tell nothing apart (a model that imagines
    # no change of scale), so only the range term ranks the candidates
    state = start_state(torch.zeros(1, 1, 1), torch.zeros(2), torch.zeros(3), torch.zeros(3))
    state.set("target_belief", belief_at(ahead, 0.0, seen=1.0))
    r = TrackingReward(RewardConfig.preset("paper", range_weight=1.0), ROBOT).following_distance
    for seed in range(3):
        out = pursuit_planner(RewardConfig.preset("paper", range_weight=1.0), seed)(state.clone())
        final = state["pose"]
        for action in out["plan_actions"]:
            final = Kinematics(ROBOT)(final, action)[0]
        gap = ahead - final[0]
        assert abs(gap - r) < abs(ahead - r) - 0.2 and abs(final[2]) < 0.3  # nearer r*, still facing it
        assert (out["action"][0] > 0.2) == (ahead > r) and (out["action"][0] < -0.2) == (ahead < r)


def test_the_range_slack_lets_a_target_come_nearer_before_the_robot_backs_off():
    config = RewardConfig.preset("paper", range_weight=1.0, range_slack=0.4)
    reward = TrackingReward(config, ROBOT)
    r = reward.following_distance
    detected = belief_at(3.0, 0.0, seen=1.0)
    poses = torch.tensor([[3.0 - d, 0.0, 0.0] for d in (r + 0.5, r, r - 0.2, r - 0.4, r - 0.7)])
    cost = reward.range_cost(poses, detected.expand(5, 6), torch.zeros(5, 3))
    torch.testing.assert_close(cost, torch.tensor([0.5, 0.0, 0.0, 0.0, 0.3]))  # beyond r*, within the band, nearer
    assert "range_slack" not in RewardConfig.preset("paper", range_weight=1.0).digest_dict()  # earlier digests kept
    # a target 0.25 m nearer than r* straight ahead: backed off from at full speed without the slack; with it
    # nothing ranks the moves within the band, and the plan ends in it
    state = start_state(torch.zeros(1, 1, 1), torch.zeros(2), torch.zeros(3), torch.zeros(3))
    state.set("target_belief", belief_at(r - 0.25, 0.0, seen=1.0))
    for seed in range(3):
        assert pursuit_planner(RewardConfig.preset("paper", range_weight=1.0), seed)(state.clone())["action"][0] < -0.45
        out = pursuit_planner(config, seed)(state.clone())
        final = state["pose"]
        for action in out["plan_actions"]:
            final = Kinematics(ROBOT)(final, action)[0]
        assert out["action"][0] > -0.3 and r - 0.4 <= r - 0.25 - final[0] <= r
    for bad in ({"range_slack": 0.4}, {"range_weight": 1.0, "range_slack": r}):
        with pytest.raises(ValueError, match="range_slack is a band"):
            RewardConfig.preset("paper", **bad)


def test_the_range_term_keeps_up_with_a_target_walking_away_only_with_its_velocity():
    # detected straight ahead at the following distance, walking away at 0.8 m/s; views tell nothing apart
    config = RewardConfig.preset("paper", range_weight=1.0)
    r = TrackingReward(config, ROBOT).following_distance
    state = start_state(torch.zeros(1, 1, 1), torch.zeros(2), torch.zeros(3), torch.zeros(3))
    for seed in range(3):
        for speed in (0.0, 0.8):
            state.set("target_belief", belief_at(r, 0.0, seen=1.0, vx=speed))
            out = pursuit_planner(config, seed)(state.clone())
            if speed:  # sets off after it as fast as the rate limit allows, and keeps going
                assert out["action"][0] > 0.35 and out["plan_actions"][:, 0].mean() > 0.35
            else:      # a target standing at r*: nothing to gain by moving
                assert out["action"][0].abs() < 0.2


def pursuit_planner(config, seed=0):
    env = ImaginedTrackingEnv(TensorDictSequential(*objective_modules(ROBOT, TrackingReward(config, ROBOT))),
                              (1, 1, 1), ROBOT)
    return TrackingCEMPlanner(env, PlannerBudget(horizon=4, candidates=64, elites=8, iterations=3), seed=seed)


def test_env_rollout_carries_the_memories_the_objective_reads_from_step_to_step():
    from torchrl.envs.utils import check_env_specs

    config = RewardConfig.preset("paper", range_weight=1.0, blocked_weight=1.0)
    env = ImaginedTrackingEnv(TensorDictSequential(*objective_modules(ROBOT, TrackingReward(config, ROBOT))),
                              (1, 1, 1), ROBOT)
    assert env.carried_keys == ("target_belief", "blocked_planes")
    assert env.observation_spec["target_belief"].shape == (6,) and env.state_spec["blocked_planes"].shape == (4, 5)
    check_env_specs(env)
    state = start_state(torch.zeros(1, 1, 1), torch.tensor([0.9, 0.05]), torch.zeros(3), torch.zeros(3))
    with pytest.raises(KeyError, match=r"missing \['target_belief', 'blocked_planes'\]"):
        env.reset(state)
    state["target_belief"] = belief_at(2.0, 0.0, seen=1.0, vx=1.0, vy=-0.5)
    planes = torch.zeros(4, 5)
    planes[0] = torch.tensor([0.5, 0.0, 1.0, 0.0, 1.0])  # a wall met 0.5 m ahead
    state["blocked_planes"] = planes
    start = env.reset(state).expand(2).clone()
    rollout = env.rollout(3, auto_reset=False, tensordict=start)
    # every step moves the point by dt v (0.2 s steps); the half-planes stay as the start state had them
    g = rollout["next", "target_belief"][..., :2]
    expected = torch.tensor([2.0, 0.0]) + torch.arange(1, 4)[:, None] * ROBOT.dt * torch.tensor([1.0, -0.5])
    torch.testing.assert_close(g, expected.expand(2, 3, 2))
    torch.testing.assert_close(rollout["next", "blocked_planes"], planes.expand(2, 3, 4, 5))


def test_the_pursuit_term_turns_the_planner_toward_where_the_hidden_target_was_seen():
    # the target was last seen 3 m to the robot's left; nothing is in view, whatever the robot does
    state = start_state(torch.zeros(1, 1, 1), torch.zeros(2), torch.zeros(3), torch.zeros(3))
    paper = pursuit_planner(RewardConfig.preset("paper"))(state.clone())
    assert paper["plan_return"].item() == pytest.approx(-4 * RewardConfig.preset("paper").target_scale)  # all alike
    with pytest.raises(KeyError, match=r"reads \['target_belief'\] from the start state"):
        pursuit_planner(RewardConfig.preset("paper", pursuit_weight=1.0))(state.clone())
    state.set("target_belief", belief_at(0.0, 3.0, hidden=1.0))
    for seed in range(3):
        out = pursuit_planner(RewardConfig.preset("paper", pursuit_weight=1.0), seed)(state.clone())
        assert out["action"][2] > 0.2 and out["action"][1] > 0  # turns left and moves left at once
        final = state["pose"]
        for action in out["plan_actions"]:
            final = Kinematics(ROBOT)(final, action)[0]
        assert (final[:2] - state["target_belief"][:2]).norm() < 3.0 - 0.2 and final[2] > 0.2  # nearer, facing it more


def test_the_mpc_policy_keeps_a_belief_only_for_an_objective_that_reads_it():
    from tensordict import TensorDict

    from cstwm_torchrl.planning.mpc import MPCPolicy

    policy = MPCPolicy.on_simulator(ROBOT, reward=RewardConfig.preset("tracking", pursuit_weight=1.0,
                                                                      pursuit_memory=1.0, belief_gate_speed=2.0))
    [belief] = policy.memories
    assert isinstance(belief, TargetBelief) and belief.memory == 5 and belief.gate_speed == 2.0  # 1 s of 0.2 s steps
    assert policy.planner.carried_keys == ("target_belief",)
    assert MPCPolicy.on_simulator(ROBOT, reward=RewardConfig.preset("tracking")).memories == []
    # the chain's belief module reads the detector's outputs and the odometry
    module = next(m for m in policy.module if getattr(m, "module", None) is belief)
    assert module.in_keys == ["evidence", "evidence_box", "pose"] and module.out_keys == ["target_belief"]
    seen = TensorDict(evidence=torch.tensor([0.9, 0.04]), evidence_box=box_at(0.0), pose=torch.zeros(3))
    module(seen)
    hidden = module(TensorDict(evidence=HIDDEN[0], evidence_box=HIDDEN[1], pose=torch.zeros(3)))
    torch.testing.assert_close(hidden["target_belief"], belief_at(RANGE_CONSTANT / 0.2, 0.0, hidden=1.0))
    policy.reset()
    assert belief.point is None


# --------------------------------------------------------------------------- blocked motion
def test_blocked_motion_memory_records_the_walls_the_odometry_met_and_nothing_else():
    import numpy as np

    from cstwm_envs.geometry import Box, ObstacleMap
    from cstwm_envs.world import PlanarWorld
    from cstwm_torchrl.planning.belief import BlockedMotionMemory

    wall = ObstacleMap(boxes=[Box((5.0, 5.0), (0.1, 3.0))], bounds=(0.0, 0.0, 10.0, 10.0))  # face at x = 4.9
    world = PlanarWorld(ROBOT, wall, np.array([3.0, 5.0, 0.0]), [np.array([[8.5, 1.0], [8.5, 1.0]])], [np.zeros(60)],
                        np.zeros(1), contact="slide")
    memory = BlockedMotionMemory(ROBOT, memory=2, slots=2)
    pose = lambda: torch.as_tensor(world.robot_pose, dtype=torch.float32)  # the world frame as odometry
    executed = lambda: torch.as_tensor(world.prev_action, dtype=torch.float32)
    out = memory(pose(), executed())
    action = np.array([1.0, 0.5, 0.2])  # toward the wall and along it, turning
    contacts = []
    for _ in range(12):
        world.prev_action = action.copy()  # no rate limit: every step executes the command
        world.step(action)
        out = memory(pose(), executed())
        contacts.append(world.contact)
        if not world.contact:
            assert out[0, 4] == 0 or not contacts[-2]  # free moves add nothing
    assert not contacts[0] and contacts[-1]            # it reached the wall and slides along it
    q, n = out[0, :2], out[0, 2:4]
    torch.testing.assert_close(q, pose()[:2])          # the newest plane is where the robot is
    assert n[0] > 0.99 and out[0, 4] == 1 and out[1, 4] == 1  # pointing into the wall (+x), two kept
    world.prev_action = np.array([-1.0, 0.0, 0.0])     # back off: free again
    for step in range(3):
        world.step(world.prev_action)
        out = memory(pose(), executed())
        assert not world.contact
    assert out[:, 4].sum() == 0                         # forgotten after `memory` steps
    memory.reset()
    assert memory.planes is None


def test_the_blocked_cost_is_the_depth_into_a_nearby_remembered_half_plane():
    config = RewardConfig.preset("paper", blocked_weight=3.0, blocked_margin=0.1)
    assert config.inputs[-2:] == ("pose", "blocked_planes")
    reward = TrackingReward(config, ROBOT)
    planes = torch.tensor([[2.0, 0.0, 1.0, 0.0, 1.0], [2.0, 0.0, 0.0, 1.0, 0.0]])  # a wall ahead; an inactive one
    poses = torch.tensor([[2.0, 0.0, 0.0], [1.9, 0.0, 0.0], [2.05, 0.0, 0.0], [1.95, 0.5, 0.0], [2.05, 1.5, 0.0]])
    cost = reward.blocked_cost(poses, planes.expand(5, 2, 5), torch.zeros(5, 3))
    torch.testing.assert_close(cost, torch.tensor([1.0, 0.0, 1.5, 0.5, 0.0]))  # too far along the wall: no wall
    with pytest.raises(ValueError, match="blocked-motion term is on but no pose or blocked_planes"):
        reward(torch.zeros(5, 2), torch.zeros(5, 3), torch.zeros(5, 3), torch.zeros(5), pose=poses)


def test_the_blocked_term_keeps_the_planner_off_the_wall_it_just_met():
    # the robot's last forward move was cut by a wall 0 m ahead; the target in view whatever it does
    from cstwm_torchrl.planning.objective import TASK_TARGET_SCALE

    state = start_state(torch.zeros(1, 1, 1), torch.tensor([1.0, TASK_TARGET_SCALE ** 2]), torch.zeros(3),
                        torch.tensor([1.0, 0.0, 0.0]))
    state.set("blocked_planes", torch.tensor([[0.0, 0.0, 1.0, 0.0, 1.0]]))
    for seed in range(3):
        planner = pursuit_planner(RewardConfig.preset("paper", blocked_weight=1.0), seed)
        planner.env.size_memories({"blocked_planes": (1, 5)})  # one remembered wall, not the default 4 slots
        out = planner(state.clone())
        final = state["pose"]
        for action in out["plan_actions"]:
            final = Kinematics(ROBOT)(final, action)[0]
            assert final[0] < 0.11  # no deeper than the first step's least forward motion (0.5 m/s for 0.2 s)
        assert out["action"][0] == pytest.approx(1.0 - ROBOT.delta_max, abs=0.02)  # brakes as hard as allowed
        assert final[0] < 0  # and ends the plan backed off the wall


def test_terms_that_are_off_leave_the_digests_of_the_committed_records_as_they_were():
    from cstwm_torchrl.evaluation.methods import method_weights
    from cstwm_torchrl.evaluation import MethodSpec
    from cstwm_torchrl.files import read_json

    config = Path(__file__).resolve().parents[1] / "results/student_val/config.json"
    committed = read_json(config)["weights"]["cst-wm:tracking"]["objective"]
    assert method_weights(MethodSpec.parse("cst-wm:tracking"))["objective"] == committed
    on = {method_weights(MethodSpec.parse(f"cst-wm:tracking,{setting}"))["objective"]
          for setting in ("pursuit_weight=1", "range_weight=1", "blocked_weight=1",
                          "pursuit_weight=1,belief_gate_speed=1", "range_weight=1,belief_velocity_window=2")}
    assert committed not in on and len(on) == 5
    # the seen setting was recorded before the unseen-space term existed; its companion seen_memory still
    # counts when only the unseen-space term is on
    seen = "student@cpu-distilled:tracking,pursuit_weight=1,blocked_weight=1,range_weight=1,target_scale=0.3,seen_weight=1"
    sweep = read_json(config.parents[1] / "pursuit_val/config.json")["weights"]
    spec = MethodSpec.parse(f"student=cstwm_torchrl/checkpoints/cstwm_cpu_student@{seen.split('@', 1)[1]}")
    assert method_weights(spec)["objective"] == sweep[seen]["objective"]
    unseen = {method_weights(MethodSpec.parse(f"cst-wm:tracking,unseen_weight=1{more}"))["objective"]
              for more in ("", ",seen_memory=8")}
    assert len(unseen) == 2 and committed not in unseen
