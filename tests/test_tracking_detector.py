"""The tracking detector ("learned-track"): its prior-box input, the track it keeps along an episode, the
resets that start the track afresh, and its training helpers."""

import pytest
import torch
from tensordict import TensorDict

from cstwm_envs.policies import PIDPolicy
from cstwm_envs.robot import RobotConfig
from cstwm_torchrl.data.detectors import (CNNDetectorConfig, CNNEvidenceDetector, TrackingEvidenceDetector, box_mask,
                                          load_detector)

NONE = (-1.0, -1.0, -1.0, -1.0)


def tiny_network(prior_box: bool = True, image_size: int = 16) -> CNNEvidenceDetector:
    torch.manual_seed(0)
    return CNNEvidenceDetector(CNNDetectorConfig(image_size=image_size, channels=(8, 16), hidden=16,
                                                 prior_box=prior_box)).eval()


def views(n: int, size: int = 16, seed: int = 0) -> torch.Tensor:
    return torch.randint(0, 256, (n, size, size, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def test_box_mask_marks_the_pixels_whose_centres_lie_inside_the_box():
    mask = box_mask(torch.tensor([[0.0, 0.0, 0.5, 0.25], NONE, [0.5, 0.5, 1.0, 1.0]]), 4)
    # pixel centres at 0.125, 0.375, 0.625, 0.875: columns (x) 0-1 and row (y) 0; nothing; the lower right 2x2
    expected = torch.zeros(3, 1, 4, 4)
    expected[0, 0, 0, :2] = 1
    expected[2, 0, 2:, 2:] = 1
    assert torch.equal(mask, expected)
    with pytest.raises(ValueError, match=r"\[B, 4\]"):
        box_mask(torch.zeros(4), 4)


def test_a_prior_box_network_reads_its_prior_and_a_plain_one_refuses_one():
    images = views(3)
    plain = tiny_network(prior_box=False)
    with pytest.raises(ValueError, match="reads no prior box"):
        plain.detect(images, torch.zeros(3, 4))
    network = tiny_network()
    with torch.no_grad():
        without = network.outputs(images)
        assert torch.equal(network.outputs(images, torch.tensor([NONE] * 3))[0], without[0])  # None = no prior
        assert not torch.equal(network.outputs(images, torch.tensor([[0.0, 0.0, 1.0, 1.0]] * 3))[0], without[0])
    with pytest.raises(ValueError, match=r"prior_box must be \[B=3, 4\]"):
        network.outputs(images, torch.zeros(2, 4))


def test_the_tracking_detector_reads_each_view_with_the_last_box_of_its_episode(tmp_path):
    network = tiny_network()
    network.save(tmp_path / "track")
    detector = load_detector(tmp_path / "track")
    assert isinstance(detector, TrackingEvidenceDetector) and not isinstance(load_detector("learned"),
                                                                             TrackingEvidenceDetector)
    network = detector.network
    first, second = views(1, seed=1)[0], views(1, seed=2)[0]
    with torch.no_grad():
        td = detector(TensorDict(rgb=first))
        assert torch.equal(detector.previous_box, td["evidence_box"][None])
        expected = network.detect(second[None], td["evidence_box"][None])  # the next view, with that prior
        assert torch.equal(detector(TensorDict(rgb=second))["evidence"], expected[0][0])
        # read() and detect() on another batch (a simulator planner's candidate views) read the stored prior and
        # store nothing
        stored, batch = detector.previous_box.clone(), views(5, seed=3)
        assert torch.equal(detector.detect(batch)[0], network.detect(batch, stored.expand(5, 4))[0])
        assert torch.equal(detector.read(TensorDict(rgb=batch, batch_size=[5]))[0], detector.detect(batch)[0])
        assert torch.equal(detector.previous_box, stored)
    with pytest.raises(ValueError, match="one view at a time"):
        detector(TensorDict(rgb=batch, batch_size=[5]))
    detector.reset()
    assert detector.previous_box is None
    with torch.no_grad():
        assert torch.equal(detector(TensorDict(rgb=first))["evidence"], network.detect(first[None])[0][0])
    with pytest.raises(ValueError, match="prior-box network"):
        TrackingEvidenceDetector(tiny_network(prior_box=False))


def test_a_new_episode_starts_the_track_afresh_in_the_pid_and_the_mpc_policy(tmp_path):
    detector = TrackingEvidenceDetector(tiny_network(image_size=64))
    frame = views(1, size=64)[0].numpy()
    pid = PIDPolicy(RobotConfig(), detector=detector.read_frame)
    pid.act({"rgb": frame}, {})
    assert detector.previous_box is not None  # read_frame is an episode reading
    pid.reset()
    assert detector.previous_box is None

    from cstwm_torchrl.planning.cem import PlannerBudget
    from cstwm_torchrl.planning.mpc import MPCPolicy
    from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig, save_transition

    torch.manual_seed(0)
    save_transition(CausalTransition(TransitionConfig.preset("cpu")), tmp_path / "wm")
    policy = MPCPolicy.from_checkpoint(tmp_path / "wm", PlannerBudget(horizon=1, candidates=2, elites=2, iterations=1,
                                                                       sampling_steps=1), detector=detector)
    policy(TensorDict(rgb=torch.as_tensor(frame), pose=torch.zeros(3), prev_action=torch.zeros(3)))
    assert detector.previous_box is not None
    policy.reset(0)
    assert detector.previous_box is None


def test_training_priors_come_from_the_previous_row_of_the_same_segment(recipe):
    train = recipe("train_detector")
    box = torch.tensor([[0.1, 0.1, 0.3, 0.5], [0.2, 0.1, 0.4, 0.5], NONE, [0.5, 0.5, 0.7, 0.9]])
    prior = train.previous_boxes(box, torch.tensor([0, 0, 0, 1]))
    assert torch.equal(prior, torch.tensor([NONE, [0.1, 0.1, 0.3, 0.5], [0.2, 0.1, 0.4, 0.5], NONE]))
    generator = torch.Generator().manual_seed(0)
    moved = train.perturbed_prior(box.repeat(100, 1), 0.1, 0.0, generator)
    kept = box.repeat(100, 1)[:, 0] >= 0
    assert torch.all(moved[~kept] == -1) and torch.all((moved[kept] >= 0) & (moved[kept] <= 1))
    # at most 10% of the size from the label box, in each coordinate (centre shift plus half the resize)
    size = (box[:, 2:] - box[:, :2]).repeat(100, 1)[kept].repeat(1, 2)
    assert torch.all((moved[kept] - box.repeat(100, 1)[kept]).abs() <= 0.1 * size * 1.5 + 1e-6)
    dropped = train.perturbed_prior(box.repeat(1000, 1), 0.0, 0.2, generator)
    rate = (dropped[kept.repeat(10)][:, 0] < 0).float().mean()
    assert 0.15 < rate < 0.25
    flip = torch.tensor([True, False, True, True])
    assert torch.equal(train.mirrored(box, flip)[0], torch.tensor([0.7, 0.1, 0.9, 0.5]))
    assert torch.equal(train.mirrored(box, flip)[2], torch.tensor(NONE))


def test_the_shipped_tracking_detector_reads_the_person_its_prior_points_at(make_task):
    """A held-out view with the target left of centre and a distractor, the top humanoid box, at the right: with
    the target's box as its prior the shipped tracking detector reads the target, with the distractor's the
    distractor; the plain detector, which has no prior, does not read the target there."""
    from cstwm_envs.policies import ExpertPolicy

    env = make_task(scene_family="hall", split="test", image_size=64, num_distractors=2)
    obs, info = env.reset(seed=0)
    expert = ExpertPolicy(env.unwrapped.robot_config)
    for _ in range(77):
        obs, _, _, _, info = env.step(expert.act(obs, info))
    target, top = (torch.as_tensor(info[key]).reshape(1, 4).float() for key in ("box_target", "box_any"))
    centre = lambda box: float(box[0, 0] + box[0, 2]) / 2  # noqa: E731
    assert centre(target) < 0.6 and centre(top) > 0.8  # the scene this test is about
    frame = obs["rgb"][0].cpu()[None]
    tracking = load_detector("learned-track")
    with torch.no_grad():
        on_target = tracking.detect(frame, target)[1]
        on_top = tracking.detect(frame, top)[1]
        plain = load_detector("learned").detect(frame)[1]
    assert abs(centre(on_target) - centre(target)) < 0.1 and abs(centre(on_top) - centre(top)) < 0.1
    assert abs(centre(plain) - centre(target)) > 0.15  # 0.24 when written: its box reaches over to the distractor


def test_the_recipe_trains_a_tracking_detector_on_the_targets_labels(tmp_path, recipe, tiny_data):
    out = tmp_path / "track"
    provenance = recipe("train_detector").main(["--prior-box", "--train", str(tiny_data / "train"), "--val",
                                                str(tiny_data / "val"), "--epochs", "1", "--batch-size", "8",
                                                "--out", str(out)])
    detector = load_detector(out)
    assert isinstance(detector, TrackingEvidenceDetector) and detector.network.config.prior_box
    assert provenance["settings"]["prior_box"] is True and provenance["val"]["rows"] > 0
    import json

    assert "the target" in json.loads((out / "config.json").read_text())["extra"]["labels"]
    # eval_detector runs it along the logged segments against the target's labels
    table = recipe("eval_detector").main(["--detector", str(out), "--labels", "target", "--data",
                                          str(tiny_data / "val")])
    assert table[str(tiny_data / "val")]["rows"] == provenance["val"]["rows"]
