"""Heads trained on their own on VAE latents: the latent evidence head (the paper's App. D baseline) and
the clearance head (beyond the paper).

The world model's own evidence head is trained jointly with the transition, so its loss
also shapes the dynamics. The paper's tab:evidence_readout compares it with a head trained
on its own on encoder latents of the training frames, with the same labels, then applied
to the imagined latents: :class:`LatentEvidenceHead` (a three-stage convolutional network,
global average pooling and a two-layer MLP), trained by ``recipes/train_latent_head.py``
and read by :func:`cstwm_torchrl.diagnostics.measures.evidence_readout` (``latent_head=``).

It reads ``latent`` [B, C, h, w] (scaled VAE latents, :class:`~cstwm_torchrl.world_model.codec.LatentCodec`)
and returns a reading in the evidence head's format [B, 2] = (H_vis, sqrt(H_area))
(:func:`~cstwm_torchrl.world_model.diffusion.head_target`), both in [0, 1].

:class:`LatentClearanceHead` has the same network and reads the two values of the tracking objective's
extra terms (:mod:`cstwm_torchrl.planning.objective`) that no map or depth sensor gives at test time:
[B, 2] = (c, u), the robot disc's clearance c in metres (its signed distance to the nearest obstacle or
person, :meth:`cstwm_envs.world.PlanarWorld.clearance`) and the target box's horizontal offset u in
[-1, 1] (:func:`~cstwm_torchrl.planning.objective.box_offset`). Its labels come from the scene geometry
and the detector's labels at training time only (``recipes/train_clearance_head.py``); a planner reads it
on the imagined latents (:class:`~cstwm_torchrl.planning.world_model_env.LatentClearance`).

Example:
    >>> head = LatentEvidenceHead(LatentHeadConfig(latent_channels=4, latent_size=16))
    >>> head(torch.zeros(8, 4, 16, 16)).shape
    torch.Size([8, 2])
    >>> LatentClearanceHead()(torch.zeros(8, 4, 16, 16)).shape     # (clearance m, target offset)
    torch.Size([8, 2])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from cstwm_torchrl.checkpoint import SHIPPED_CHECKPOINTS, CheckpointMixin

# the head on the shipped cpu VAE's latents (`make latent-head`); provenance.json beside it
SHIPPED_LATENT_HEAD = SHIPPED_CHECKPOINTS / "latent_head_cpu"


@dataclass
class LatentHeadConfig:
    """Sizes of :class:`LatentEvidenceHead`; validated on construction.

    Args:
        latent_channels, latent_size: the latents' C and side h = w (the codec's; 4 and 16 at ``cpu``).
        channels: output channels of the conv stages (paper: 64/128/256); the first keeps the
            side, each later one halves it.
        hidden: width of the MLP's hidden layer.
    """

    latent_channels: int = 4
    latent_size: int = 16
    channels: tuple[int, ...] = (64, 128, 256)
    hidden: int = 128

    def __post_init__(self):
        self.channels = tuple(int(c) for c in self.channels)
        if not self.channels or any(c < 1 for c in self.channels):
            raise ValueError(f"channels must be positive, got {self.channels}")
        if self.latent_channels < 1 or self.hidden < 1:
            raise ValueError(f"latent_channels and hidden must be >= 1, got {self.latent_channels}, {self.hidden}")
        if self.latent_size < 2 ** (len(self.channels) - 1):
            raise ValueError(f"latent_size must be >= {2 ** (len(self.channels) - 1)} for {len(self.channels)} "
                             f"stages, got {self.latent_size}")

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """(C, h, w) of the latents it reads."""
        return (self.latent_channels, self.latent_size, self.latent_size)


class LatentEvidenceHead(CheckpointMixin, nn.Module):
    """(H_vis, sqrt(H_area)) [B, 2] from latents [B, C, h, w]; see the module docstring.

    Args:
        config: :class:`LatentHeadConfig`.
    """

    config_class = LatentHeadConfig
    outputs = 2

    def __init__(self, config: LatentHeadConfig = LatentHeadConfig()):
        super().__init__()
        self.config = config
        layers, previous = [], config.latent_channels
        for i, c in enumerate(config.channels):
            layers += [nn.Conv2d(previous, c, 3, stride=1 if i == 0 else 2, padding=1),
                       nn.GroupNorm(8 if c % 8 == 0 else 1, c), nn.SiLU()]
            previous = c
        self.features = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.mlp = nn.Sequential(nn.Linear(previous, config.hidden), nn.SiLU(), nn.Linear(config.hidden, self.outputs))

    def logits(self, latent: torch.Tensor) -> torch.Tensor:
        """The raw outputs [B, 2] before the output map (for training)."""
        c, s = self.config.latent_channels, self.config.latent_size
        if latent.ndim != 4 or tuple(latent.shape[1:]) != (c, s, s):
            raise ValueError(f"latent must be [B, {c}, {s}, {s}], got {tuple(latent.shape)}")
        if not latent.is_floating_point():
            raise ValueError(f"latent must be floating point, got {latent.dtype}")
        return self.mlp(self.features(latent.to(self.mlp[0].weight.device, torch.float32)))

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        return self.logits(latent).sigmoid()


# the clearance head on the shipped cpu VAE's latents (`make clearance-head`); provenance.json beside it
SHIPPED_CLEARANCE_HEAD = SHIPPED_CHECKPOINTS / "clearance_head_cpu"


class LatentClearanceHead(LatentEvidenceHead):
    """(clearance c in metres, target offset u in [-1, 1]) [B, 2] from latents [B, C, h, w]: the network of
    :class:`LatentEvidenceHead`, its outputs mapped by identity (c) and tanh (u); see the module docstring.

    Args:
        config: :class:`LatentHeadConfig`.
    """

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        raw = self.logits(latent)
        return torch.stack([raw[:, 0], raw[:, 1].tanh()], 1)


# the free-space head on the shipped cpu VAE's latents (`make free-space-head`); provenance.json beside it
SHIPPED_FREE_SPACE_HEAD = SHIPPED_CHECKPOINTS / "free_space_head_cpu"
SHIPPED_PEOPLE_SPACE_HEAD = SHIPPED_CHECKPOINTS / "people_space_head_cpu"
# what a FreeSpaceHead reads along its columns: the label it learns (cstwm_torchrl.data.datasets)
FREE_SPACE_LABELS = {"free_space": "the first static obstacle", "people_space": "the first person"}
FREE_SPACE_RAYS = 8       # image columns of the free-space label and head (the latent's 16, two each at cpu)
FREE_SPACE_RANGE = 2.0    # m: their cap (the memory keeps nearer obstacles only)


@dataclass
class FreeSpaceHeadConfig(LatentHeadConfig):
    """Sizes of :class:`FreeSpaceHead`: :class:`LatentHeadConfig`'s, and

    Args:
        rays: image columns it reads the free space of (its labels', ``labels/LABEL.json``).
        max_range: the labels' cap, metres (> 0): the largest distance it reads.
        label: what it reads the distance to (:data:`FREE_SPACE_LABELS`): ``"free_space"``, the first static
            obstacle (:func:`~cstwm_torchrl.data.datasets.free_space`), or ``"people_space"``, the first
            person (:func:`~cstwm_torchrl.data.datasets.people_space`).
    """

    rays: int = FREE_SPACE_RAYS
    max_range: float = FREE_SPACE_RANGE
    label: str = "free_space"

    def __post_init__(self):
        super().__post_init__()
        if not (isinstance(self.rays, int) and self.rays >= 1) or not self.max_range > 0:
            raise ValueError(f"rays must be a positive int and max_range > 0, got {self.rays!r} and {self.max_range!r}")
        if self.label not in FREE_SPACE_LABELS:
            raise ValueError(f"label must be one of {sorted(FREE_SPACE_LABELS)}, got {self.label!r}")


class FreeSpaceHead(LatentEvidenceHead):
    """The free space in view (beyond the paper): latents [B, C, h, w] -> [B, rays], the distance (m, in
    [0, max_range]) from the robot's centre to the first obstacle along the bearing of each of ``rays``
    image columns, left to right (:func:`~cstwm_torchrl.data.datasets.free_space`, whose geometric labels
    it learns, ``recipes/train_free_space_head.py``); with ``config.label="people_space"``, to the first
    person (:func:`~cstwm_torchrl.data.datasets.people_space`). The network of :class:`LatentEvidenceHead`, but its
    features are pooled over the image's height only, so that each column keeps its place; a sigmoid
    scaled to ``max_range``. :class:`~cstwm_torchrl.planning.belief.SeenObstacleMemory` turns its readings
    of the real views into remembered obstacle points.

    Args:
        config: :class:`FreeSpaceHeadConfig`.

    Example:
        >>> FreeSpaceHead(FreeSpaceHeadConfig(rays=8))(torch.zeros(2, 4, 16, 16)).shape
        torch.Size([2, 8])
    """

    config_class = FreeSpaceHeadConfig

    def __init__(self, config: FreeSpaceHeadConfig = FreeSpaceHeadConfig()):
        super().__init__(config)
        columns = config.latent_size // 2 ** (len(config.channels) - 1)
        self.features[-2] = nn.AdaptiveAvgPool2d((1, columns))  # pool the height, keep the columns
        self.mlp[0] = nn.Linear(config.channels[-1] * columns, config.hidden)

    @property
    def outputs(self) -> int:
        return self.config.rays

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        return self.logits(latent).sigmoid() * self.config.max_range

