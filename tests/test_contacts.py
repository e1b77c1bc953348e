"""What cut the robot's moves: the replay of recorded episodes tells walls from people (known answers)."""
import json
import math

import numpy as np
import pytest
import torch

from cstwm_envs import TaskConfig
from cstwm_envs.robot import RobotConfig
from cstwm_envs.task import generate_episode
from cstwm_torchrl.evaluation.contacts import contact_kinds, episode_contacts, recorded_contacts

ROBOT = RobotConfig()
CONFIG = {"num_distractors": 1, "max_steps": 200, "contact": "slide"}


def scripted_episode(steer, steps=60, protocol="standard"):
    """(record, actions) of an apartment val episode driven by ``steer(world) -> action`` in the planar world."""
    task = TaskConfig(scene_family="apartment", split="val", protocol=protocol, num_distractors=1,
                      max_episode_steps=200, contact="slide")
    scene_seed, scene, spec = generate_episode(task, ROBOT, 0)
    world = spec.world(scene, ROBOT)
    world.contact_mode = "slide"
    actions, contact, distance = [], [], []
    for _ in range(steps):
        action = np.asarray(steer(world), dtype=np.float32)
        world.step(action)
        actions.append(action)
        contact.append(world.contact)
        distance.append(float(np.linalg.norm(world.human_positions()[0] - world.robot_pose[:2])))
    record = {"family": "apartment", "split": "val", "protocol": protocol, "seed": 0, "scene_seed": scene_seed,
              "log": {"contact": contact, "distance": distance}}
    return record, np.stack(actions)


def at_person(world, facing=True, wait_to_turn=False):
    """Full speed at the distractor, turning to face it (``facing``) or to show it the robot's back; with
    ``wait_to_turn``, no translation until the turn is done (the robot's frame: x ahead, y left)."""
    x, y, yaw = world.robot_pose
    dx, dy = world.human_positions()[1] - np.array([x, y])
    ahead = np.array([np.cos(yaw) * dx + np.sin(yaw) * dy, -np.sin(yaw) * dx + np.cos(yaw) * dy])
    ahead = ahead / max(np.linalg.norm(ahead), 1e-9) * ROBOT.v_max
    turn = np.remainder(np.arctan2(dy, dx) + (0 if facing else np.pi) - yaw + np.pi, 2 * np.pi) - np.pi
    if wait_to_turn and abs(turn) > 0.1:
        ahead = 0 * ahead
    return [*ahead, np.clip(turn / ROBOT.dt, -ROBOT.omega_max, ROBOT.omega_max)]


def face_then_back_in():
    """A steer that faces the distractor until 1.5 m from it, then turns its back to it (2.6 s at full rate)
    and backs in."""
    turned = False

    def steer(world):
        nonlocal turned
        turned = turned or np.linalg.norm(world.human_positions()[1] - world.robot_pose[:2]) < 1.5
        return at_person(world, facing=not turned, wait_to_turn=turned)
    return steer


@pytest.mark.parametrize("steer, kinds", [
    (at_person, {"person in view"}),
    (lambda world: at_person(world, facing=False), {"person not seen"}),  # it starts 3 m away: never in view
    (face_then_back_in(), {"person seen <= 4 s"}),  # its first cuts, within 20 steps of the last view
])
def test_driving_into_the_distractor_is_a_contact_with_a_person_seen_as_the_camera_saw_it(steer, kinds):
    record, actions = scripted_episode(steer)
    cuts = episode_contacts(record, actions, CONFIG, ROBOT)
    assert sum(record["log"]["contact"]) == len(cuts) > 5 and all(c["distance"] <= 0.05 for c in cuts)
    assert {c["kind"] for c in cuts[:5]} == kinds
    # where each cut move went: within the camera's view at the person in view, behind the robot otherwise (the
    # robot turning as it goes), at the platform's speed
    ahead, half_fov = kinds == {"person in view"}, math.degrees(ROBOT.fov / 2)
    assert all(c["off_axis"] <= half_fov if ahead else c["off_axis"] > 90 for c in cuts[:5])
    assert all(c["speed"] == pytest.approx(ROBOT.v_max, abs=1e-6) for c in cuts[:5])
    assert [c["target_distance"] for c in cuts] == [record["log"]["distance"][c["step"]] for c in cuts]


def test_driving_into_a_wall_is_a_static_contact():
    # straight ahead at full speed, never turning: the room's wall cuts the moves, the person is elsewhere
    record, actions = scripted_episode(lambda world: [ROBOT.v_max, 0.0, 0.0])
    cuts = episode_contacts(record, actions, CONFIG, ROBOT)
    assert len(cuts) == sum(record["log"]["contact"]) > 0 and {c["kind"] for c in cuts} == {"static"}


def test_a_replay_that_departs_from_its_record_is_refused():
    record, actions = scripted_episode(lambda world: [ROBOT.v_max, 0.0, 0.0])
    first = record["log"]["contact"].index(True)
    record["log"]["contact"][first] = False
    with pytest.raises(ValueError, match=f"departs from the record at step {first}"):
        episode_contacts(record, actions, CONFIG, ROBOT)
    with pytest.raises(ValueError, match=r"actions must be \[60, 3\]"):
        episode_contacts(record, actions[:10], CONFIG, ROBOT)


def test_a_trace_with_exact_commands_is_replayed_as_tightly_as_a_states_file():
    from cstwm_torchrl.evaluation.contacts import recorded_actions

    exact = np.array([[0.123456789, -0.5, 0.3]] * 4, dtype=np.float32).astype(np.float64)
    kept, tolerance = recorded_actions({"trace": {"action": exact.tolist()}}, None)
    assert np.array_equal(kept, exact) and tolerance == 1e-4
    assert recorded_actions({"trace": {"action": np.round(exact, 4).tolist()}}, None)[1] == 0.01  # an older trace
    assert recorded_actions({"trace": {}}, None) is None
    states = recorded_actions({"trace": {"action": exact.tolist()}}, {"action": torch.zeros(4, 3)})  # states first
    assert np.array_equal(states[0], np.zeros((4, 3))) and states[1] == 1e-4


def test_recorded_contacts_count_the_episodes_of_a_results_directory(tmp_path):
    from cstwm_torchrl.files import save_tensors

    cell = tmp_path / "episodes/random/apartment-val-standard"
    cell.mkdir(parents=True)
    (tmp_path / "config.json").write_text(json.dumps(CONFIG))
    into_wall, turn = (lambda world: [ROBOT.v_max, 0.0, 0.0]), (lambda world: [0.0, 0.0, 0.5])
    # a planner's episode (its states file), the same as a trace (actions rounded to 1e-4), a turn in place, and
    # an old record with neither, which is skipped
    for seed, (steer, kept) in enumerate(((into_wall, "states"), (into_wall, "trace"), (turn, "states"),
                                          (turn, None))):
        record, actions = scripted_episode(steer)
        if kept == "trace":
            record["trace"] = {"action": np.round(actions, 4).tolist()}
        (cell / f"seed_{seed:04d}.json").write_text(json.dumps(record))
        if kept == "states":  # the planner's detection: a box of area 0.09 (1.3 m by the range estimate)
            evidence = torch.tensor([[0.9, 0.09]]).expand(len(actions), 2)
            save_tensors({"action": torch.as_tensor(actions), "evidence": evidence},
                         cell / f"seed_{seed:04d}.states.safetensors")
    [counts] = recorded_contacts(tmp_path, ["random"]).values()
    walls = sum(json.loads((cell / "seed_0000.json").read_text())["log"]["contact"])
    moves = counts.pop("moves")
    assert counts == {"episodes": 3, "with_contact": 2, "steps": 180, "contact_steps": 2 * walls, "skipped": 1,
                      "outside_view": 0, "kinds": {kind: 2 * walls if kind == "static" else 0 for kind in contact_kinds()}}
    assert [m["off_axis"] for m in moves] == [0.0] * (2 * walls)  # straight ahead, into the wall
    assert [m["estimated_range"] for m in moves] == [pytest.approx(0.39 / 0.3)] * walls + [None] * walls  # trace: none
    with pytest.raises(ValueError, match="no episode of 'bc' kept its actions"):
        recorded_contacts(tmp_path, ["bc"])
    # states that keep the target belief: the planner's range is its point's distance where it saw the target
    from cstwm_torchrl.evaluation.contacts import estimated_ranges

    belief = torch.tensor([[3.0, 4.0, 0.0, 0.0, 0.0, 1.0], [3.0, 4.0, 0.0, 0.0, 1.0, 0.0]])
    ranges = estimated_ranges({"evidence": torch.tensor([[0.9, 0.09]] * 2), "pose": torch.tensor([[0.0, 0.0, 1.0]] * 2),
                               "target_belief": belief})
    assert ranges[0] == pytest.approx(5.0) and np.isnan(ranges[1])   # not 0.39 / 0.3: the belief's own estimate

    from cstwm_torchrl.cli import main

    (tmp_path / "config.json").write_text(json.dumps({**CONFIG, "methods": ["random", "pid"]}))
    assert main(["contacts", str(tmp_path), "--moves", "--out", str(tmp_path / "contacts.md")]) == 0  # pid: none
    text = (tmp_path / "contacts.md").read_text()
    assert f"| random | 3 (1) | 2 | {2 * walls} / 180 | 0 | {2 * walls} | 0 |" in text
    assert text.count("| random | apartment-val-standard 0 |") == 2 * walls and "| static | 0 | 1.20 |" in text
    written = json.loads((tmp_path / "contacts.json").read_text())["contacts"]["random"]
    assert written.pop("moves") == json.loads(json.dumps(moves)) and written == counts
