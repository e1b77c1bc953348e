"""The latent codec Z = E(x): diffusers ``AutoencoderKL`` (paper Sec. 3.2.1, App. A).

Two presets of one config (:class:`CodecConfig`):

- ``cpu``: a small ``AutoencoderKL`` trained from scratch on logged frames
  (``recipes/train_vae.py``), 64 px -> 4 x 16 x 16. Its sizes (three blocks of 16, 32, 64
  channels, one ResNet layer each, GroupNorm of 8 groups, no mid-block attention; 0.65M
  parameters) train at about 60 frames/s on 2 CPU cores, against 27 with 32, 64, 64
  channels; its scaling factor is measured on the training frames (1 / std of the
  latents, the latent-diffusion convention) so that the scaled latents have unit variance.
- ``paper``: ``stabilityai/sd-vae-ft-ema``'s configuration, loaded with
  ``from_pretrained`` from a local directory (scaling factor 0.18215, 224 px ->
  4 x 28 x 28). :meth:`LatentCodec.from_pretrained` never downloads.

``encode`` takes uint8 views [B, H, W, 3] and returns *scaled* latents [B, 4, h, w] (the
posterior mean times the scaling factor: deterministic, so a frame always has one
latent); ``decode`` is its inverse to uint8 views.

Example:
    >>> codec = LatentCodec(CodecConfig.preset("cpu"))
    >>> z = codec.encode(torch.zeros(2, 64, 64, 3, dtype=torch.uint8))
    >>> z.shape
    torch.Size([2, 4, 16, 16])
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from torch import nn

from cstwm_envs import TaskConfig
from cstwm_torchrl.checkpoint import SHIPPED_CHECKPOINTS, check_replaceable, load_state
from cstwm_torchrl.files import atomic_directory, load_tensors, read_json, seal, verify, write_json

PRESETS = ("cpu", "paper")
SHIPPED_CODEC = SHIPPED_CHECKPOINTS / "vae_cpu"  # the cpu preset's VAE (recipes/train_vae.py)
CODEC_FILES = ("config.json", "diffusion_pytorch_model.safetensors", "codec.json")  # a saved codec's directory
# the AutoencoderKL config fields a CodecConfig decides (LatentCodec.load checks both files agree on them)
AUTOENCODER_FIELDS = ("block_out_channels", "layers_per_block", "latent_channels", "norm_num_groups", "sample_size",
                      "scaling_factor", "mid_block_add_attention")


def _as_tuple(value):
    return tuple(value) if isinstance(value, (list, tuple)) else value


@dataclass
class CodecConfig:
    """Sizes of the latent codec; validated on construction.

    Args:
        image_size: side of the square views.
        block_out_channels: channels of the encoder blocks (each block after the first halves the side).
        layers_per_block: ResNet layers per block.
        latent_channels: channels of Z.
        norm_num_groups: GroupNorm groups (must divide every block's channels).
        mid_block_attention: self-attention in the mid block (as in Stable Diffusion's VAE).
        scaling_factor: Z = scaling_factor * posterior mean.
    """

    image_size: int = TaskConfig.image_size
    block_out_channels: tuple[int, ...] = (16, 32, 64)
    layers_per_block: int = 1
    latent_channels: int = 4
    norm_num_groups: int = 8
    mid_block_attention: bool = False
    scaling_factor: float = 1.0

    def __post_init__(self):
        self.block_out_channels = tuple(int(c) for c in self.block_out_channels)
        if any(c % self.norm_num_groups for c in self.block_out_channels):
            raise ValueError(f"norm_num_groups={self.norm_num_groups} must divide every block's channels "
                             f"{self.block_out_channels}")
        if self.image_size % self.downsample:
            raise ValueError(f"image_size must be a multiple of {self.downsample}, got {self.image_size}")
        if self.scaling_factor <= 0:
            raise ValueError(f"scaling_factor must be > 0, got {self.scaling_factor}")

    @property
    def downsample(self) -> int:
        return 2 ** (len(self.block_out_channels) - 1)

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """(C, h, w) of Z."""
        side = self.image_size // self.downsample
        return (self.latent_channels, side, side)

    @classmethod
    def preset(cls, name: str) -> "CodecConfig":
        """``cpu`` (64 px -> 4x16x16, trained here) or ``paper`` (sd-vae-ft-ema at 224 px -> 4x28x28)."""
        if name == "cpu":
            return cls()
        if name == "paper":
            return cls(image_size=224, block_out_channels=(128, 256, 512, 512), layers_per_block=2,
                       norm_num_groups=32, mid_block_attention=True, scaling_factor=0.18215)
        raise ValueError(f"codec preset must be one of {PRESETS}, got {name!r}")


def codec_fingerprint(path: str | os.PathLike) -> str:
    """A digest of a saved codec directory (:meth:`LatentCodec.save`: config, codec.json and weights),
    recorded beside precomputed latents so that they are re-encoded only when the codec changed."""
    digest = hashlib.sha256()
    for file in sorted(p for p in Path(path).iterdir() if p.suffix in (".json", ".safetensors")):
        if file.name != "provenance.json":  # describes how it was trained, not what it computes
            digest.update(file.name.encode())
            digest.update(file.read_bytes())
    return digest.hexdigest()[:16]


class LatentCodec(nn.Module):
    """uint8 views <-> scaled latents through a diffusers ``AutoencoderKL``.

    Args:
        config: :class:`CodecConfig`.
        vae: an existing ``AutoencoderKL`` (e.g. loaded weights) matching ``config``;
            None builds a randomly initialised one.
    """

    def __init__(self, config: CodecConfig = CodecConfig(), vae=None):
        super().__init__()
        from diffusers import AutoencoderKL

        self.config = config
        n = len(config.block_out_channels)
        self.vae = vae if vae is not None else AutoencoderKL(
            in_channels=3, out_channels=3, down_block_types=("DownEncoderBlock2D",) * n,
            up_block_types=("UpDecoderBlock2D",) * n, block_out_channels=config.block_out_channels,
            layers_per_block=config.layers_per_block, latent_channels=config.latent_channels,
            norm_num_groups=config.norm_num_groups, sample_size=config.image_size,
            scaling_factor=config.scaling_factor, mid_block_add_attention=config.mid_block_attention)

    def to_pixels(self, images: torch.Tensor) -> torch.Tensor:
        images = torch.as_tensor(images)
        s = self.config.image_size
        if images.dtype != torch.uint8 or images.ndim != 4 or tuple(images.shape[1:]) != (s, s, 3):
            raise ValueError(f"images must be uint8 [B, {s}, {s}, 3], got {images.dtype} {tuple(images.shape)}")
        device = next(self.vae.parameters()).device
        return images.to(device).permute(0, 3, 1, 2).float().div(127.5).sub(1.0)

    def posterior(self, images: torch.Tensor):
        """The encoder's diagonal Gaussian over the *unscaled* latent (for training)."""
        return self.vae.encode(self.to_pixels(images)).latent_dist

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Scaled latents Z [B, C, h, w] of uint8 views [B, H, W, 3] (posterior mean)."""
        return self.posterior(images).mean * self.config.scaling_factor

    def decode_pixels(self, latents: torch.Tensor) -> torch.Tensor:
        """Views in [-1, 1], [B, 3, H, W], from scaled latents [B, C, h, w] (differentiable)."""
        if latents.ndim != 4 or tuple(latents.shape[1:]) != self.config.latent_shape:
            raise ValueError(f"latents must be [B, {', '.join(map(str, self.config.latent_shape))}], "
                             f"got {tuple(latents.shape)}")
        return self.vae.decode(latents / self.config.scaling_factor).sample

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """uint8 views [B, H, W, 3] from scaled latents [B, C, h, w]."""
        pixels = self.decode_pixels(latents)
        return pixels.add(1).mul(127.5).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)

    def with_scaling_factor(self, scaling_factor: float) -> "LatentCodec":
        """This codec with another scaling factor (same weights)."""
        self.config = replace(self.config, scaling_factor=float(scaling_factor))
        self.vae.register_to_config(scaling_factor=float(scaling_factor))
        return self

    def save(self, path: str | os.PathLike, extra: dict | None = None) -> None:
        """``save_pretrained`` layout (``config.json`` + ``diffusion_pytorch_model.safetensors``) plus
        ``codec.json`` (the :class:`CodecConfig` and ``extra``), written whole and sealed like every
        checkpoint (:func:`~cstwm_torchrl.checkpoint.save_checkpoint`)."""
        path = Path(path)
        check_replaceable(path, CODEC_FILES)
        with atomic_directory(path) as tmp:
            self.vae.save_pretrained(tmp, safe_serialization=True)
            write_json(tmp / "codec.json", {"config": asdict(self.config), "extra": extra or {}})
            seal(tmp)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> "LatentCodec":
        """A codec written by :meth:`save`, verified against its digests (safetensors and JSON; nothing
        is unpickled or downloaded).

        Raises:
            FileNotFoundError: a file is missing. ValueError: a file is damaged, or ``codec.json``, the
                VAE's ``config.json`` and its weights disagree.
        """
        from diffusers import AutoencoderKL

        path = Path(path)
        if not (path / "codec.json").is_file():
            raise FileNotFoundError(f"{path} has no codec.json (write it with LatentCodec.save)")
        verify(path)
        try:
            config = CodecConfig(**read_json(path / "codec.json")["config"])
        except (KeyError, TypeError) as error:
            raise ValueError(f"{path / 'codec.json'} does not describe a CodecConfig ({error})") from None
        vae_config = read_json(path / "config.json")
        expected = cls(config).vae.config
        differ = [k for k in AUTOENCODER_FIELDS
                  if _as_tuple(vae_config.get(k)) != _as_tuple(expected[k])]
        if differ:
            raise ValueError(f"{path}: codec.json and the VAE's config.json disagree on "
                             + ", ".join(f"{k} ({expected[k]} vs {vae_config.get(k)})" for k in differ))
        vae = AutoencoderKL.from_config(vae_config)
        load_state(vae, load_tensors(path / "diffusion_pytorch_model.safetensors"), path)
        return cls(config, vae).to(device).eval()

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, image_size: int = 224, device: str | torch.device = "cpu"
                        ) -> "LatentCodec":
        """The ``paper`` codec: an ``AutoencoderKL`` checkpoint (e.g. a local copy of
        ``stabilityai/sd-vae-ft-ema``) read from ``path``; never downloads."""
        from diffusers import AutoencoderKL

        path = Path(path)
        if not path.is_dir():
            raise FileNotFoundError(f"AutoencoderKL directory {path} does not exist (nothing is downloaded)")
        vae = AutoencoderKL.from_pretrained(path, local_files_only=True, use_safetensors=True)  # never a pickle
        c = vae.config
        config = CodecConfig(image_size=image_size, block_out_channels=tuple(c.block_out_channels),
                             layers_per_block=c.layers_per_block, latent_channels=c.latent_channels,
                             norm_num_groups=c.norm_num_groups,
                             mid_block_attention=bool(getattr(c, "mid_block_add_attention", True)),
                             scaling_factor=float(c.scaling_factor))
        return cls(config, vae).to(device).eval()
