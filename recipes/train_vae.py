"""Train the ``cpu`` latent codec (a small diffusers ``AutoencoderKL``) on logged frames.

Usage (from the repository root; data sets from ``recipes/collect.py``):

    python recipes/train_vae.py --train data/apartment/train data/hall/train \
        --val data/apartment/val data/hall/val --out checkpoints/vae_cpu

Loss: mean squared pixel error of the reconstruction from a posterior sample plus
``--kl-weight`` times the KL to N(0, I) per latent element (small: the latent only has to
stay bounded; the scaling factor fixes its scale). After training, the scaling factor is set to
1 / std of the posterior means over up to 2048 training frames, so the scaled latents
that the transition models see have unit variance. Writes the diffusers
``save_pretrained`` layout plus ``codec.json`` and ``provenance.json`` (command, data,
seed, code version, time, val reconstruction error: MSE and PSNR of the decoded
posterior mean, on val scenes).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from diffusers.optimization import get_cosine_schedule_with_warmup
from tqdm import tqdm

from cstwm_torchrl.data.datasets import provenance, read_rows
from cstwm_torchrl.files import write_json
from cstwm_torchrl.options import check_options
from cstwm_torchrl.world_model.codec import CodecConfig, LatentCodec


@dataclass(kw_only=True)
class Args:
    """The cpu latent codec (recipes/train_vae.py): AdamW under a cosine schedule with warm-up, for a number
    of steps (not epochs, so not :class:`~cstwm_torchrl.training.TrainingConfig`)."""

    train: list[Path]
    """Training data set directories."""
    val: list[Path]
    """Validation data set directories."""
    steps: int = 2000
    """Optimiser steps."""
    batch_size: int = 32
    """Frames per step."""
    lr: float = 1e-3
    """The schedule's peak learning rate."""
    kl_weight: float = 1e-5
    """Weight of the KL term, per latent element."""
    val_every: int = 500
    """Steps between val reconstruction errors (and after the last step)."""
    seed: int = 0
    """Initialisation, batch sampling and flips."""
    out: Path
    """The codec directory."""

    def __post_init__(self):
        check_options(self, at_least_one=("steps", "batch_size", "val_every"), positive=("lr",),
                      non_empty=("train", "val"), seeds=("seed",))


@torch.no_grad()
def reconstruction_error(codec: LatentCodec, frames: torch.Tensor, batch_size: int = 256) -> dict[str, float]:
    """MSE (pixels in [0, 1]) and PSNR (dB) of decode(encode(x)) over ``frames`` [N, S, S, 3] uint8."""
    squared = 0.0
    for i in range(0, len(frames), batch_size):
        x = frames[i:i + batch_size]
        y = codec.decode_pixels(codec.encode(x)).add(1).div(2).clamp(0, 1)
        squared += float((y - x.permute(0, 3, 1, 2).float().div(255)).pow(2).mean(dim=(1, 2, 3)).sum())
    mse = squared / len(frames)
    return {"mse": mse, "psnr": 10 * math.log10(1.0 / mse), "rows": int(len(frames))}


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    torch.manual_seed(args.seed)
    generator = torch.Generator().manual_seed(args.seed)

    rows, train_sources = read_rows(args.train, ["rgb"])
    frames = rows["rgb"]
    rows, val_sources = read_rows(args.val, ["rgb"])
    val_frames = rows["rgb"]
    codec = LatentCodec(CodecConfig(image_size=frames.shape[1]))
    print(f"[train_vae] {len(frames)} train frames, {len(val_frames)} val frames, "
          f"{sum(q.numel() for q in codec.parameters()) / 1e6:.2f}M parameters, latent {codec.config.latent_shape}",
          flush=True)
    optimizer = torch.optim.AdamW(codec.parameters(), lr=args.lr, weight_decay=0.0)
    schedule = get_cosine_schedule_with_warmup(optimizer, num_warmup_steps=min(100, args.steps // 10),
                                               num_training_steps=args.steps)
    start, history = time.time(), []
    bar = tqdm(range(args.steps), desc="vae", unit="step")
    for step in bar:
        codec.train()
        x = frames[torch.randint(len(frames), (args.batch_size,), generator=generator)]
        flip = torch.rand(args.batch_size, generator=generator) < 0.5
        x = torch.where(flip[:, None, None, None], x.flip(2), x)
        posterior = codec.posterior(x)
        reconstruction = codec.vae.decode(posterior.sample(generator=None)).sample
        mse = (reconstruction - codec.to_pixels(x)).pow(2).mean()
        kl = posterior.kl().mean() / math.prod(codec.config.latent_shape)
        loss = mse + args.kl_weight * kl
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        bar.set_postfix(mse=f"{mse.item():.4f}", kl=f"{kl.item():.2f}")
        if (step + 1) % args.val_every == 0 or step + 1 == args.steps:
            codec.eval()
            val = reconstruction_error(codec, val_frames)
            history.append({"step": step + 1, **val})
            bar.write(f"step {step + 1}: val MSE {val['mse']:.5f}, PSNR {val['psnr']:.2f} dB")
    bar.close()

    with torch.no_grad():
        codec.eval()
        sample = frames[torch.randperm(len(frames), generator=generator)[:2048]]
        means = torch.cat([codec.posterior(sample[i:i + 256]).mean for i in range(0, len(sample), 256)])
        codec.with_scaling_factor(1.0 / float(means.std()))
    seconds = time.time() - start
    record = provenance("recipes/train_vae.py", argv, args, seed=args.seed, train_seconds=round(seconds, 1),
                        train_data=train_sources, val_data=val_sources, train_rows=len(frames),
                        scaling_factor=codec.config.scaling_factor, val=history[-1], history=history)
    codec.save(args.out, extra={"val": history[-1]})
    write_json(args.out / "provenance.json", record)
    print(json.dumps({"val": history[-1], "scaling_factor": codec.config.scaling_factor,
                      "train_seconds": round(seconds, 1)}, indent=1))
    return record


if __name__ == "__main__":
    main()
