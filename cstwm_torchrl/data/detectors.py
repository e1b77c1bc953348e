"""Target evidence H from the egocentric frame (paper Eq. 1, Sec. 3.2.1, App. A).

A detector reads a batch of views and reports, per image, the top-scoring "humanoid"
box: H_vis (its confidence), H_area (its area over the image area) and the box itself.
Below the box threshold no box is reported: H = (0, 0) and the box is (-1, -1, -1, -1),
as the simulator's labels are (:mod:`cstwm_envs.evidence`). The transition's scalar
input 0.4 H_vis + 0.6 sqrt(H_area) (:func:`evidence_scalar`), the box threshold and the
visibility threshold 0.35 (:func:`is_visible`) are defined once, in
:mod:`cstwm_envs.evidence`, where the labels are made, and re-exported here.

Detectors are TensorDict modules: they read ``rgb`` [*B, H, W, 3] uint8 and write
``evidence`` [*B, 2] = (H_vis, H_area) and ``evidence_box`` [*B, 4] = (x0, y0, x1, y1)
in [0, 1] image coordinates, so a TorchRL policy can put one in front of a planner.
``detect(images)`` is the same reading on a plain [B, H, W, 3] uint8 tensor, and
``read_frame(frame)`` on one numpy frame (for the gymnasium runners).

- :class:`SegmentationEvidence`: the simulator's segmentation reading (exact labels,
  "any humanoid" or "target" semantics), a privileged reference. It reads the label
  keys ``evidence_any`` / ``box_any`` (or ``_target``) that the env copies from its
  segmentation camera, not the frame.
- :class:`CNNEvidenceDetector`: a small CNN trained on logged frames against the
  segmentation labels (``recipes/train_detector.py``), reading RGB only: the default at
  test time, so that nothing privileged is read there. It stands in for the paper's
  GroundingDINO, whose weights cannot be downloaded here.
- :class:`GroundingDinoDetector`: GroundingDINO through transformers, loaded from a
  local directory (prompt "humanoid.", box and text thresholds 0.20, 800x800 input).
- :class:`TrackingEvidenceDetector` (``"learned-track"``, beyond the paper): a CNN that also reads
  the box it reported on the previous view and is trained on the target's own labels, run along an
  episode, so that its reading keeps to the person it followed instead of jumping to the most salient
  humanoid (a distractor). It keeps that box between calls; ``reset()`` starts a new episode.
- :class:`ReidEvidenceDetector` (``"learned-reid"``, beyond the paper): a CNN that also reads a description of
  the target, the colours of its clothes in the episode's first view (:func:`target_description`), and is
  trained on the target's own labels, so that it reports the described person and not the most salient one,
  also when the target comes back after an occlusion. The description is read once per episode, from the
  first observation's ``box_target`` (the target's box in the first view: how a single-object tracker is
  told its target; EVT-Bench names it in words).

Example:
    >>> from cstwm_torchrl.data.detectors import load_detector
    >>> detector = load_detector()  # the shipped CNN
    >>> td = detector(make_env("hall", "val").reset())
    >>> td["evidence"].shape, td["evidence_box"].shape
    (torch.Size([2]), torch.Size([4]))
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from cstwm_envs import TaskConfig
from cstwm_envs.evidence import BOX_THRESHOLD, VISIBILITY_THRESHOLD, evidence_scalar
from cstwm_torchrl.checkpoint import SHIPPED_CHECKPOINTS, CheckpointMixin

__all__ = [
    "BOX_THRESHOLD", "VISIBILITY_THRESHOLD", "CNNDetectorConfig", "CNNEvidenceDetector", "EvidenceDetector",
    "GroundingDinoDetector", "ImageEvidenceDetector", "SegmentationEvidence", "auroc", "evidence_scalar",
    "SHIPPED_TRACK_DETECTOR", "TrackingEvidenceDetector", "box_mask", "DESCRIPTION_FIELDS", "ReidEvidenceDetector",
    "SHIPPED_REID_DETECTOR", "batched_readings", "segment_descriptions", "target_description", "detector_checkpoint", "is_visible",
    "load_detector", "reading_scores", "SHIPPED_DETECTOR", "track_readings", "view_features", "view_input",
]

SHIPPED_DETECTOR = SHIPPED_CHECKPOINTS / "evidence_cnn"
SHIPPED_TRACK_DETECTOR = SHIPPED_CHECKPOINTS / "evidence_cnn_track"  # "learned-track"
SHIPPED_REID_DETECTOR = SHIPPED_CHECKPOINTS / "evidence_cnn_reid"    # "learned-reid"
NO_BOX = (-1.0, -1.0, -1.0, -1.0)


def is_visible(h_vis):
    """The target counts as visible when H_vis >= :data:`VISIBILITY_THRESHOLD` (0.35, paper)."""
    return h_vis >= VISIBILITY_THRESHOLD


def auroc(scores, labels) -> float:
    """Area under the ROC curve of ``scores`` for binary ``labels`` (Mann-Whitney U, ties count 1/2).

    Args:
        scores: [N] real scores (higher = more likely positive).
        labels: [N] bool.

    Returns:
        AUROC in [0, 1]; NaN when one class is absent.

    Example:
        >>> auroc([0.1, 0.4, 0.35, 0.8], [False, False, True, True])
        0.75
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    labels = np.asarray(labels, dtype=bool).reshape(-1)
    if scores.shape != labels.shape:
        raise ValueError(f"scores {scores.shape} and labels {labels.shape} must have the same length")
    positives, negatives = int(labels.sum()), int((~labels).sum())
    if positives == 0 or negatives == 0:
        return float("nan")
    u = stats.mannwhitneyu(scores[labels], scores[~labels], alternative="two-sided", method="asymptotic").statistic
    return float(u / (positives * negatives))


def _reading(h_vis: torch.Tensor, box: torch.Tensor, seen: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(evidence [B, 2], box [B, 4]) in the labels' convention: the box clipped to the image,
    H_area its area, and H = (0, 0), box -1 where no box was reported (``seen`` [B] False)."""
    box = box.clamp(0.0, 1.0)
    area = (box[:, 2] - box[:, 0]).clamp_min(0) * (box[:, 3] - box[:, 1]).clamp_min(0)
    evidence = torch.stack([h_vis, area], dim=-1) * seen[:, None]
    box = torch.where(seen[:, None], box, box.new_tensor(NO_BOX))
    return evidence, box


class EvidenceDetector(TensorDictModuleBase):
    """Base of the detectors: writes ``evidence`` [*B, 2] (H_vis, H_area) and ``evidence_box`` [*B, 4].

    Subclasses set ``in_keys`` and implement :meth:`read` on the flattened batch.
    """

    out_keys = ["evidence", "evidence_box"]

    def read(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """(evidence [*B, 2], box [*B, 4]) for the entries of ``tensordict`` (batch shape *B)."""
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        evidence, box = self.read(tensordict)
        tensordict.set("evidence", evidence)
        tensordict.set("evidence_box", box)
        return tensordict


class SegmentationEvidence(EvidenceDetector):
    """The simulator's segmentation reading (privileged reference; exact labels).

    Reads ``evidence_{semantics}`` [*B, 2] and ``box_{semantics}`` [*B, 4] (made by the env
    from its segmentation camera, :mod:`cstwm_envs.evidence`) and writes them as the
    detector's ``evidence`` / ``evidence_box``.

    Args:
        semantics: ``"any"`` (top box over every humanoid, as a "humanoid" prompt reads;
            the default, as in the task) or ``"target"`` (the target's pixels only).

    Example:
        >>> td = SegmentationEvidence()(make_env("hall", "val").reset())
    """

    def __init__(self, semantics: str = "any"):
        super().__init__()
        if semantics not in ("any", "target"):
            raise ValueError(f"semantics must be 'any' or 'target', got {semantics!r}")
        self.semantics = semantics
        self.in_keys = [f"evidence_{semantics}", f"box_{semantics}"]

    def read(self, tensordict):
        return tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1])


class ImageEvidenceDetector(EvidenceDetector):
    """A detector that reads the view only: ``rgb`` [*B, H, W, 3] uint8 -> evidence, box.

    Subclasses implement :meth:`detect`.
    """

    in_keys = ["rgb"]

    def detect(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Evidence of a batch of views.

        Args:
            images: [B, H, W, 3] uint8 RGB.

        Returns:
            (evidence [B, 2] float32 = (H_vis, H_area), box [B, 4] float32 (x0, y0, x1, y1) in
            [0, 1], -1 where no box passes the box threshold).
        """
        raise NotImplementedError

    @staticmethod
    def check_images(images: torch.Tensor) -> torch.Tensor:
        """``images`` as a [B, H, W, 3] uint8 tensor, or a clear error."""
        images = torch.as_tensor(images)
        if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8 [B, H, W, 3], got {images.dtype} {tuple(images.shape)}")
        return images

    def read(self, tensordict):
        rgb = tensordict.get("rgb")
        if rgb.ndim < 3:
            raise ValueError(f"rgb must be [*B, H, W, 3], got {tuple(rgb.shape)}")
        batch = rgb.shape[:-3]
        evidence, box = self.detect(rgb.reshape(-1, *rgb.shape[-3:]))
        return evidence.reshape(*batch, 2).to(rgb.device), box.reshape(*batch, 4).to(rgb.device)

    def read_frame(self, frame) -> tuple[np.ndarray, np.ndarray]:
        """(evidence [2], box [4]) of one view ([H, W, 3] or [1, H, W, 3] uint8, numpy or torch)."""
        frame = torch.as_tensor(np.asarray(frame.cpu() if isinstance(frame, torch.Tensor) else frame))
        if frame.ndim == 3:
            frame = frame[None]
        if frame.shape[0] != 1:
            raise ValueError(f"read_frame takes one frame, got shape {tuple(frame.shape)}")
        with torch.no_grad():
            evidence, box = self.detect(frame)
        return evidence[0].numpy(), box[0].numpy()


@dataclass
class CNNDetectorConfig:
    """Sizes of :class:`CNNEvidenceDetector`; validated on construction.

    Args:
        image_size: side of the square input views (the data set's; 64 for the ``cpu`` preset).
        channels: output channels of the stride-2 conv stages (each halves the side).
        hidden: width of the fully connected layer before the heads.
    """

    image_size: int = TaskConfig.image_size
    channels: tuple[int, ...] = (32, 64, 96, 128)
    hidden: int = 256
    prior_box: bool = False
    """Also read a prior box (the box reported on the previous view) as a fourth input channel, 1 on the
    pixels inside it: :class:`TrackingEvidenceDetector`'s network."""
    description: bool = False
    """Also read the target's description (:func:`target_description`, [7]) as constant input channels:
    :class:`ReidEvidenceDetector`'s network."""

    def __post_init__(self):
        self.channels = tuple(int(c) for c in self.channels)
        if not self.channels or any(c < 1 for c in self.channels):
            raise ValueError(f"channels must be positive, got {self.channels}")
        if self.image_size < 2 ** len(self.channels) or self.image_size % 2 ** len(self.channels):
            raise ValueError(f"image_size must be a multiple of 2**len(channels) = {2 ** len(self.channels)}, "
                             f"got {self.image_size}")
        if self.hidden < 1:
            raise ValueError(f"hidden must be >= 1, got {self.hidden}")


def view_features(config: CNNDetectorConfig, in_channels: int = 3) -> nn.Sequential:
    """The image encoder of the learned detector (and of the reactive baseline): stride-2 3x3 conv stages
    (GroupNorm, SiLU), then a fully connected layer; [B, in_channels, S, S] (:func:`view_input`, then a
    prior-box mask, :func:`box_mask`) -> [B, hidden]."""
    layers, previous = [], in_channels
    for c in config.channels:
        layers += [nn.Conv2d(previous, c, 3, stride=2, padding=1), nn.GroupNorm(8 if c % 8 == 0 else 1, c), nn.SiLU()]
        previous = c
    side = config.image_size // 2 ** len(config.channels)
    return nn.Sequential(*layers, nn.Flatten(), nn.Linear(previous * side * side, config.hidden), nn.SiLU())


def box_mask(box: torch.Tensor, size: int) -> torch.Tensor:
    """Boxes [B, 4] = (x0, y0, x1, y1) in [0, 1] (-1: none) -> [B, 1, size, size] float, 1 on the pixels whose
    centres lie inside the box, 0 elsewhere and everywhere for no box (rows are y, columns x, as in the views)."""
    if box.ndim != 2 or box.shape[1] != 4:
        raise ValueError(f"box must be [B, 4] = (x0, y0, x1, y1), got {tuple(box.shape)}")
    centres = (torch.arange(size, dtype=torch.float32, device=box.device) + 0.5) / size
    x, y = centres[None, None, :], centres[None, :, None]
    x0, y0, x1, y1 = (box[:, i, None, None] for i in range(4))
    inside = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & (x0 >= 0)
    return inside[:, None].float()


# target_description [*B, 7]: the mean colour (in [-0.5, 0.5], as view_input scales it) of the box's torso band,
# of its legs band, and whether the box was there to describe (0: no description, every entry 0)
DESCRIPTION_FIELDS = ("shirt_r", "shirt_g", "shirt_b", "trousers_r", "trousers_g", "trousers_b", "described")
# the bands, as (x0, y0, x1, y1) fractions of the box: the middle half of its width, so that the background
# beside a walking person's arms and legs stays out, at the torso's and at the legs' height
DESCRIPTION_BANDS = ((0.25, 0.2, 0.75, 0.5), (0.25, 0.55, 0.75, 0.9))
MIN_DESCRIBED_AREA = 0.005  # a box smaller than this fraction of the view (20 pixels at 64 px) describes nothing


def target_description(images: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """The description of the person in ``box`` that :class:`ReidEvidenceDetector` reads: the mean colours of
    their torso and legs (:data:`DESCRIPTION_BANDS`), what a person's clothes look like in this light.

    Args:
        images: [B, S, S, 3] uint8 views.
        box: [B, 4] the person's box (x0, y0, x1, y1) in [0, 1]; -1 (or a box under
            :data:`MIN_DESCRIBED_AREA`) describes nothing.

    Returns:
        [B, 7] float32 (:data:`DESCRIPTION_FIELDS`): the two colours in [-0.5, 0.5] and 1, or zeros where
        nothing is described.
    """
    images = ImageEvidenceDetector.check_images(images)
    if box.shape != (len(images), 4):
        raise ValueError(f"box must be [B={len(images)}, 4] = (x0, y0, x1, y1), got {tuple(box.shape)}")
    box = box.to(torch.float32)
    size = box[:, 2:] - box[:, :2]
    described = (box[:, 0] >= 0) & (size.clamp_min(0).prod(-1) >= MIN_DESCRIBED_AREA)
    pixels = view_input(images, "cpu")  # [B, 3, S, S]
    colours = []
    for band in DESCRIPTION_BANDS:
        corners = torch.cat([box[:, :2] + size * box.new_tensor(band[:2]), box[:, :2] + size * box.new_tensor(band[2:])], -1)
        mask = box_mask(torch.where(described[:, None], corners, box.new_full((1, 4), -1.0)), images.shape[1])
        covered = mask.sum((2, 3))  # [B, 1] pixel centres in the band
        colours.append((pixels * mask).sum((2, 3)) / covered.clamp_min(1))
        described = described & (covered[:, 0] > 0)  # a band that covers no pixel centre describes nothing
    return torch.cat([*colours, described[:, None].float()], -1) * described[:, None]


def segment_descriptions(rgb: torch.Tensor, box: torch.Tensor, segment_id: torch.Tensor) -> torch.Tensor:
    """Per logged row, the description of the target as its segment named it: the description
    (:func:`target_description`) of the first row of the segment whose target box describes someone, zeros
    for a segment with none. Views [N, S, S, 3] uint8, target boxes [N, 4], segment ids [N] (a segment's rows
    together, as :func:`~cstwm_torchrl.data.datasets.read_rows` keeps them) -> [N, 7]."""
    own = torch.cat([target_description(rgb[i:i + 4096], box[i:i + 4096]) for i in range(0, len(rgb), 4096)])
    _, segment = torch.unique_consecutive(segment_id, return_inverse=True)
    described = own[:, -1] > 0
    rows = torch.arange(len(rgb))
    first = torch.full((int(segment.max()) + 1,), len(rgb)).scatter_reduce(0, segment[described], rows[described], "amin")
    return torch.cat([own, own.new_zeros(1, own.shape[1])])[first[segment]]


def view_input(images: torch.Tensor, device: str | torch.device) -> torch.Tensor:
    """uint8 views [B, S, S, 3] -> float [B, 3, S, S] in [-0.5, 0.5] on ``device``, as :func:`view_features` reads."""
    return images.to(device).permute(0, 3, 1, 2).float().div(255.0).sub(0.5)


class CNNEvidenceDetector(CheckpointMixin, ImageEvidenceDetector):
    """A small CNN from the view to H and the box (the learned RGB evidence detector).

    Stride-2 3x3 conv stages (GroupNorm, SiLU), a fully connected layer and two heads: a
    visibility logit (sigmoid -> H_vis, trained against the label's confidence) and the box
    (sigmoid of (x0, y0, x1 - x0, y1 - y0) -> corners; H_area is its area, as for the labels).

    Args:
        config: :class:`CNNDetectorConfig`.

    Example:
        >>> detector = CNNEvidenceDetector(CNNDetectorConfig(image_size=64))
        >>> evidence, box = detector.detect(torch.zeros(8, 64, 64, 3, dtype=torch.uint8))
        >>> evidence.shape, box.shape
        (torch.Size([8, 2]), torch.Size([8, 4]))
    """

    config_class = CNNDetectorConfig

    def __init__(self, config: CNNDetectorConfig = CNNDetectorConfig()):
        super().__init__()
        self.config = config
        self.features = view_features(config, 3 + int(config.prior_box) + len(DESCRIPTION_FIELDS) * config.description)
        self.head = nn.Linear(config.hidden, 5)  # visibility logit, box (x0, y0, width, height) logits

    def outputs(self, images: torch.Tensor, prior_box: torch.Tensor | None = None,
                description: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(visibility logit [B], box [B, 4] corners in [0, 1]) before thresholding (for training).
        ``prior_box`` [B, 4] (-1 rows: none; None: none for all) only for a ``prior_box`` network;
        ``description`` [B, 7] (:func:`target_description`; None: none for all) only for a ``description`` one."""
        images = self.check_images(images)
        s = self.config.image_size
        if images.shape[1:3] != (s, s):
            raise ValueError(f"images must be {s}x{s} (the detector's image_size), got {tuple(images.shape[1:3])}")
        device = self.head.weight.device
        x = view_input(images, device)
        if self.config.prior_box:
            if prior_box is None:
                prior_box = torch.full((len(images), 4), -1.0)
            if prior_box.shape != (len(images), 4):
                raise ValueError(f"prior_box must be [B={len(images)}, 4], got {tuple(prior_box.shape)}")
            x = torch.cat([x, box_mask(prior_box.to(device, torch.float32), s)], dim=1)
        elif prior_box is not None:
            raise ValueError("this detector reads no prior box (CNNDetectorConfig.prior_box is False)")
        if self.config.description:
            if description is None:
                description = torch.zeros(len(images), len(DESCRIPTION_FIELDS))
            if description.shape != (len(images), len(DESCRIPTION_FIELDS)):
                raise ValueError(f"description must be [B={len(images)}, {len(DESCRIPTION_FIELDS)}] "
                                 f"(target_description), got {tuple(description.shape)}")
            x = torch.cat([x, description.to(device, torch.float32)[:, :, None, None].expand(-1, -1, s, s)], dim=1)
        elif description is not None:
            raise ValueError("this detector reads no target description (CNNDetectorConfig.description is False)")
        out = self.head(self.features(x))
        x0y0, size = out[:, 1:3].sigmoid(), out[:, 3:5].sigmoid()
        return out[:, 0], torch.cat([x0y0, x0y0 + size * (1 - x0y0)], dim=-1)

    def detect(self, images, prior_box: torch.Tensor | None = None, description: torch.Tensor | None = None):
        logit, box = self.outputs(images, prior_box, description)
        h_vis = logit.sigmoid()
        return _reading(h_vis, box, h_vis >= BOX_THRESHOLD)


class TrackingEvidenceDetector(ImageEvidenceDetector):
    """A prior-box CNN run along an episode: each observed view is read with the box reported on the
    previous one (none after :meth:`reset`), so the reading keeps to the person it has been following.

    The paper's evidence keeps no target identity (its detector reports the top "humanoid" box, which a
    distractor in view can take); this detector is trained on the target's own labels with the previous
    step's target box as its prior (``recipes/train_detector.py --prior-box``).

    The module call (``rgb`` of one observation, batch () or [1]) and :meth:`read_frame` are the episode's
    readings: each stores its box as the next prior. :meth:`read` and :meth:`detect` read any batch with the
    stored prior and store nothing (a simulator planner's views of its candidates, every step of them read
    with the episode's last box).

    Args:
        network: a :class:`CNNEvidenceDetector` with ``config.prior_box``.

    Example:
        >>> detector = load_detector("learned-track")
        >>> detector.reset()                             # an episode starts: no prior
        >>> td = detector(env.reset())                   # H_0 of the person the robot faces
        >>> td = detector(env.rand_step(td)["next"])     # the next view, read with the box of the last
    """

    def __init__(self, network: CNNEvidenceDetector):
        super().__init__()
        if not network.config.prior_box:
            raise ValueError("TrackingEvidenceDetector needs a prior-box network (CNNDetectorConfig.prior_box)")
        self.network = network
        self.previous_box: torch.Tensor | None = None  # [1, 4], the episode's last reading

    def reset(self) -> None:
        """A new episode: the next view is read without a prior."""
        self.previous_box = None

    def detect(self, images, prior_box: torch.Tensor | None = None):
        images = self.check_images(images)
        if prior_box is None and self.previous_box is not None:
            prior_box = self.previous_box.expand(len(images), 4)
        return self.network.detect(images, prior_box)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        views = tensordict.get("rgb").shape[:-3].numel()
        if views != 1:
            raise ValueError(f"a tracking detector follows one episode: it observes one view at a time, got "
                             f"{views} (use detect() for other batches)")
        tensordict = super().forward(tensordict)
        self.previous_box = tensordict.get("evidence_box").detach().reshape(1, 4).cpu()
        return tensordict

    def read_frame(self, frame) -> tuple[np.ndarray, np.ndarray]:
        evidence, box = super().read_frame(frame)  # one view, read with the stored prior
        self.previous_box = torch.as_tensor(box).reshape(1, 4)
        return evidence, box


class ReidEvidenceDetector(ImageEvidenceDetector):
    """A description CNN that reports the described target (module docstring): each view is read with the
    target's description, taken once per episode from the first observation it is called on.

    The paper's evidence keeps no target identity. This detector is trained on the target's own labels, with
    the description of the target's box in the first view of the same logged segment
    (``recipes/train_detector.py --description``). Its module call reads ``rgb`` and, on the first call after
    :meth:`reset`, ``box_target``: the target's box in that view, the one privileged read of the episode, by
    which the episode names its target (:meth:`describe` sets the description from any view and box).
    :meth:`read`, :meth:`detect` and :meth:`read_frame` read any batch with the stored description.

    Args:
        network: a :class:`CNNEvidenceDetector` with ``config.description``.

    Example:
        >>> detector = load_detector("learned-reid")
        >>> detector.reset()                             # an episode starts: no description yet
        >>> td = detector(env.reset())                   # describes the target in box_target, then reads the view
        >>> td = detector(env.rand_step(td)["next"])     # the next view, read with the same description
    """

    in_keys = ["rgb", "box_target"]

    def __init__(self, network: CNNEvidenceDetector):
        super().__init__()
        if not network.config.description or network.config.prior_box:
            raise ValueError("ReidEvidenceDetector needs a description network without a prior box "
                             "(CNNDetectorConfig.description, not prior_box)")
        self.network = network
        self.description: torch.Tensor | None = None  # [1, 7], the episode's target

    def reset(self) -> None:
        """A new episode: the next module call describes its target."""
        self.description = None

    def describe(self, image: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
        """Take the person in ``box`` [4] of ``image`` [S, S, 3] uint8 for the target; returns the description [7]."""
        image, box = torch.as_tensor(image).reshape(1, *image.shape[-3:]), torch.as_tensor(box).reshape(1, 4)
        self.description = target_description(image, box)
        return self.description[0]

    def detect(self, images, description: torch.Tensor | None = None):
        images = self.check_images(images)
        if description is None:
            if self.description is None:
                raise RuntimeError("no target description: call the detector on the episode's first observation "
                                   "(with box_target) or describe(image, box) first")
            description = self.description.expand(len(images), -1)
        return self.network.detect(images, description=description)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.description is None:
            rgb = tensordict.get("rgb")
            if rgb.shape[:-3].numel() != 1 or "box_target" not in tensordict.keys():
                raise ValueError("a re-identifying detector describes its target from one observation that holds "
                                 f"box_target; got rgb {tuple(rgb.shape)} and keys {sorted(tensordict.keys())}")
            self.describe(rgb.reshape(rgb.shape[-3:]).cpu(), tensordict.get("box_target").reshape(4).cpu())
        return super().forward(tensordict)


class GroundingDinoDetector(ImageEvidenceDetector):
    """GroundingDINO (transformers) with the paper's reading (App. A), from a local directory.

    The processor resizes each view to ``input_size`` x ``input_size`` and tokenises the
    prompt; ``post_process_grounded_object_detection`` keeps boxes whose best prompt-token
    score passes ``box_threshold`` (and tokens past ``text_threshold``); the top-scoring
    box gives H_vis (its score) and H_area (its area over the image, after clipping the box
    to the image).

    Args:
        path: a directory with a ``GroundingDinoForObjectDetection`` checkpoint and its
            processor (``save_pretrained`` layout, e.g. a local copy of
            ``IDEA-Research/grounding-dino-base``). Nothing is downloaded.
        prompt: the text query ("humanoid." as in the paper; GroundingDINO prompts end in ".").
        box_threshold, text_threshold: post-processing thresholds (0.20, paper).
        input_size: side of the model input (800, paper).
        device: where the model runs.

    Example:
        >>> detector = GroundingDinoDetector("/models/grounding-dino-base")
        >>> evidence, box = detector.detect(frames)  # frames: [B, H, W, 3] uint8
    """

    def __init__(self, path: str | os.PathLike, prompt: str = "humanoid.", box_threshold: float = BOX_THRESHOLD,
                 text_threshold: float = 0.20, input_size: int = 800, device: str | torch.device = "cpu"):
        super().__init__()
        from transformers import AutoProcessor, GroundingDinoForObjectDetection

        path = Path(path)
        if not path.is_dir():
            raise FileNotFoundError(f"GroundingDINO checkpoint directory {path} does not exist (nothing is downloaded)")
        for name, value in (("box_threshold", box_threshold), ("text_threshold", text_threshold)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        self.processor = AutoProcessor.from_pretrained(path, local_files_only=True)
        # use_safetensors: a pytorch_model.bin (a pickle) beside it is never read
        self.model = GroundingDinoForObjectDetection.from_pretrained(path, local_files_only=True,
                                                                     use_safetensors=True).to(device).eval()
        self.prompt, self.box_threshold, self.text_threshold = prompt, box_threshold, text_threshold
        self.input_size = int(input_size)

    @torch.no_grad()
    def detect(self, images):
        images = self.check_images(images)
        b, h, w, _ = images.shape
        frames = list(images.cpu().numpy())
        inputs = self.processor(images=frames, text=[self.prompt] * b, return_tensors="pt",
                                size={"height": self.input_size, "width": self.input_size})
        inputs = inputs.to(self.model.device)
        outputs = self.model(**inputs)
        results = self.processor.post_process_grounded_object_detection(
            outputs, inputs["input_ids"], threshold=self.box_threshold, text_threshold=self.text_threshold,
            target_sizes=[(h, w)] * b)
        h_vis, box, seen = torch.zeros(b), torch.tensor([NO_BOX] * b), torch.zeros(b, dtype=torch.bool)
        for i, result in enumerate(results):
            seen[i] = len(result["scores"]) > 0
            if seen[i]:
                top = int(result["scores"].argmax())
                h_vis[i] = result["scores"][top].float().cpu()
                box[i] = result["boxes"][top].float().cpu() / torch.tensor([w, h, w, h], dtype=torch.float32)
        return _reading(h_vis, box, seen)


DETECTOR_NAMES = ("learned", "learned-track", "learned-reid", "segmentation")  # the detectors load_detector knows by name


def load_detector(name_or_path: str | os.PathLike = "learned", device: str | torch.device = "cpu") -> EvidenceDetector:
    """A detector by name: ``"learned"`` (the shipped CNN), ``"learned-track"`` (the shipped prior-box CNN
    as a :class:`TrackingEvidenceDetector`), ``"learned-reid"`` (the shipped description CNN as a
    :class:`ReidEvidenceDetector`), ``"segmentation"`` (privileged reference), a directory saved by
    :meth:`CNNEvidenceDetector.save` (a prior-box one as a :class:`TrackingEvidenceDetector`, a description
    one as a :class:`ReidEvidenceDetector`), or
    ``"grounding-dino:PATH"`` (a local GroundingDINO checkpoint)."""
    name = str(name_or_path)
    if name == "segmentation":
        return SegmentationEvidence("any")
    if name.startswith("grounding-dino:"):
        return GroundingDinoDetector(detector_checkpoint(name), device=device)
    if name not in DETECTOR_NAMES and not Path(name).is_dir():
        raise ValueError(f"unknown detector {name!r}: give one of {DETECTOR_NAMES}, a CNN checkpoint directory "
                         "(CNNEvidenceDetector.save) or 'grounding-dino:PATH'")
    network = CNNEvidenceDetector.load(detector_checkpoint(name), device)
    if network.config.description:
        return ReidEvidenceDetector(network)
    return TrackingEvidenceDetector(network) if network.config.prior_box else network


def detector_checkpoint(name_or_path: str | os.PathLike) -> Path | None:
    """The checkpoint :func:`load_detector` reads for a detector name: the shipped CNN for
    ``"learned"``, ``PATH`` of ``"grounding-dino:PATH"``, the directory itself, or None for the
    privileged ``"segmentation"`` reference (no weights)."""
    name = str(name_or_path)
    if name == "segmentation":
        return None
    if name.startswith("grounding-dino:"):
        return Path(name.split(":", 1)[1])
    return {"learned": SHIPPED_DETECTOR, "learned-track": SHIPPED_TRACK_DETECTOR,
            "learned-reid": SHIPPED_REID_DETECTOR}.get(name, Path(name))


@torch.no_grad()
def evaluate_detector(detector: ImageEvidenceDetector, images: torch.Tensor, evidence: torch.Tensor,
                      box: torch.Tensor, batch_size: int = 512, prior_box: torch.Tensor | None = None,
                      description: torch.Tensor | None = None) -> dict[str, float]:
    """Accuracy of a detector against evidence labels.

    Args:
        detector: an image detector.
        images: [N, H, W, 3] uint8 views.
        evidence: [N, 2] label (H_vis, H_area); box: [N, 4] label box (-1 where none).
        batch_size: views per detector call.
        prior_box: [N, 4] prior boxes for a prior-box network (:attr:`CNNDetectorConfig.prior_box`).
        description: [N, 7] target descriptions for a description network (:attr:`CNNDetectorConfig.description`).

    Returns:
        ``mae_h_vis``, ``mae_sqrt_area``, ``mae_scalar`` (of 0.4 H_vis + 0.6 sqrt(H_area)):
        mean absolute errors over all views; ``auroc_visibility``: AUROC of the predicted
        H_vis for the label's visibility (label H_vis >= 0.35); ``accuracy_visibility``:
        agreement of the two at the threshold; ``centre_error``: mean distance of the box
        centres (image widths) over views where both report a box; ``rows``, ``visible``.
    """
    if images.shape[0] != evidence.shape[0] or evidence.shape[1:] != (2,) or box.shape[1:] != (4,):
        raise ValueError(f"expected images [N, H, W, 3], evidence [N, 2], box [N, 4]; got "
                         f"{tuple(images.shape)}, {tuple(evidence.shape)}, {tuple(box.shape)}")
    if prior_box is not None and prior_box.shape != box.shape:
        raise ValueError(f"prior_box must be [N, 4] like box, got {tuple(prior_box.shape)}")
    readings = batched_readings(detector, images, batch_size, prior_box=prior_box, description=description)
    return reading_scores(*readings, evidence, box)


@torch.no_grad()
def batched_readings(detector: ImageEvidenceDetector, images: torch.Tensor, batch_size: int = 512,
                     **inputs: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """``detector.detect`` over views [N, H, W, 3] in batches of ``batch_size``, with per-view ``inputs``
    ([N, ...] each, e.g. ``prior_box`` or ``description``; None ones are left out) -> (evidence [N, 2], box [N, 4])."""
    given = {k: v for k, v in inputs.items() if v is not None}
    readings = [detector.detect(images[i:i + batch_size], **{k: v[i:i + batch_size] for k, v in given.items()})
                for i in range(0, len(images), batch_size)]
    return torch.cat([r[0] for r in readings]), torch.cat([r[1] for r in readings])


@torch.no_grad()
def track_readings(detector: TrackingEvidenceDetector, images: torch.Tensor,
                   segment_id: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A tracking detector run along logged segments as in closed loop: its track reset at each segment's
    first row, then every view read with its own last box. Views [N, H, W, 3], segment ids [N] ->
    (evidence [N, 2], box [N, 4])."""
    evidence, box = [], []
    for i in range(len(images)):
        if i == 0 or segment_id[i] != segment_id[i - 1]:
            detector.reset()
        e, b = detector.read_frame(images[i])
        evidence.append(torch.as_tensor(e))
        box.append(torch.as_tensor(b))
    detector.reset()
    return torch.stack(evidence), torch.stack(box)


def reading_scores(predicted: torch.Tensor, predicted_box: torch.Tensor, evidence: torch.Tensor,
                   box: torch.Tensor) -> dict[str, float]:
    """The figures of :func:`evaluate_detector` for readings (evidence [N, 2], box [N, 4]) against labels."""
    predicted, predicted_box = predicted.cpu().double(), predicted_box.cpu().double()
    evidence, box = evidence.cpu().double(), box.cpu().double()
    visible = is_visible(evidence[:, 0])
    both = (predicted_box[:, 0] >= 0) & (box[:, 0] >= 0)

    def centre(b):
        return torch.stack([b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]], dim=-1) / 2

    return {
        "rows": int(len(predicted)),
        "visible": int(visible.sum()),
        "mae_h_vis": float((predicted[:, 0] - evidence[:, 0]).abs().mean()),
        "mae_sqrt_area": float((predicted[:, 1].sqrt() - evidence[:, 1].sqrt()).abs().mean()),
        "mae_scalar": float((evidence_scalar(predicted[:, 0], predicted[:, 1])
                             - evidence_scalar(evidence[:, 0], evidence[:, 1])).abs().mean()),
        "auroc_visibility": auroc(predicted[:, 0].numpy(), visible.numpy()),
        "accuracy_visibility": float((is_visible(predicted[:, 0]) == visible).double().mean()),
        "centre_error": float((centre(predicted_box[both]) - centre(box[both])).norm(dim=-1).mean()) if both.any()
        else float("nan"),
    }
