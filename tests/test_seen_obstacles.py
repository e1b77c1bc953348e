"""The seen-obstacle and unseen-space terms beyond the paper: ray distances and free-space labels equal the
geometry of hand-built scenes, the free-space head keeps the image's columns in their place, the memories put
what a head reads where the odometry says and forget it on time, the seen-obstacle term keeps a planner off a
wall it saw, ahead or beside it, and the unseen-space term lets it back away only into space it saw free."""

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torch import nn

from cstwm_envs.geometry import Box, Cylinder, ObstacleMap
from cstwm_envs.robot import RobotConfig
from cstwm_torchrl.data.datasets import free_space
from cstwm_torchrl.planning.belief import SEEN_SLOTS, SEEN_VIEW_WIDTH, SEEN_VIEWS, SeenObstacleMemory, SeenViewMemory
from cstwm_torchrl.planning.cem import PlannerBudget, TrackingCEMPlanner
from cstwm_torchrl.planning.objective import TASK_TARGET_SCALE, RewardConfig, TrackingReward
from cstwm_torchrl.planning.world_model_env import ImaginedTrackingEnv, Kinematics, objective_modules, start_state
from cstwm_torchrl.world_model.latent_head import FreeSpaceHead, FreeSpaceHeadConfig

ROBOT = RobotConfig()
ROOM = ObstacleMap(boxes=[Box((3.0, 0.0), (0.5, 2.0))], cylinders=[Cylinder((0.0, 2.0), 0.5)], bounds=(-4, -4, 4, 4))


def test_ray_distances_are_the_geometry_of_a_hand_built_room():
    origins = np.zeros((5, 2))
    headings = np.array([0.0, math.pi / 2, math.pi, -math.pi / 2, math.atan2(2.0, 2.5)])
    got = ROOM.ray_distance(origins, headings, max_range=10.0)
    # the box's face at x = 2.5; the cylinder's near side at y = 1.5; the bounds at x = -4 and y = -4;
    # the box's corner (2.5, 2.0)
    np.testing.assert_allclose(got, [2.5, 1.5, 4.0, 4.0, math.hypot(2.5, 2.0)], atol=1e-4)
    assert (got <= [2.5, 1.5, 4.0, 4.0, math.hypot(2.5, 2.0)]).all()  # never beyond the surface
    np.testing.assert_allclose(ROOM.ray_distance([0.0, 0.0], [0.0, math.pi / 2], max_range=1.0), [1.0, 1.0])  # capped
    assert ROOM.ray_distance([3.0, 0.0], 0.0, max_range=5.0) == 0.0  # inside the box
    with pytest.raises(ValueError, match="must broadcast"):
        ROOM.ray_distance(np.zeros((3, 2)), np.zeros(2), max_range=1.0)


def test_column_bearings_run_from_the_images_left_edge_to_its_right():
    bearings = ROBOT.column_bearings(8)
    assert (np.diff(bearings) < 0).all() and bearings[0] > 0  # left of the heading first (counter-clockwise)
    np.testing.assert_allclose(bearings, -bearings[::-1])
    assert abs(bearings).max() < ROBOT.fov / 2
    # the strip centres of a pinhole image: tan(b) evenly spaced
    np.testing.assert_allclose(np.diff(np.tan(bearings)), -2 * math.tan(ROBOT.fov / 2) / 8)


def test_free_space_labels_are_the_distances_to_a_wall_across_the_view():
    wall = ObstacleMap(boxes=[Box((2.0, 0.0), (0.1, 5.0))], bounds=(-6, -6, 6, 6))  # its face at x = 1.9
    pose = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi]])  # facing it; facing away (the bounds at x = -6)
    got = free_space(wall, ROBOT, pose, rays=8, max_range=2.0)
    expected = np.minimum(1.9 / np.cos(ROBOT.column_bearings(8)), 2.0)  # the slant range to the face, capped
    assert (expected < 2.0).sum() == 2
    np.testing.assert_allclose(got[0], expected, atol=1e-3)
    np.testing.assert_allclose(got[1], 2.0)  # nothing within the cap
    with pytest.raises(ValueError, match=r"pose must be \[N, 3\]"):
        free_space(wall, ROBOT, np.zeros(3))


def test_the_free_space_head_reads_metres_column_by_column_and_loads_as_itself(tmp_path):
    head = FreeSpaceHead(FreeSpaceHeadConfig(rays=8, max_range=2.0)).eval()
    latent = torch.randn(3, 4, 16, 16)
    out = head(latent)
    assert out.shape == (3, 8) and (out >= 0).all() and (out <= 2.0).all()
    head.save(tmp_path / "head")
    torch.testing.assert_close(FreeSpaceHead.load(tmp_path / "head")(latent), out)
    # its features keep the image's columns: pooled over the height only (4 columns of the last 4 x 4 stage)
    assert head.features(latent).shape == (3, 256 * 4)
    with pytest.raises(ValueError, match="rays must be a positive int"):
        FreeSpaceHeadConfig(rays=0)


@dataclass
class FakeConfig:
    rays: int = 2
    max_range: float = 2.0


class FakeHead(nn.Module):
    """A free-space head that reads a latent's first two values as its two columns' distances."""

    config = FakeConfig()

    def forward(self, latent):
        return latent[:, 0, 0, :2]


def reading(left, right):
    latent = torch.zeros(1, 1, 2)
    latent[0, 0] = torch.tensor([left, right])
    return latent


def test_the_memory_places_what_the_head_reads_in_the_odometry_frame_and_forgets_it_on_time():
    memory = SeenObstacleMemory(FakeHead(), ROBOT, memory=2, slots=6, keep_range=1.5)
    bearings = ROBOT.column_bearings(2)
    pose = torch.tensor([1.0, 2.0, math.pi / 2])
    out = memory(reading(1.0, 1.8), pose)  # the right column reads beyond the keep range: nothing there
    assert out.shape == (6, 3)
    heading = math.pi / 2 + bearings[0]
    torch.testing.assert_close(out[0], torch.tensor([1.0 + math.cos(heading), 2.0 + math.sin(heading), 1.0]))
    assert out[1:, 2].sum() == 0
    # the point stays where it was seen while the robot turns and moves: it is in the odometry frame
    out = memory(reading(1.8, 1.8), torch.tensor([0.0, 0.0, 0.0]))
    torch.testing.assert_close(out[2, :2], torch.tensor([1.0 + math.cos(heading), 2.0 + math.sin(heading)]))
    assert out[:, 2].tolist() == [0, 0, 1, 0, 0, 0]
    out = memory(reading(1.8, 1.8), torch.zeros(3))
    assert out[:, 2].sum() == 1  # two steps old: still kept (memory = 2)
    out = memory(reading(1.8, 1.8), torch.zeros(3))
    assert out[:, 2].sum() == 0  # three: forgotten
    memory(reading(0.5, 0.5), torch.zeros(3))
    memory.reset()
    assert memory(reading(1.8, 1.8), torch.zeros(3))[:, 2].sum() == 0
    # one memory per batch element
    batch = memory(torch.stack([reading(0.5, 1.8), reading(1.8, 1.8)]), torch.zeros(2, 3))
    assert batch.shape == (2, 6, 3) and batch[..., 2].sum(-1).tolist() == [1, 0]
    with pytest.raises(ValueError, match="one batch shape"):
        memory(reading(1.0, 1.0), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="slots >= the head's 2 rays"):
        SeenObstacleMemory(FakeHead(), ROBOT, slots=1)
    assert SeenObstacleMemory(FakeHead(), memory=7).slots == 14  # every column of the last 7 steps
    assert SeenObstacleMemory(FreeSpaceHead(), memory=20).slots == SEEN_SLOTS


def test_the_seen_cost_is_the_discs_intrusion_into_the_margin_of_the_nearest_active_point():
    config = RewardConfig.preset("paper", seen_weight=1.0, seen_margin=0.2)
    assert config.inputs[-2:] == ("pose", "seen_obstacles")
    reward = TrackingReward(config, ROBOT)
    points = torch.tensor([[1.0, 0.0, 1.0], [0.0, 0.3, 0.0]])  # the second is inactive
    poses = torch.tensor([[1.0 - ROBOT.radius, 0.0, 0.0], [1.0 - ROBOT.radius - 0.1, 0.0, 0.0],
                          [1.0 - ROBOT.radius - 0.2, 0.0, 0.0], [0.0, 0.0, 0.0]])
    cost = reward.seen_cost(poses, points.expand(4, 2, 3), torch.zeros(4, 3))
    torch.testing.assert_close(cost, torch.tensor([1.0, 0.5, 0.0, 0.0]))
    none = torch.zeros(4, 2, 3)
    torch.testing.assert_close(reward.seen_cost(poses, none, torch.zeros(4, 3)), torch.zeros(4))
    with pytest.raises(ValueError, match="seen-obstacle term is on but no pose or seen_obstacles"):
        reward(torch.zeros(4, 2), torch.zeros(4, 3), torch.zeros(4, 3), torch.zeros(4), pose=poses)


def seen_planner(config, seed=0):
    env = ImaginedTrackingEnv(TensorDictSequential(*objective_modules(ROBOT, TrackingReward(config, ROBOT))),
                              (1, 1, 1), ROBOT, seen_slots=21)
    return TrackingCEMPlanner(env, PlannerBudget(horizon=4, candidates=64, elites=8, iterations=3), seed=seed)


def wall_points(start, end):
    """21 active points on the segment start -> end: a wall the camera saw."""
    t = torch.linspace(0, 1, 21)[:, None]
    xy = torch.tensor(start) + t * (torch.tensor(end) - torch.tensor(start))
    return torch.cat([xy, torch.ones(21, 1)], 1)


@pytest.mark.parametrize("where", ["ahead", "beside"])
def test_the_seen_term_keeps_the_planner_off_a_wall_it_saw_ahead_or_beside_it(where):
    # moving toward the wall at full speed (forward, or strafing left toward a wall now beside the robot,
    # outside the camera's view); the target in view at the reference scale whatever the robot does
    axis = 0 if where == "ahead" else 1
    moving = torch.zeros(3)
    moving[axis] = 1.0
    wall = wall_points([0.6, -1.0], [0.6, 1.0]) if where == "ahead" else wall_points([-1.0, 0.6], [1.0, 0.6])
    state = start_state(torch.zeros(1, 1, 1), torch.tensor([1.0, TASK_TARGET_SCALE ** 2]), torch.zeros(3), moving)
    config = RewardConfig.preset("paper", seen_weight=1.0)
    with pytest.raises(KeyError, match=r"reads \['seen_obstacles'\] from the start state"):
        seen_planner(config)(state.clone())
    state.set("seen_obstacles", wall)
    paper = seen_planner(RewardConfig.preset("paper"))(state.clone())
    assert paper["plan_return"].item() == pytest.approx(4.0)  # the paper's Eq. sees no wall: every candidate alike
    for seed in range(3):
        out = seen_planner(config, seed)(state.clone())
        assert out["action"][axis] < 1.0 - ROBOT.delta_max + 0.1  # brakes (nearly) as hard as allowed at once
        final = state["pose"]
        for action in out["plan_actions"]:
            final = Kinematics(ROBOT)(final, action)[0]
            assert 0.6 - final[axis] > ROBOT.radius  # the disc never reaches the wall
        assert out["plan_return"].item() > 4.0 - 0.5


def test_the_mpc_chain_keeps_seen_obstacles_only_with_a_free_space_head():
    from cstwm_torchrl.planning.mpc import MPCPolicy, memory_modules

    reward = RewardConfig.preset("tracking", seen_weight=1.0, seen_memory=1.0)
    with pytest.raises(ValueError, match="need a free-space head"):
        MPCPolicy.on_simulator(ROBOT, reward=reward)
    planner = MPCPolicy.on_simulator(ROBOT, reward=RewardConfig.preset("tracking")).planner
    assert planner.carried_keys == ()
    planner = seen_planner(RewardConfig.preset("paper", seen_weight=1.0, seen_memory=1.0))
    [module] = memory_modules(planner, FreeSpaceHead().eval())
    assert isinstance(module.module, SeenObstacleMemory) and module.module.memory == 5  # 1 s of 0.2 s steps
    assert module.in_keys == ["latent", "pose"] and module.out_keys == ["seen_obstacles"]
    out = module(TensorDict(latent=torch.zeros(4, 16, 16), pose=torch.zeros(3)))
    assert out["seen_obstacles"].shape == (5 * 8, 3)  # every column of the last 5 steps


def test_free_space_labels_of_a_data_set_are_the_geometry_at_its_logged_poses(tiny_data, tmp_path, expert_replay):
    import shutil

    from cstwm_torchrl.cli import main as cstwm

    data = shutil.copytree(tiny_data / "train", tmp_path / "train")
    assert cstwm(["free-space-labels", str(data)]) == 0
    rows, obstacles, poses, _ = expert_replay(data)
    assert rows["free_space"].shape == (len(rows), 8)
    expected = free_space(obstacles, ROBOT, poses[rows["step"].numpy()])
    np.testing.assert_allclose(rows["free_space"].numpy(), expected, atol=1e-4)
    assert cstwm(["free-space-labels", str(data)]) == 0  # a rerun replaces it


def test_the_shipped_free_space_head_and_its_val_figures():
    import json

    from cstwm_torchrl.data.datasets import trained_families
    from cstwm_torchrl.world_model.latent_head import SHIPPED_FREE_SPACE_HEAD

    head = FreeSpaceHead.load(SHIPPED_FREE_SPACE_HEAD)
    assert (head.config.rays, head.config.max_range) == (8, 2.0)
    assert head.config.label == "free_space"  # saved before heads kept their label: the static obstacles
    provenance = json.loads((SHIPPED_FREE_SPACE_HEAD / "provenance.json").read_text())
    val = provenance["val"]
    assert val["auroc_near"] > 0.95 and val["mae_near"] < 0.25 and val["near_columns"] > 1000 and val["rows"] > 10000
    assert trained_families(SHIPPED_FREE_SPACE_HEAD) == ["apartment", "hall"]


def test_the_view_memory_keeps_the_newest_views_with_their_free_distances():
    memory = SeenViewMemory(FakeHead(), memory=2)
    out = memory(reading(1.0, 1.8), torch.tensor([1.0, 2.0, 0.5]))
    assert out.shape == (2, 6)
    torch.testing.assert_close(out[0], torch.tensor([1.0, 2.0, 0.5, 1.0, 1.0, 1.8]))
    assert out[1].abs().sum() == 0  # an empty row: inactive
    out = memory(reading(0.5, 0.5), torch.zeros(3))
    torch.testing.assert_close(out[:, 3], torch.ones(2))
    torch.testing.assert_close(out[1, 4:], torch.tensor([1.0, 1.8]))  # the older view, second
    out = memory(reading(0.7, 0.7), torch.zeros(3))
    assert out[:, 4].tolist() == pytest.approx([0.7, 0.5])  # three views: the oldest forgotten
    memory.reset()
    assert memory(reading(1.0, 1.0), torch.zeros(3))[1, 3] == 0
    batch = memory(torch.stack([reading(0.5, 1.8), reading(1.8, 1.8)]), torch.zeros(2, 3))
    assert batch.shape == (2, 2, 6) and batch[:, 0, 4].tolist() == pytest.approx([0.5, 1.8])  # one memory per batch element
    with pytest.raises(ValueError, match="one batch shape"):
        memory(reading(1.0, 1.0), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="memory >= 1"):
        SeenViewMemory(FakeHead(), memory=0)
    assert SeenViewMemory(FreeSpaceHead(), memory=SEEN_VIEWS)(torch.zeros(4, 16, 16), torch.zeros(3)).shape == (
        SEEN_VIEWS, SEEN_VIEW_WIDTH)


def view(x, y, yaw, free, active=1.0, rays=8):
    """One seen_views row: a view from (x, y, yaw) whose every column is free out to ``free`` metres."""
    return torch.tensor([x, y, yaw, active, *([free] * rays)])


def test_the_unseen_cost_is_how_far_a_pose_lies_outside_the_space_the_views_saw_free():
    config = RewardConfig.preset("paper", unseen_weight=1.0, unseen_margin=0.3)
    assert config.inputs[-2:] == ("pose", "seen_views")
    reward = TrackingReward(config, ROBOT)
    rho, edge = ROBOT.radius, ROBOT.fov / 2

    def cost(views, *poses):
        poses = torch.tensor(poses)
        return reward.unseen_cost(poses, views.expand(len(poses), *views.shape), torch.zeros(len(poses), 3))

    here = torch.stack([view(0.0, 0.0, 0.0, 2.0)])  # facing +x, free out to the 2 m cap
    got = cost(here, [0.0, 0.0, 1.0], [0.3, 0.2, 0.0], [-0.1, 0.0, 0.0], [-0.3, 0.0, 0.0], [0.0, 0.2, 0.0],
               [1.9, 0.0, 0.0])
    expected = [0.0, 0.0,                           # where it stands (any heading); ahead, inside the view
                0.1 / 0.3, 1.0,                     # backing 0.1 m, 0.3 m: space no view showed
                0.2 * math.sin(math.pi / 2 - edge) / 0.3,  # strafing 0.2 m: this far beyond the view's edge
                (1.9 - (2.0 - rho)) / 0.3]          # the disc beyond the view's free range
    torch.testing.assert_close(got, torch.tensor(expected))
    # a wall seen 0.5 m ahead: a pose whose disc reaches it leaves the free space
    torch.testing.assert_close(cost(torch.stack([view(0.0, 0.0, 0.0, 0.5)]), [0.3, 0.0, 0.0]),
                               torch.tensor([(0.3 - (0.5 - rho)) / 0.3]))
    # a view from 1 m behind, facing the same way, saw the space behind the robot: backing into it is free;
    # an inactive one counts for nothing, and with no active view every pose costs 1
    behind = torch.stack([here[0], view(-1.0, 0.0, 0.0, 2.0)])
    torch.testing.assert_close(cost(behind, [-0.3, 0.0, 0.0]), torch.zeros(1))
    behind[1, 3] = 0
    torch.testing.assert_close(cost(behind, [-0.3, 0.0, 0.0]), torch.ones(1))
    behind[0, 3] = 0
    torch.testing.assert_close(cost(behind, [0.0, 0.0, 0.0]), torch.ones(1))
    # only the column at the pose's bearing counts: a post seen in the left column blocks the left, not the right
    post = view(0.0, 0.0, 0.0, 2.0)
    post[4] = 0.5
    left, right = ROBOT.column_bearings(8)[[0, -1]]
    got = cost(torch.stack([post]), [math.cos(left), math.sin(left), 0.0], [math.cos(right), math.sin(right), 0.0])
    assert got[0] == 1.0 and got[1] == 0.0
    with pytest.raises(ValueError, match=r"seen_views must be \[\.\.\., V, 4 \+ R\]"):
        reward.unseen_cost(torch.zeros(1, 3), torch.zeros(1, 2, 4), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="unseen-space term is on but no pose or seen_views"):
        reward(torch.zeros(1, 2), torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1), pose=torch.zeros(1, 3))


def test_the_unseen_term_lets_the_planner_back_away_only_into_space_it_saw_free():
    # the target detected 0.5 m ahead, far inside the following distance: the range term asks to back away
    config = RewardConfig.preset("paper", range_weight=1.0)
    belief = torch.tensor([0.5, 0.0, 0.0, 0.0, 0.0, 1.0])

    def backing(config, views, seed):
        env = ImaginedTrackingEnv(TensorDictSequential(*objective_modules(ROBOT, TrackingReward(config, ROBOT))),
                                  (1, 1, 1), ROBOT, seen_views=len(views))
        planner = TrackingCEMPlanner(env, PlannerBudget(horizon=4, candidates=64, elites=8, iterations=3), seed=seed)
        state = start_state(torch.zeros(1, 1, 1), torch.tensor([1.0, TASK_TARGET_SCALE ** 2]), torch.zeros(3),
                            torch.zeros(3))
        state.set("target_belief", belief)
        if config.unseen_weight > 0:
            state.set("seen_views", views)
        out = planner(state)
        final = state["pose"]
        for action in out["plan_actions"]:
            final = Kinematics(ROBOT)(final, action)[0]
        return -final[0].item()  # metres backed over the horizon

    here = torch.stack([view(0.0, 0.0, 0.0, 2.0), view(0.0, 0.0, 0.0, 2.0, active=0.0)])
    came_from_behind = torch.stack([here[0], view(-1.5, 0.0, 0.0, 2.0)])
    unseen = replace(config, unseen_weight=2.0)
    for seed in range(3):
        blind = backing(config, here, seed)
        assert blind > 0.3                                     # without the term it backs away, blind
        assert backing(unseen, here, seed) < 0.05              # with it, not into space it never saw
        assert backing(unseen, came_from_behind, seed) == pytest.approx(blind)  # but as far into space it saw

