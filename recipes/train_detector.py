"""Train the learned RGB evidence detector on logged frames against the segmentation labels.

Usage (from the repository root; data sets from ``recipes/collect.py``):

    python recipes/train_detector.py --train data/apartment/train data/hall/train \
        --val data/apartment/val data/hall/val --out checkpoints/evidence_cnn

The detector (:class:`cstwm_torchrl.data.detectors.CNNEvidenceDetector`) reads the view only and
learns the "any humanoid" label (``evidence_any``, ``box_any``): the visibility logit
with binary cross-entropy against the label's confidence H_vis, the box with an L1 loss
on views that have a labelled box. Augmentation: horizontal flips (box mirrored) and a
brightness scale.

``--prior-box`` trains the tracking detector (``load_detector("learned-track")``,
:class:`~cstwm_torchrl.data.detectors.TrackingEvidenceDetector`) instead: the target's own label
(``evidence_target``, ``box_target``), and as a fourth input the target box of the previous row of the
same segment, jittered by up to ``--prior-jitter`` of its size and dropped (no prior, as at an episode's
first step) with probability ``--prior-dropout``. Its val figures read each row with the previous row's
label box as the prior (the same dropout is not applied there).

    python recipes/train_detector.py --prior-box --train data/evt/apartment/train data/evt/hall/train \
        --val data/evt/apartment/val data/evt/hall/val --out cstwm_torchrl/checkpoints/evidence_cnn_track

``--description`` trains the re-identifying detector (``load_detector("learned-reid")``,
:class:`~cstwm_torchrl.data.detectors.ReidEvidenceDetector`): the target's own label, and as further inputs
the description (:func:`~cstwm_torchrl.data.detectors.target_description`) of the target's box in the first
row of the same segment that shows it, its colours shifted by up to ``--description-jitter`` (the light
changes along an episode) and dropped with probability ``--description-dropout``. Its val figures read each
row with its segment's description, unperturbed.

    python recipes/train_detector.py --description --epochs 6 --train data/wm/{apartment,hall}_{long_occlusion,short_occlusion,out_of_view,distractor_crossing}/train \
        --val data/wm/{apartment,hall}_standard/val --out cstwm_torchrl/checkpoints/evidence_cnn_reid

Writes ``OUT/model.safetensors``, ``OUT/config.json`` and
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
from cstwm_torchrl.data.detectors import CNNDetectorConfig, CNNEvidenceDetector, evaluate_detector, segment_descriptions
from cstwm_torchrl.files import write_json
from cstwm_torchrl.training import TrainingConfig, fit


@dataclass(kw_only=True)
class Args(TrainingConfig):
    """The learned RGB evidence detector (recipes/train_detector.py); the other training options are
    :class:`~cstwm_torchrl.training.TrainingConfig`'s."""

    epochs: int = 20
    box_weight: float = 4.0
    """Weight of the box L1 loss."""
    prior_box: bool = False
    """Train the tracking detector: the target's labels, the previous row's target box as a prior."""
    prior_jitter: float = 0.1
    """The prior box's random shift and resize, as a fraction of its width and height."""
    prior_dropout: float = 0.2
    """The probability that a training row is read without its prior."""
    description: bool = False
    """Train the re-identifying detector: the target's labels, its segment's target description as an input."""
    description_jitter: float = 0.05
    """The description colours' random shift (each channel, in view_input's [-0.5, 0.5] units)."""
    description_dropout: float = 0.05
    """The probability that a training row is read without a description."""

    def __post_init__(self):
        super().__post_init__()
        for name in ("prior_jitter", "prior_dropout", "description_jitter", "description_dropout"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"--{name.replace('_', '-')} must lie in [0, 1], got {getattr(self, name)}")
        if self.prior_box and self.description:
            raise ValueError("--prior-box and --description train different detectors; choose one")


def mirrored(box: torch.Tensor, flip: torch.Tensor) -> torch.Tensor:
    """Boxes [B, 4] mirrored left-right where ``flip`` [B] (-1 boxes stay -1)."""
    mirror = torch.stack([1 - box[:, 2], box[:, 1], 1 - box[:, 0], box[:, 3]], dim=-1)
    return torch.where((flip & (box[:, 0] >= 0))[:, None], mirror, box)


def augment(rgb: torch.Tensor, box: torch.Tensor, generator: torch.Generator, prior: torch.Tensor | None = None):
    """Random horizontal flip (boxes mirrored; -1 boxes stay -1) and brightness scale in [0.7, 1.3];
    a prior box [B, 4] is flipped with its view."""
    flip = torch.rand(len(rgb), generator=generator) < 0.5
    rgb = torch.where(flip[:, None, None, None], rgb.flip(2), rgb)
    scale = 0.7 + 0.6 * torch.rand(len(rgb), 1, 1, 1, generator=generator)
    rgb = (rgb.float() * scale).clamp(0, 255).to(torch.uint8)
    return rgb, mirrored(box, flip), None if prior is None else mirrored(prior, flip)


def previous_boxes(box: torch.Tensor, segment_id: torch.Tensor) -> torch.Tensor:
    """Per row, the box [4] of the row before it in the same segment (-1 at a segment's first row)."""
    previous = torch.cat([box.new_full((1, 4), -1.0), box[:-1]])
    first = torch.cat([torch.ones(1, dtype=torch.bool), segment_id[1:] != segment_id[:-1]])
    return torch.where(first[:, None], box.new_full((1, 4), -1.0), previous)


def perturbed_prior(prior: torch.Tensor, jitter: float, dropout: float, generator: torch.Generator) -> torch.Tensor:
    """Prior boxes [B, 4] shifted and resized by up to ``jitter`` of their size, clipped to the image, and
    dropped (-1) with probability ``dropout``; -1 priors stay -1."""
    size = (prior[:, 2:] - prior[:, :2]).clamp_min(0)
    centre = (prior[:, 2:] + prior[:, :2]) / 2 + jitter * size * (2 * torch.rand(len(prior), 2, generator=generator) - 1)
    size = size * (1 + jitter * (2 * torch.rand(len(prior), 2, generator=generator) - 1))
    moved = torch.cat([centre - size / 2, centre + size / 2], dim=-1).clamp(0, 1)
    keep = (prior[:, 0] >= 0) & (torch.rand(len(prior), generator=generator) >= dropout)
    return torch.where(keep[:, None], moved, prior.new_full((1, 4), -1.0))


def perturbed_description(description: torch.Tensor, jitter: float, dropout: float,
                          generator: torch.Generator) -> torch.Tensor:
    """Descriptions [B, 7] with their colours shifted by up to ``jitter`` and dropped (zeros) with
    probability ``dropout``; empty descriptions stay empty."""
    shift = jitter * (2 * torch.rand(len(description), 6, generator=generator) - 1)
    keep = (description[:, -1] > 0) & (torch.rand(len(description), generator=generator) >= dropout)
    moved = torch.cat([(description[:, :6] + shift).clamp(-0.5, 0.5), description[:, 6:]], -1)
    return moved * keep[:, None]


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    torch.manual_seed(args.seed)

    # the "any humanoid" labels, as a "humanoid" prompt reads; the tracking detector's: the target's own
    labels = "target" if args.prior_box or args.description else "any"
    keys = ["rgb", f"evidence_{labels}", f"box_{labels}", "segment_id"]
    rows, train_manifests = read_rows(args.train, keys)
    rgb, evidence, box = rows["rgb"], rows[keys[1]], rows[keys[2]]
    prior = previous_boxes(box, rows["segment_id"]) if args.prior_box else None
    description = segment_descriptions(rgb, box, rows["segment_id"]) if args.description else None
    rows, val_manifests = read_rows(args.val, keys)
    val_rgb, val_evidence, val_box = rows["rgb"], rows[keys[1]], rows[keys[2]]
    val_prior = previous_boxes(val_box, rows["segment_id"]) if args.prior_box else None
    val_description = segment_descriptions(val_rgb, val_box, rows["segment_id"]) if args.description else None
    image_size = rgb.shape[1]
    if val_rgb.shape[1:] != rgb.shape[1:]:
        raise ValueError(f"train views are {tuple(rgb.shape[1:])} but val views are {tuple(val_rgb.shape[1:])}")
    train_scenes = {m["settings"]["family"] + "/" + m["settings"]["split"] for m in train_manifests}
    print(f"[train_detector] {len(rgb)} train rows ({sorted(train_scenes)}), {len(val_rgb)} val rows, "
          f"{image_size} px", flush=True)

    detector = CNNEvidenceDetector(CNNDetectorConfig(image_size=image_size, prior_box=args.prior_box,
                                                     description=args.description))

    def batch_loss(index, generator):
        images, target_box, prior_box = augment(rgb[index], box[index], generator,
                                                None if prior is None else prior[index])
        if prior_box is not None:
            prior_box = perturbed_prior(prior_box, args.prior_jitter, args.prior_dropout, generator)
        described = None if description is None else perturbed_description(
            description[index], args.description_jitter, args.description_dropout, generator)
        logit, predicted_box = detector.outputs(images, prior_box, described)
        has_box = target_box[:, 0] >= 0
        visibility_loss = F.binary_cross_entropy_with_logits(logit, evidence[index, 0])
        box_loss = F.l1_loss(predicted_box[has_box], target_box[has_box]) if has_box.any() else predicted_box.sum() * 0
        return visibility_loss + args.box_weight * box_loss

    def validate():
        val = {k: round(v, 4) for k, v in evaluate_detector(detector, val_rgb, val_evidence, val_box,
                                                            prior_box=val_prior, description=val_description).items()}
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
    described = ("evidence_target / box_target (the target), the previous row's target box as the prior"
                 if args.prior_box else "evidence_target / box_target (the target), its segment's target description"
                 if args.description else "evidence_any / box_any (any humanoid)")
    detector.save(args.out, extra={"labels": described, "val": history[-1]})
    write_json(args.out / "provenance.json", record)
    print(json.dumps({"val": history[-1], "train_seconds": round(seconds, 1)}, indent=1))
    return record


if __name__ == "__main__":
    main()
