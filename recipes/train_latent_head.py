"""Train the separately trained latent evidence head (the paper's App. D baseline of tab:evidence_readout).

Usage (from the repository root; data sets with precomputed latents, ``make latents``):

    OMP_NUM_THREADS=1 python recipes/train_latent_head.py --latents vae_cpu \
        --train data/apartment/train data/hall/train --val data/apartment/val data/hall/val --out runs/latent_head

The head (:class:`cstwm_torchrl.world_model.latent_head.LatentEvidenceHead`) reads the encoder latent of a
logged frame and learns the label the world model's evidence head learns (``evidence_any``, as
(H_vis, sqrt(H_area)), :func:`cstwm_torchrl.world_model.diffusion.head_target`), with binary cross-entropy
on both soft targets. Augmentation as in App. D: additive latent noise, a 3x3 blur, shifts of one
latent pixel and horizontal flips. The epoch with the lowest val loss is kept. Writes
``OUT/model.safetensors``, ``OUT/config.json`` and ``OUT/provenance.json`` (command, data
manifests, seed, code version, training time, val AUROC and MAE), and prints the val figures.
``recipes/diagnose.py --latent-head OUT`` then reads imagined latents with it.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F
import tyro

from cstwm_torchrl.data.datasets import provenance, read_rows
from cstwm_torchrl.data.detectors import auroc, is_visible
from cstwm_torchrl.files import write_json
from cstwm_torchrl.training import TrainingConfig, fit
from cstwm_torchrl.world_model.diffusion import head_target
from cstwm_torchrl.world_model.latent_head import LatentEvidenceHead, LatentHeadConfig


@dataclass(kw_only=True)
class Args(TrainingConfig):
    """The latent evidence head (recipes/train_latent_head.py); the other training options are
    :class:`~cstwm_torchrl.training.TrainingConfig`'s."""

    epochs: int = 10
    latents: str = "vae_cpu"
    """The precomputed latents' name in the data sets (recipes/encode_latents.py)."""


def augment(latent: torch.Tensor, generator: torch.Generator, noise: float = 0.1) -> torch.Tensor:
    """Latents [B, C, h, w]: additive Gaussian noise (std ``noise``), a 3x3 blur (p 0.3), a shift of
    one pixel in h and w (p 0.5 each, wrapping) and a horizontal flip (p 0.5); labels are unchanged
    (visibility and apparent size do not depend on any of them)."""
    b = len(latent)

    def chosen(p):
        return (torch.rand(b, generator=generator) < p)[:, None, None, None]

    out = latent + noise * torch.randn(latent.shape, generator=generator)
    out = torch.where(chosen(0.3), F.avg_pool2d(out, 3, stride=1, padding=1, count_include_pad=False), out)
    for dim in (2, 3):
        step = int(torch.randint(0, 2, (1,), generator=generator)) * 2 - 1
        out = torch.where(chosen(0.5), out.roll(step, dims=dim), out)
    return torch.where(chosen(0.5), out.flip(3), out)


@torch.no_grad()
def evaluate(head: LatentEvidenceHead, latent: torch.Tensor, target: torch.Tensor, batch_size: int = 1024) -> dict:
    """Val figures: loss, visibility AUROC (labels H_vis >= 0.35) and the MAE of (H_vis, sqrt(H_area))."""
    logits = torch.cat([head.logits(latent[i:i + batch_size]) for i in range(0, len(latent), batch_size)])
    reading = logits.sigmoid()
    return {"loss": float(F.binary_cross_entropy_with_logits(logits, target)),
            "auroc_visibility": float(auroc(reading[:, 0].numpy(), is_visible(target[:, 0]).numpy())),
            "mae_h_vis": float((reading[:, 0] - target[:, 0]).abs().mean()),
            "mae_sqrt_area": float((reading[:, 1] - target[:, 1]).abs().mean())}


def train(latent: torch.Tensor, target: torch.Tensor, val_latent: torch.Tensor, val_target: torch.Tensor,
          config: LatentHeadConfig, epochs: int, batch_size: int, lr: float, seed: int, progress: bool = True
          ) -> tuple[LatentEvidenceHead, list[dict]]:
    """Fit a head to latents [N, C, h, w] and head targets [N, 2] = (H_vis, sqrt(H_area)) in [0, 1].

    Returns:
        (the head in eval mode with the weights of the epoch of lowest val loss, the val figures per epoch).
    """
    for name, t in (("target", target), ("val_target", val_target)):
        if t.ndim != 2 or t.shape[1] != 2 or t.min() < 0 or t.max() > 1:
            raise ValueError(f"{name} must be [N, 2] = (H_vis, sqrt(H_area)) in [0, 1], got {tuple(t.shape)}")
    torch.manual_seed(seed)
    head = LatentEvidenceHead(config)

    def batch_loss(index, generator):
        return F.binary_cross_entropy_with_logits(head.logits(augment(latent[index], generator)), target[index])

    def validate():
        val = evaluate(head, val_latent, val_target)
        return val["loss"], val

    def describe(val):
        return (f"val loss {val['loss']:.4f}, AUROC {val['auroc_visibility']:.3f}, MAE H_vis {val['mae_h_vis']:.3f}, "
                f"sqrt-area {val['mae_sqrt_area']:.3f}")

    history = fit(head, len(latent), batch_loss, validate, epochs, batch_size, lr, seed, "latent head",
                  progress=progress, describe=describe)
    return head.eval(), history


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)

    rows, train_manifests = read_rows(args.train, ["evidence_any"], latents=args.latents)
    val_rows, val_manifests = read_rows(args.val, ["evidence_any"], latents=args.latents)
    latent, val_latent = rows["latent"].float(), val_rows["latent"].float()
    c, s = latent.shape[1], latent.shape[2]
    print(f"[train_latent_head] {len(latent)} train rows, {len(val_latent)} val rows, latents {tuple(latent.shape[1:])}",
          flush=True)
    config = LatentHeadConfig(latent_channels=c, latent_size=s)
    start = time.time()
    head, history = train(latent, head_target(rows["evidence_any"]), val_latent,
                          head_target(val_rows["evidence_any"]), config, args.epochs, args.batch_size,
                          args.lr, args.seed)
    seconds = time.time() - start
    val = min(history, key=lambda h: h["loss"])
    record = provenance("recipes/train_latent_head.py", argv, args, seed=args.seed, train_seconds=round(seconds, 1),
                        train_data=train_manifests, val_data=val_manifests, train_rows=len(latent),
                        best_epoch=val["epoch"], val=val, history=history)
    head.save(args.out, extra={"labels": "evidence_any as (H_vis, sqrt(H_area))", "latents": args.latents,
                               "val": val})
    write_json(args.out / "provenance.json", record)
    print(json.dumps({"val": val, "train_seconds": round(seconds, 1)}, indent=1))
    return record


if __name__ == "__main__":
    main()
