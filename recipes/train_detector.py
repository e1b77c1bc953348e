"""Train the learned RGB evidence detector on logged frames against the segmentation labels.

Usage (from the repository root; data sets from ``recipes/collect.py``):

    python recipes/train_detector.py --train data/apartment/train data/hall/train \
        --val data/apartment/val data/hall/val --out checkpoints/evidence_cnn

The detector (:class:`cstwm_torchrl.data.detectors.CNNEvidenceDetector`) reads the view only and
learns the "any humanoid" label (``evidence_any``, ``box_any``): the visibility logit
with binary cross-entropy against the label's confidence H_vis, the box with an L1 loss
on views that have a labelled box. Augmentation: horizontal flips (box mirrored) and a
brightness scale. Writes ``OUT/model.safetensors``, ``OUT/config.json`` and
``OUT/provenance.json`` (command, data manifests, seed, code version, training time and
the val figures of :func:`cstwm_torchrl.data.detectors.evaluate_detector`), and prints the
val figures (MAE of H_vis, sqrt(H_area) and the scalar input; visibility AUROC).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F
import tyro

from cstwm_torchrl.data.datasets import provenance, read_rows
from cstwm_torchrl.data.detectors import CNNDetectorConfig, CNNEvidenceDetector, evaluate_detector
from cstwm_torchrl.files import write_json
from cstwm_torchrl.training import TrainingConfig, fit


@dataclass(kw_only=True)
class Args(TrainingConfig):
    """The learned RGB evidence detector (recipes/train_detector.py); the other training options are
    :class:`~cstwm_torchrl.training.TrainingConfig`'s."""

    epochs: int = 20
    box_weight: float = 4.0
    """Weight of the box L1 loss."""


def augment(rgb: torch.Tensor, box: torch.Tensor, generator: torch.Generator):
    """Random horizontal flip (box mirrored; -1 boxes stay -1) and brightness scale in [0.7, 1.3]."""
    flip = torch.rand(len(rgb), generator=generator) < 0.5
    rgb = torch.where(flip[:, None, None, None], rgb.flip(2), rgb)
    mirrored = torch.stack([1 - box[:, 2], box[:, 1], 1 - box[:, 0], box[:, 3]], dim=-1)
    box = torch.where((flip & (box[:, 0] >= 0))[:, None], mirrored, box)
    scale = 0.7 + 0.6 * torch.rand(len(rgb), 1, 1, 1, generator=generator)
    return (rgb.float() * scale).clamp(0, 255).to(torch.uint8), box


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    torch.manual_seed(args.seed)

    # the "any humanoid" labels, as a "humanoid" prompt reads
    rows, train_manifests = read_rows(args.train, ["rgb", "evidence_any", "box_any"])
    rgb, evidence, box = rows["rgb"], rows["evidence_any"], rows["box_any"]
    rows, val_manifests = read_rows(args.val, ["rgb", "evidence_any", "box_any"])
    val_rgb, val_evidence, val_box = rows["rgb"], rows["evidence_any"], rows["box_any"]
    image_size = rgb.shape[1]
    if val_rgb.shape[1:] != rgb.shape[1:]:
        raise ValueError(f"train views are {tuple(rgb.shape[1:])} but val views are {tuple(val_rgb.shape[1:])}")
    train_scenes = {m["settings"]["family"] + "/" + m["settings"]["split"] for m in train_manifests}
    print(f"[train_detector] {len(rgb)} train rows ({sorted(train_scenes)}), {len(val_rgb)} val rows, "
          f"{image_size} px", flush=True)

    detector = CNNEvidenceDetector(CNNDetectorConfig(image_size=image_size))

    def batch_loss(index, generator):
        images, target_box = augment(rgb[index], box[index], generator)
        logit, predicted_box = detector.outputs(images)
        has_box = target_box[:, 0] >= 0
        visibility_loss = F.binary_cross_entropy_with_logits(logit, evidence[index, 0])
        box_loss = F.l1_loss(predicted_box[has_box], target_box[has_box]) if has_box.any() else predicted_box.sum() * 0
        return visibility_loss + args.box_weight * box_loss

    def validate():
        val = {k: round(v, 4) for k, v in evaluate_detector(detector, val_rgb, val_evidence, val_box).items()}
        return -val["auroc_visibility"], val

    def describe(val):
        return (f"val MAE H_vis {val['mae_h_vis']:.3f}, sqrt-area {val['mae_sqrt_area']:.3f}, "
                f"scalar {val['mae_scalar']:.3f}; visibility AUROC {val['auroc_visibility']:.3f}")

    start = time.time()
    # the last epoch's weights are kept (the shipped detector was trained so)
    history = fit(detector, len(rgb), batch_loss, validate, args.epochs, args.batch_size, args.lr, args.seed,
                  "detector", keep="last", describe=describe)
    seconds = time.time() - start

    record = provenance("recipes/train_detector.py", argv, args, seed=args.seed, train_seconds=round(seconds, 1),
                        train_data=train_manifests, val_data=val_manifests, train_rows=len(rgb), val=history[-1], history=history)
    detector.save(args.out, extra={"labels": "evidence_any / box_any (any humanoid)", "val": history[-1]})
    write_json(args.out / "provenance.json", record)
    print(json.dumps({"val": history[-1], "train_seconds": round(seconds, 1)}, indent=1))
    return record


if __name__ == "__main__":
    main()
