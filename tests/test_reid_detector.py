"""The re-identifying detector ("learned-reid"): the target description it reads, how an episode names its
target (once, from the first view's box), the resets, the PID tracker's use of it, and its training helpers."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from cstwm_envs.policies import PIDPolicy
from cstwm_envs.robot import RobotConfig
from cstwm_torchrl.data.detectors import (DESCRIPTION_FIELDS, CNNDetectorConfig, CNNEvidenceDetector,
                                          ReidEvidenceDetector, load_detector, segment_descriptions,
                                          target_description)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
from train_detector import perturbed_description  # noqa: E402

NONE = (-1.0, -1.0, -1.0, -1.0)
RED, BLUE, GREY = (230, 25, 25), (25, 25, 230), (128, 128, 128)


def person(size: int = 16, box=(0.25, 0.0, 0.75, 1.0), shirt=RED, trousers=BLUE) -> np.ndarray:
    """A grey view with a 'person' in ``box``: shirt colour on its upper half, trousers on its lower half."""
    view = np.full((size, size, 3), GREY, dtype=np.uint8)
    x0, y0, x1, y1 = (int(round(v * size)) for v in box)
    middle = (y0 + y1) // 2
    view[y0:middle, x0:x1] = shirt
    view[middle:y1, x0:x1] = trousers
    return view


def colour(rgb) -> list[float]:
    return [c / 255 - 0.5 for c in rgb]


def tiny_network(image_size: int = 16) -> CNNEvidenceDetector:
    torch.manual_seed(0)
    return CNNEvidenceDetector(CNNDetectorConfig(image_size=image_size, channels=(8, 16), hidden=16,
                                                 description=True)).eval()


def test_the_description_is_the_mean_colour_of_the_torso_and_legs_bands():
    views = torch.as_tensor(np.stack([person(), person(shirt=BLUE, trousers=RED), person(), person()]))
    boxes = torch.tensor([[0.25, 0.0, 0.75, 1.0], [0.25, 0.0, 0.75, 1.0], NONE, [0.25, 0.0, 0.3, 0.05]])
    description = target_description(views, boxes)
    assert description.shape == (4, len(DESCRIPTION_FIELDS))
    expected = torch.tensor([colour(RED) + colour(BLUE) + [1.0], colour(BLUE) + colour(RED) + [1.0]])
    assert torch.allclose(description[:2], expected, atol=1e-6)
    assert torch.equal(description[2:], torch.zeros(2, 7))  # no box; a box under MIN_DESCRIBED_AREA
    with pytest.raises(ValueError, match=r"box must be \[B=4, 4\]"):
        target_description(views, boxes[:2])


def test_a_description_network_reads_its_description_and_a_plain_one_refuses_one():
    views = torch.as_tensor(np.stack([person(), person()]))
    described = target_description(views, torch.tensor([[0.25, 0.0, 0.75, 1.0]] * 2))
    network = tiny_network()
    with torch.no_grad():
        none = network.outputs(views)[0]
        assert torch.equal(network.outputs(views, description=torch.zeros(2, 7))[0], none)  # None = no description
        assert not torch.equal(network.outputs(views, description=described)[0], none)
    with pytest.raises(ValueError, match=r"description must be \[B=2, 7\]"):
        network.outputs(views, description=torch.zeros(2, 6))
    plain = CNNEvidenceDetector(CNNDetectorConfig(image_size=16, channels=(8, 16), hidden=16))
    with pytest.raises(ValueError, match="reads no target description"):
        plain.outputs(views, description=described)


def test_an_episode_names_its_target_once_from_the_first_views_box(tmp_path):
    tiny_network().save(tmp_path / "reid")
    detector = load_detector(tmp_path / "reid")
    assert isinstance(detector, ReidEvidenceDetector)
    red, blue = torch.as_tensor(person()), torch.as_tensor(person(shirt=BLUE, trousers=RED))
    whole = torch.tensor([0.25, 0.0, 0.75, 1.0])
    with pytest.raises(RuntimeError, match="no target description"):
        detector.detect(red[None])
    with pytest.raises(ValueError, match="box_target"):
        detector(TensorDict({"rgb": red}, []))
    with torch.no_grad():
        first = detector(TensorDict({"rgb": red, "box_target": whole}, []))
        described = detector.description.clone()
        # later views are read with the first view's description, whatever their box_target says
        detector(TensorDict({"rgb": blue, "box_target": torch.tensor(NONE)}, []))
        assert torch.equal(detector.description, described)
        assert torch.equal(detector.detect(red[None])[0], first["evidence"][None])
        detector.reset()
        detector(TensorDict({"rgb": blue, "box_target": whole}, []))
        assert torch.allclose(detector.description[0, :6], torch.tensor(colour(BLUE) + colour(RED)), atol=1e-6)
        expected = detector.network.detect(red[None], description=detector.description)
    assert all(torch.equal(a, b) for a, b in zip(detector.detect(red[None]), expected))


def test_the_pid_tracker_tells_a_reid_detector_its_target_at_the_first_step(tmp_path):
    tiny_network().save(tmp_path / "reid")
    detector = load_detector(tmp_path / "reid")
    pid = PIDPolicy(RobotConfig(), detector=detector.read_frame)
    view = person()
    pid.act({"rgb": view}, {"box_target": np.array([0.25, 0.0, 0.75, 1.0], dtype=np.float32)})
    described = detector.description.clone()
    pid.act({"rgb": person(shirt=BLUE, trousers=RED)}, {"box_target": np.array(NONE, dtype=np.float32)})
    assert torch.equal(detector.description, described) and described[0, -1] == 1
    pid.reset()
    assert detector.description is None  # a new episode names its target afresh


def test_training_names_each_segments_target_by_its_first_described_row():
    views = torch.as_tensor(np.stack([person(), person(shirt=BLUE, trousers=RED), person(), person(), person()]))
    whole = [0.25, 0.0, 0.75, 1.0]
    boxes = torch.tensor([NONE, whole, whole, NONE, NONE])
    segments = torch.tensor([4, 4, 4, 7, 7])
    description = segment_descriptions(views, boxes, segments)
    named = torch.tensor(colour(BLUE) + colour(RED) + [1.0])  # row 1: the first of segment 4 with a box
    assert torch.allclose(description[:3], named.expand(3, 7), atol=1e-6)
    assert torch.equal(description[3:], torch.zeros(2, 7))  # segment 7 shows no one
    generator = torch.Generator().manual_seed(0)
    moved = perturbed_description(description, 0.05, 0.0, generator)
    assert (moved[:3, :6] - description[:3, :6]).abs().max() <= 0.05 and torch.equal(moved[:, 6], description[:, 6])
    assert torch.equal(moved[3:], torch.zeros(2, 7))
    assert torch.equal(perturbed_description(description, 0.05, 1.0, generator), torch.zeros(5, 7))


def test_the_shipped_reid_detector_reports_the_described_person_not_the_most_salient_one():
    from cstwm_torchrl import make_env

    # val apartment episode 1 starts with a distractor in view, larger than the target: the "any humanoid"
    # label box is the distractor's, and the plain detector reports a box between the two
    env = make_env("apartment", "val", "standard", episode_seeds=[1], max_episode_steps=10)
    try:
        td = env.reset()
    finally:
        env.close()
    rgb, target, salient = td["rgb"], td["box_target"], td["box_any"]

    def centre(box):
        return float(box[0] + box[2]) / 2

    assert abs(centre(target) - centre(salient)) > 0.25
    reid = load_detector("learned-reid")
    with torch.no_grad():
        plain = load_detector("learned").detect(rgb[None])[1][0]
        named = reid(td.clone())["evidence_box"]
    assert abs(centre(plain) - centre(target)) > 0.1  # the plain detector's box is not the target's
    assert abs(centre(named) - centre(target)) < 0.05
