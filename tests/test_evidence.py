"""Target evidence: the detector interface, the CNN detector and its recipe, GroundingDINO, the PID's detector."""

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from cstwm_envs.policies import ExpertPolicy, PIDPolicy
from cstwm_envs.robot import RobotConfig
from cstwm_torchrl.data.detectors import (
    BOX_THRESHOLD, VISIBILITY_THRESHOLD, CNNDetectorConfig, CNNEvidenceDetector, ImageEvidenceDetector,
    SegmentationEvidence, auroc, evaluate_detector, evidence_scalar, is_visible, load_detector,
)


class LookupDetector(ImageEvidenceDetector):
    """Answers with given readings, in order (a detector with known output)."""

    def __init__(self, evidence, box):
        super().__init__()
        self.evidence, self.box, self.cursor = evidence, box, 0

    def detect(self, images):
        n = len(self.check_images(images))
        out = self.evidence[self.cursor:self.cursor + n], self.box[self.cursor:self.cursor + n]
        self.cursor += n
        return out


def test_auroc_known_answers():
    assert auroc([0.1, 0.4, 0.35, 0.8], [False, False, True, True]) == 0.75
    assert auroc([0.1, 0.2, 0.8, 0.9], [False, False, True, True]) == 1.0
    assert auroc([0.9, 0.8, 0.2, 0.1], [False, False, True, True]) == 0.0
    assert auroc([0.5, 0.5, 0.5, 0.5], [False, True, False, True]) == 0.5  # ties count one half
    assert np.isnan(auroc([0.1, 0.2], [True, True]))
    with pytest.raises(ValueError, match="same length"):
        auroc([0.1, 0.2], [True])


def test_scalar_input_and_threshold_defined_once():
    h_vis, h_area = torch.tensor([0.0, 0.5, 1.0]), torch.tensor([0.0, 0.04, 0.25])
    expected = torch.tensor([0.0, 0.4 * 0.5 + 0.6 * 0.2, 0.4 + 0.6 * 0.5])
    torch.testing.assert_close(evidence_scalar(h_vis, h_area), expected)
    np.testing.assert_allclose(evidence_scalar(h_vis.numpy(), h_area.numpy()), expected.numpy(), rtol=1e-6)
    assert VISIBILITY_THRESHOLD == 0.35 and BOX_THRESHOLD == 0.20
    assert is_visible(torch.tensor([0.34, 0.35])).tolist() == [False, True]


def test_evaluate_detector_on_known_readings():
    n = 6
    images = torch.zeros(n, 8, 8, 3, dtype=torch.uint8)
    evidence = torch.tensor([[0.9, 0.04], [0.6, 0.01], [0.0, 0.0], [0.3, 0.0025], [0.95, 0.09], [0.0, 0.0]])
    box = torch.tensor([[0.4, 0.4, 0.6, 0.6], [0.1, 0.1, 0.2, 0.2], [-1] * 4, [0.5, 0.5, 0.55, 0.55],
                        [0.0, 0.2, 0.3, 0.5], [-1] * 4])
    perfect = evaluate_detector(LookupDetector(evidence, box), images, evidence, box, batch_size=4)
    assert perfect["mae_h_vis"] == 0 and perfect["mae_scalar"] == 0 and perfect["centre_error"] == 0
    assert perfect["auroc_visibility"] == 1.0 and perfect["accuracy_visibility"] == 1.0
    assert perfect["visible"] == 3 and perfect["rows"] == n
    # everything seen at 0.5 with every box shifted by 0.1 in x
    shifted = torch.where(box >= 0, box + torch.tensor([0.1, 0, 0.1, 0]), box)
    constant = evaluate_detector(LookupDetector(torch.tensor([[0.5, 0.04]] * n), shifted), images, evidence, box)
    assert constant["auroc_visibility"] == 0.5
    assert constant["mae_h_vis"] == pytest.approx(float((evidence[:, 0] - 0.5).abs().mean()))
    assert constant["centre_error"] == pytest.approx(0.1)
    with pytest.raises(ValueError, match=r"evidence \[N, 2\]"):
        evaluate_detector(LookupDetector(evidence, box), images, evidence[:, :1], box)


def test_cnn_detector_shapes_threshold_save_load_and_errors(tmp_path):
    torch.manual_seed(0)
    detector = CNNEvidenceDetector(CNNDetectorConfig(image_size=32, channels=(8, 16), hidden=16)).eval()
    images = torch.randint(0, 256, (5, 32, 32, 3), dtype=torch.uint8)
    # a TensorDict batch [5] goes through the module interface with the same result as detect()
    td = detector(TensorDict({"rgb": images}, batch_size=[5]))
    evidence, box = detector.detect(images)
    torch.testing.assert_close(td["evidence"], evidence)
    assert evidence.shape == (5, 2) and box.shape == (5, 4)
    seen = box[:, 0] >= 0
    area = (box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1])
    torch.testing.assert_close(evidence[seen, 1], area[seen])
    assert ((box[seen, 2:] >= box[seen, :2]).all() and (box[seen] <= 1).all())
    # below the box threshold: no box, H = (0, 0), as the labels
    with torch.no_grad():
        detector.head.bias[0] = -50.0
    evidence, box = detector.detect(images)
    assert (evidence == 0).all() and (box == -1).all()
    detector.save(tmp_path / "det")
    loaded = CNNEvidenceDetector.load(tmp_path / "det")
    for a, b in zip(detector.outputs(images), loaded.outputs(images)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert json.loads((tmp_path / "det" / "config.json").read_text())["config"]["channels"] == [8, 16]
    with pytest.raises(ValueError, match=r"uint8 \[B, H, W, 3\]"):
        detector.detect(images.float())
    with pytest.raises(ValueError, match="must be 32x32"):
        detector.detect(torch.zeros(1, 64, 64, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="multiple of"):
        CNNDetectorConfig(image_size=30, channels=(8, 16))
    with pytest.raises(FileNotFoundError, match="config.json"):
        CNNEvidenceDetector.load(tmp_path / "nothing")


def test_segmentation_reference_reads_the_labels():
    td = TensorDict({"evidence_any": torch.tensor([[0.8, 0.05]]), "box_any": torch.tensor([[0.1, 0.2, 0.3, 0.45]]),
                     "evidence_target": torch.zeros(1, 2), "box_target": -torch.ones(1, 4)}, batch_size=[1])
    out = SegmentationEvidence()(td.clone())
    torch.testing.assert_close(out["evidence"], td["evidence_any"])
    torch.testing.assert_close(out["evidence_box"], td["box_any"])
    out = SegmentationEvidence("target")(td.clone())
    assert (out["evidence"] == 0).all()
    with pytest.raises(ValueError, match="semantics"):
        SegmentationEvidence("people")


def test_pid_turns_toward_the_detected_box_and_reads_labels_without_a_detector():
    robot = RobotConfig()
    left_box = (np.array([0.9, 0.04]), np.array([0.05, 0.3, 0.25, 0.7]))
    pid = PIDPolicy(robot, detector=lambda frame: left_box)
    action = pid.act({"rgb": np.zeros((64, 64, 3), np.uint8)}, {})
    assert action[2] > 0  # box left of centre -> turn left (positive yaw rate)
    reference = PIDPolicy(robot)
    right = {"evidence_any": np.array([0.9, 0.04]), "box_any": np.array([0.75, 0.3, 0.95, 0.7])}
    assert reference.act({}, right)[2] < 0


def test_shipped_detector_reads_rendered_frames_close_to_the_labels(make_task):
    """The shipped CNN on frames of held-out test scenes it never saw, against the segmentation labels."""
    env = make_task(scene_family="hall", split="test", image_size=64, num_distractors=2)
    detector = load_detector("learned")
    obs, info = env.reset(seed=3)
    frames, labels, boxes = [], [], []
    for _ in range(30):
        frames.append(obs["rgb"][0].cpu())
        labels.append(torch.as_tensor(info["evidence_any"]).reshape(2))
        boxes.append(torch.as_tensor(info["box_any"]).reshape(4))
        obs, _, _, _, info = env.step(ExpertPolicy(env.unwrapped.robot_config).act(obs, info))
    result = evaluate_detector(detector, torch.stack(frames), torch.stack(labels).float(), torch.stack(boxes).float())
    assert result["mae_scalar"] < 0.05, result  # 0.010 when written
    assert result["centre_error"] < 0.08, result  # 0.029
    assert result["accuracy_visibility"] >= 0.9, result


def test_detector_recipe_trains_saves_and_reports_what_the_saved_model_scores(tmp_path, recipe, tiny_data):
    out = tmp_path / "detector"
    provenance = recipe("train_detector").main(["--train", str(tiny_data / "train"), "--val", str(tiny_data / "val"),
                                                "--epochs", "2", "--batch-size", "8", "--out", str(out)])
    assert {p.name for p in out.iterdir()} == {"model.safetensors", "config.json", "digests.json", "provenance.json"}
    assert (out / "provenance.json").read_text() == json.dumps(provenance, indent=1) + "\n"  # text: NaN == NaN
    assert provenance["train_rows"] == provenance["train_data"][0]["rows"] and len(provenance["history"]) == 2
    # the recorded val figures are those of the saved weights
    from cstwm_torchrl.data.datasets import open_dataset

    rows = open_dataset(tiny_data / "val")[0][:]
    again = evaluate_detector(load_detector(out), rows["rgb"], rows["evidence_any"], rows["box_any"])
    for key in ("mae_h_vis", "mae_scalar", "rows"):
        assert round(again[key], 4) == provenance["val"][key]
    # the evaluation recipe reads the same checkpoint and data to the same figures
    table = recipe("eval_detector").main(["--detector", str(out), "--data", str(tiny_data / "val"),
                                          "--out", str(tmp_path / "eval.json")])
    assert json.dumps(table[str(tiny_data / "val")], sort_keys=True) == json.dumps(again, sort_keys=True)  # NaN == NaN
    assert json.loads((tmp_path / "eval.json").read_text())["results"][str(tiny_data / "val")]["rows"] == again["rows"]
    # --ranges: the belief's range estimates against the replayed robot-target distance
    import shutil

    from cstwm_torchrl.cli import main as cstwm

    labelled = shutil.copytree(tiny_data / "val", tmp_path / "val")
    assert cstwm(["target-distance-labels", str(labelled)]) == 0
    ranged = recipe("eval_detector").main(["--detector", str(out), "--labels", "target", "--ranges", "--data",
                                           str(labelled), "--out", str(tmp_path / "ranges.json")])
    [by_weight] = ranged["ranges"].values()
    assert [r["views"] for r in by_weight] == [by_weight[0]["views"]] * 3   # the same views at every weight
    assert set(json.loads((tmp_path / "ranges.json").read_text())["ranges"][str(labelled)]) == {"0.0", "1.0", "0.5"}
    assert "Range estimates (m)" in (tmp_path / "ranges.md").read_text()   # the printed tables, beside the JSON


def test_range_errors_score_each_estimate_on_the_visible_readings(recipe):
    import math

    from tensordict import TensorDict

    from cstwm_envs.robot import RobotConfig
    from cstwm_envs.world import HUMAN_RADIUS
    from cstwm_torchrl.planning.objective import RANGE_CONSTANT

    robot = RobotConfig()
    errors = recipe("eval_detector").range_errors
    below = math.atan(robot.camera_height / (1.3 - HUMAN_RADIUS)) - robot.camera_pitch
    feet = (math.tan(below) / math.tan(robot.fov / 2) + 1) / 2   # the bottom edge of a person 1.3 m ahead
    rows = TensorDict({"read_evidence": torch.tensor([[0.9, (RANGE_CONSTANT / 2.0) ** 2], [0.1, 0.05]]),
                       "read_box": torch.tensor([[0.4, 0.2, 0.6, feet], [0.4, 0.2, 0.6, 0.5]]),
                       "target_distance": torch.tensor([[1.3], [1.0]])}, batch_size=[2])
    area, feet_only, mean = errors(rows)   # the second view reads no visible target: left out
    assert (area["views"], area["near_views"]) == (1, 1)
    assert area["mae"] == pytest.approx(0.7) and area["bias"] == pytest.approx(0.7)
    assert feet_only["mae"] == pytest.approx(0.0, abs=1e-5) and mean["near_bias"] == pytest.approx(0.35, abs=1e-5)
