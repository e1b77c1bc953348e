"""The people the camera saw, beyond the paper: the people-space labels equal the geometry of hand-built scenes
(a person ahead, beside, behind, behind a wall, touching) and of a logged episode's replay, the seen-obstacle
memory keeps person points for their own, shorter time beside the walls it keeps, and an objective that reads
people is built only with a people-space head."""

import math
import shutil

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from cstwm_envs.geometry import Box, ObstacleMap
from cstwm_envs.robot import RobotConfig
from cstwm_envs.world import HUMAN_RADIUS
from cstwm_torchrl.data.datasets import people_space
from cstwm_torchrl.planning.belief import SeenObstacleMemory, SeenPeopleMemory
from cstwm_torchrl.planning.cem import PlannerBudget, TrackingCEMPlanner
from cstwm_torchrl.planning.objective import RewardConfig, TrackingReward
from cstwm_torchrl.planning.world_model_env import ImaginedTrackingEnv, objective_modules
from cstwm_torchrl.world_model.latent_head import FreeSpaceHead, FreeSpaceHeadConfig

ROBOT = RobotConfig()
OPEN = ObstacleMap(bounds=(-6, -6, 6, 6))


def test_people_space_labels_are_the_distances_to_the_first_person_along_each_column():
    bearings = ROBOT.column_bearings(8)
    pose = np.zeros((1, 3))  # at the origin, facing +x
    ahead = np.array([[[1.5, 0.0]]])
    got = people_space(OPEN, ROBOT, pose, ahead, rays=8, max_range=2.0)[0]
    # the ray at bearing b meets the disc of radius r at (1.5, 0) at 1.5 cos b - sqrt(r^2 - (1.5 sin b)^2)
    miss = (1.5 * np.sin(bearings)) ** 2
    hits = miss <= HUMAN_RADIUS ** 2
    assert hits.sum() == 2 and hits[3] and hits[4]  # the two middle columns see the person
    expected = np.where(hits, 1.5 * np.cos(bearings) - np.sqrt(np.clip(HUMAN_RADIUS ** 2 - miss, 0, None)), 2.0)
    np.testing.assert_allclose(got, expected, atol=1e-9)
    # behind the robot, or beyond the cap: nothing; two people: the nearer; the robot's centre in a disc: 0
    np.testing.assert_allclose(people_space(OPEN, ROBOT, pose, [[[-1.0, 0.0]]])[0], 2.0)
    np.testing.assert_allclose(people_space(OPEN, ROBOT, pose, [[[2.5, 0.0]]])[0], 2.0)
    both = people_space(OPEN, ROBOT, pose, [[[1.5, 0.0], [0.8, 0.0]]])[0]
    np.testing.assert_allclose(both[3:5], 0.8 * np.cos(bearings[3:5])
                               - np.sqrt(HUMAN_RADIUS ** 2 - (0.8 * np.sin(bearings[3:5])) ** 2), atol=1e-9)
    np.testing.assert_allclose(people_space(OPEN, ROBOT, pose, [[[0.1, 0.0]]])[0][3:5], 0.0)
    # turned by the pose's yaw: a person to the robot's left, with the robot facing +y, is ahead of it
    np.testing.assert_allclose(people_space(OPEN, ROBOT, np.array([[0.0, 0.0, math.pi / 2]]), [[[0.0, 1.5]]])[0],
                               got, atol=1e-9)
    with pytest.raises(ValueError, match=r"humans \[N, H, 2\]"):
        people_space(OPEN, ROBOT, pose, np.zeros((2, 1, 2)))


def test_a_person_behind_a_wall_is_out_of_view():
    wall = ObstacleMap(boxes=[Box((1.0, 0.0), (0.05, 3.0))], bounds=(-6, -6, 6, 6))  # its face at x = 0.95
    np.testing.assert_allclose(people_space(wall, ROBOT, np.zeros((1, 3)), [[[1.5, 0.0]]])[0], 2.0)
    # in front of it the person is seen as in an open room
    near = people_space(wall, ROBOT, np.zeros((1, 3)), [[[0.6, 0.0]]])[0]
    assert (near < 0.5).sum() == 4
    np.testing.assert_allclose(near, people_space(OPEN, ROBOT, np.zeros((1, 3)), [[[0.6, 0.0]]])[0])


def test_people_space_labels_of_a_data_set_are_its_replayed_people(tiny_data, tmp_path, expert_replay):
    from cstwm_torchrl.cli import main as cstwm

    data = shutil.copytree(tiny_data / "train", tmp_path / "train")
    assert cstwm(["people-space-labels", str(data)]) == 0
    rows, obstacles, poses, humans = expert_replay(data)
    assert rows["people_space"].shape == (len(rows), 8)
    step = rows["step"].numpy()
    expected = people_space(obstacles, ROBOT, poses[step], humans[step])
    np.testing.assert_allclose(rows["people_space"].numpy(), expected, atol=1e-5)
    assert (expected < 2.0).any()  # the target is in view: the label is not all "nobody"
    assert cstwm(["people-space-labels", str(data)]) == 0  # a rerun replaces it


def test_target_distance_labels_are_the_replayed_robot_target_distances(tiny_data, tmp_path, expert_replay):
    from cstwm_torchrl.cli import main as cstwm
    from cstwm_torchrl.data.datasets import read_rows

    data = shutil.copytree(tiny_data / "val", tmp_path / "val")
    assert cstwm(["target-distance-labels", str(data)]) == 0
    rows, _, poses, humans = expert_replay(data)
    step = rows["step"].numpy()
    expected = np.linalg.norm(humans[step, 0] - poses[step, :2], axis=-1)   # the target is the first human
    np.testing.assert_allclose(rows["target_distance"].numpy()[:, 0], expected, atol=1e-5)
    assert expected.std() > 0.05   # the target moves relative to the robot: not a constant
    read, _ = read_rows([data], ["target_distance", "step"])   # a column like the others
    assert read["target_distance"].shape == (len(rows), 1)


class ColumnHead(torch.nn.Module):
    """A free-space head of two columns that reads a latent's values at (0, 0, :2) (walls) or (0, 1, :2) (people)."""

    def __init__(self, row, label):
        super().__init__()
        self.row, self.config = row, FreeSpaceHeadConfig(rays=2, max_range=2.0, label=label)

    def forward(self, latent):
        return latent[:, 0, self.row, :2]


def views(wall, person):
    latent = torch.full((1, 2, 2), 2.0)
    latent[0, 0, 0], latent[0, 1, 0] = wall, person
    return latent


NO_TARGET = torch.full((4,), -1.0)


def test_the_memory_keeps_person_points_after_its_own_for_their_shorter_time():
    people = SeenPeopleMemory(ColumnHead(1, "people_space"), ROBOT, memory=1)
    memory = SeenObstacleMemory(ColumnHead(0, "free_space"), ROBOT, memory=3, people=people)
    out = memory(views(1.0, 0.8), torch.zeros(3), NO_TARGET)  # a wall and a person, both in the left column
    assert out.shape == (3 * 2 + 1 * 2, 3)
    heading = ROBOT.column_bearings(2)[0]
    torch.testing.assert_close(out[6], torch.tensor([0.8 * math.cos(heading), 0.8 * math.sin(heading), 1.0]))
    assert out[:, 2].tolist() == [1, 0, 0, 0, 0, 0, 1, 0]
    out = memory(views(2.0, 2.0), torch.zeros(3), NO_TARGET)
    assert out[:, 2].tolist() == [0, 0, 1, 0, 0, 0, 0, 0]  # the wall stays, the person (1 step) is forgotten
    memory(views(1.0, 0.5), torch.zeros(3), NO_TARGET)
    memory.reset()  # an episode starts: both are forgotten
    assert memory(views(2.0, 2.0), torch.zeros(3), NO_TARGET)[:, 2].sum() == 0
    with pytest.raises(TypeError, match="people must be a SeenPeopleMemory"):
        SeenObstacleMemory(ColumnHead(0, "free_space"), people=ColumnHead(1, "people_space"))
    with pytest.raises(ValueError, match="reads the target's box"):
        memory(views(2.0, 2.0), torch.zeros(3))


def test_the_people_memory_leaves_out_the_columns_of_the_targets_box():
    people = SeenPeopleMemory(ColumnHead(1, "people_space"), ROBOT, memory=1)
    both = views(2.0, 0.8)
    both[0, 1, 1] = 0.9  # a person in either column
    assert people(both, torch.zeros(3), NO_TARGET)[:, 2].tolist() == [1, 1]
    # the target's box in the left half of the image: the left column is the target, the right one another person
    assert people(both, torch.zeros(3), torch.tensor([0.1, 0.2, 0.4, 0.9]))[:, 2].tolist() == [0, 1]
    # a box across the middle covers both columns
    assert people(both, torch.zeros(3), torch.tensor([0.45, 0.2, 0.55, 0.9]))[:, 2].tolist() == [0, 0]
    with pytest.raises(ValueError, match=r"target_box \[\*B, 4\]"):
        people(both, torch.zeros(3), torch.zeros(2, 4))


def test_a_later_view_that_looks_past_a_person_point_forgets_it():
    def remembered(clear_margin, later, later_pose=torch.zeros(3)):
        """The person points active after a person 0.8 m away in the left column, then the views ``later``."""
        people = SeenPeopleMemory(ColumnHead(1, "people_space"), ROBOT, memory=5, clear_margin=clear_margin)
        memory = SeenObstacleMemory(ColumnHead(0, "free_space"), ROBOT, memory=3, people=people)
        memory(views(2.0, 0.8), torch.zeros(3), NO_TARGET)
        for view in later:
            out = memory(view, later_pose, NO_TARGET)
        return out[6:, 2].tolist()

    nobody = views(2.0, 2.0)
    assert remembered(0.0, [nobody]) == [0, 0, 1, 0, 0, 0, 0, 0, 0, 0]  # without it: kept for its memory
    assert remembered(0.3, [nobody]) == [0] * 10                         # the view saw nobody there: forgotten
    assert remembered(0.3, [views(2.0, 1.0)]) == [1, 0, 1, 0, 0, 0, 0, 0, 0, 0]  # within the margin: still there
    assert remembered(0.3, [views(0.5, 2.0)]) == [0, 0, 1, 0, 0, 0, 0, 0, 0, 0]  # a wall before it hides it
    assert remembered(0.3, [views(2.0, 0.4)]) == [1, 0, 1, 0, 0, 0, 0, 0, 0, 0]  # so does a nearer person
    turned = torch.tensor([0.0, 0.0, math.pi])  # out of the field of view: kept for the whole memory
    assert remembered(0.3, [nobody] * 4, turned)[8:] == [1, 0]
    assert sum(remembered(0.3, [nobody] * 5, turned)) == 0
    with pytest.raises(ValueError, match=r"free_distance \[\*B, 2\]"):
        SeenPeopleMemory(ColumnHead(1, "people_space"), ROBOT, clear_margin=0.3)(nobody, torch.zeros(3), NO_TARGET)
    with pytest.raises(ValueError, match="clear_margin must be"):
        SeenPeopleMemory(ColumnHead(1, "people_space"), ROBOT, clear_margin=-0.1)
    with pytest.raises(ValueError, match="needs people_memory > 0"):
        RewardConfig(seen_weight=1, people_clear_margin=0.3)


def seen_planner(config):
    env = ImaginedTrackingEnv(TensorDictSequential(*objective_modules(ROBOT, TrackingReward(config, ROBOT))),
                              (1, 1, 1), ROBOT)
    return TrackingCEMPlanner(env, PlannerBudget(horizon=2, candidates=8, elites=2, iterations=1))


def test_an_objective_reads_people_only_with_the_seen_term_and_a_people_space_head(tmp_path):
    from cstwm_torchrl.planning.mpc import load_view_modules, memory_modules

    with pytest.raises(ValueError, match="people_memory .* needs seen_weight > 0"):
        RewardConfig.preset("tracking", people_memory=1.0)
    # an objective without it keeps its digest (records of earlier objectives stay valid)
    assert "people_memory" not in RewardConfig.preset("tracking", seen_weight=1.0).digest_dict()
    assert RewardConfig.preset("tracking", seen_weight=1.0, people_memory=1.0).digest_dict()["people_memory"] == 1.0

    reward = RewardConfig.preset("paper", seen_weight=1.0, seen_memory=1.0, people_memory=0.4)
    planner = seen_planner(reward)
    walls, people = FreeSpaceHead().eval(), FreeSpaceHead(FreeSpaceHeadConfig(label="people_space")).eval()
    with pytest.raises(ValueError, match="needs a people-space head"):
        memory_modules(planner, walls)
    with pytest.raises(ValueError, match="needs a people-space head"):
        memory_modules(seen_planner(RewardConfig.preset("paper", seen_weight=1.0)), walls, people)
    [module] = memory_modules(planner, walls, people)
    assert module.module.people.memory == 2 and module.module.memory == 5  # 0.4 s and 1 s of 0.2 s steps
    assert module.in_keys == ["latent", "pose", "evidence_box"] and module.module.people.clear_margin == 0
    assert "people_clear_margin" not in reward.digest_dict()  # the people setting's records keep their digest
    [clearing] = memory_modules(seen_planner(RewardConfig.preset("paper", seen_weight=1.0, people_memory=0.4,
                                                                 people_clear_margin=0.3)), walls, people)
    assert clearing.module.people.clear_margin == 0.3
    out = module(TensorDict(latent=torch.zeros(4, 16, 16), pose=torch.zeros(3), evidence_box=NO_TARGET))
    assert out["seen_obstacles"].shape == (5 * 8 + 2 * 8, 3) == module.module.entry_shape
    # the planner's env carries the default 4 s of obstacle points until it is sized to the memory
    state = TensorDict(latent=torch.zeros(1, 1, 1), evidence=torch.zeros(2), pose=torch.zeros(3),
                       prev_action=torch.zeros(3), seen_obstacles=out["seen_obstacles"])
    with pytest.raises(ValueError, match=r"'seen_obstacles' is \[\*B, 56, 3\] but the planner's env carries "
                                         r"\[\*B, 160, 3\]: size it"):
        planner(state.clone())
    planner.env.size_memories({"seen_obstacles": module.module.entry_shape})
    assert planner(state)["action"].shape == (3,)
    with pytest.raises(KeyError, match="not memories this env carries"):
        planner.env.size_memories({"seen_views": (20, 12)})

    from cstwm_torchrl.world_model.codec import SHIPPED_CODEC

    walls.save(tmp_path / "walls")
    people.save(tmp_path / "people")
    with pytest.raises(ValueError, match="reads free_space, but it is given as the people_space head"):
        load_view_modules("segmentation", SHIPPED_CODEC, tmp_path / "walls", "cpu", tmp_path / "walls")
    *_, loaded = load_view_modules("segmentation", SHIPPED_CODEC, tmp_path / "walls", "cpu", tmp_path / "people")
    assert loaded.config.label == "people_space"


def test_the_head_recipe_trains_the_head_its_label_names(recipe, tmp_path):
    train_head = recipe("train_free_space_head")
    with pytest.raises(ValueError, match="label must be one of"):
        train_head.Args(train=[tmp_path], val=[tmp_path], out=tmp_path / "head", label="walls")
    with pytest.raises(ValueError, match="no people_space label: run `cstwm people-space-labels"):
        train_head.label_settings([tmp_path], "people_space")
    # a person's distance in the column that a latent's channel 0 marks; the head keeps the label it was given
    g = torch.Generator().manual_seed(0)
    distance = 0.5 + 1.5 * torch.rand(96, 2, generator=g)
    z = 0.1 * torch.randn(96, 4, 8, 8, generator=g)
    z[:, 0, :, :4] += distance[:, :1, None]
    z[:, 0, :, 4:] += distance[:, 1:, None]
    config = FreeSpaceHeadConfig(latent_channels=4, latent_size=8, channels=(8, 16, 16), hidden=16, rays=2,
                                 label="people_space")
    head, history = train_head.train(z[:64], distance[:64], z[64:], distance[64:], config, epochs=2, batch_size=32,
                                     lr=1e-2, seed=0, progress=False)
    assert head.config.label == "people_space" and len(history) == 2 and np.isfinite(history[-1]["mae"])


def test_the_shipped_people_space_head_and_its_val_figures():
    import json

    from cstwm_torchrl.data.datasets import trained_families
    from cstwm_torchrl.world_model.latent_head import SHIPPED_PEOPLE_SPACE_HEAD

    head = FreeSpaceHead.load(SHIPPED_PEOPLE_SPACE_HEAD)
    assert (head.config.rays, head.config.max_range, head.config.label) == (8, 2.0, "people_space")
    provenance = json.loads((SHIPPED_PEOPLE_SPACE_HEAD / "provenance.json").read_text())
    val = provenance["val"]
    assert val["auroc_near"] > 0.95 and val["mae_near"] < 0.25 and val["near_columns"] > 1000 and val["rows"] > 10000
    assert trained_families(SHIPPED_PEOPLE_SPACE_HEAD) == ["apartment", "hall"]
