"""Train the free-space head: the distance to the first obstacle along each image column, from a VAE latent
(beyond the paper).

Usage (from the repository root; data sets with precomputed latents, ``recipes/encode_latents.py``, and the
``free_space`` label, ``cstwm free-space-labels DIR``; ``make free-space-head`` runs both):

    OMP_NUM_THREADS=1 python recipes/train_free_space_head.py --latents vae_cpu \
        --train data/wm/hall_walls/train data/wm/hall_standard/train \
        --val data/wm/hall_walls/val data/wm/hall_standard/val --out cstwm_torchrl/checkpoints/free_space_head_cpu

The head (:class:`~cstwm_torchrl.world_model.latent_head.FreeSpaceHead`) reads the encoder latent of a logged
frame and learns, for each of the label's R image columns (left to right), the distance d (m) from the robot's
centre to the first static obstacle along the column's bearing, capped at the label's range
(:func:`~cstwm_torchrl.data.datasets.free_space`: the scene geometry at training time only). Huber loss.
Augmentation: additive latent noise, a 3x3 blur, and horizontal flips (which reverse the columns). The epoch
with the lowest val loss is kept. Val figures, on the real latents of the val frames: the MAE over all columns,
over the columns whose label is within ``NEAR`` m (the obstacles the planner must keep clear of), and the AUROC
of "an obstacle within ``NEAR`` m in this column" scored by -d. Writes ``OUT/model.safetensors``,
``OUT/config.json`` and ``OUT/provenance.json`` (command, data, seed, code version, time, val figures) and
prints the val figures. The planner's :class:`~cstwm_torchrl.planning.belief.SeenObstacleMemory` reads it on the
real views (an objective with ``seen_weight`` > 0).

``--label people_space`` trains the people-space head instead: per column the distance to the first person
(:func:`~cstwm_torchrl.data.datasets.people_space`, the label of ``cstwm people-space-labels DIR``; ``make
people-space-head`` runs both), which the same memory reads for an objective with ``people_memory`` > 0.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
import tyro

from cstwm_torchrl.data.datasets import ADDED_LABELS, provenance, read_rows
from cstwm_torchrl.data.detectors import auroc
from cstwm_torchrl.files import read_json, write_json
from cstwm_torchrl.training import TrainingConfig, augment_latents, fit
from cstwm_torchrl.world_model.latent_head import FreeSpaceHead, FreeSpaceHeadConfig

NEAR = 1.0  # m: the near columns of the MAE and the AUROC


@dataclass(kw_only=True)
class Args(TrainingConfig):
    """The free-space head (recipes/train_free_space_head.py); the other training options are
    :class:`~cstwm_torchrl.training.TrainingConfig`'s."""

    epochs: int = 8
    latents: str = "vae_cpu"
    """The precomputed latents' name in the data sets (recipes/encode_latents.py)."""
    label: str = "free_space"
    """What the head reads the distance to: the first static obstacle (``free_space``) or the first person
    (``people_space``, ``cstwm people-space-labels DIR``)."""

    def __post_init__(self):
        super().__post_init__()
        FreeSpaceHeadConfig(label=self.label)  # the head's config checks the label, before any data is read


def label_settings(paths, label: str = "free_space") -> tuple[int, float]:
    """(rays, max_range) of the ``label`` labels of data sets, which must all agree."""
    settings = set()
    for path in paths:
        record = Path(path) / "labels" / f"{label}.json"
        if not record.is_file():
            raise ValueError(f"{path} has no {label} label: run `cstwm {ADDED_LABELS[label]} {path}`")
        meta = read_json(record)
        settings.add((int(meta["rays"]), float(meta["max_range"])))
    if len(settings) != 1:
        raise ValueError(f"the data sets' {label} labels differ in (rays, max_range): {sorted(settings)}")
    return settings.pop()


def augment(latent: torch.Tensor, target: torch.Tensor, generator: torch.Generator, noise: float = 0.1
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Latents [B, C, h, w] and labels [B, R]: additive Gaussian noise (std ``noise``), a 3x3 blur (p 0.3)
    and a horizontal flip (p 0.5, which reverses the columns' order)."""
    out, flip = augment_latents(latent, generator, noise)
    return out, torch.where(flip[:, None], target.flip(1), target)


def loss(reading: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return F.smooth_l1_loss(reading, target, beta=0.1)


@torch.no_grad()
def figures(reading: torch.Tensor, target: torch.Tensor) -> dict:
    """Val figures of readings against labels, both [N, R] (see the module docstring)."""
    near = target < NEAR
    error = (reading - target).abs()
    return {"loss": float(loss(reading, target)), "rows": int(len(target)), "columns": int(target.numel()),
            "mae": float(error.mean()), "near_columns": int(near.sum()),
            "mae_near": float(error[near].mean()) if near.any() else float("nan"),
            "auroc_near": float(auroc((-reading).reshape(-1).numpy(), near.reshape(-1).numpy()))}


@torch.no_grad()
def read(head: FreeSpaceHead, latent: torch.Tensor, batch_size: int = 1024) -> torch.Tensor:
    return torch.cat([head(latent[i:i + batch_size]) for i in range(0, len(latent), batch_size)])


def train(latent: torch.Tensor, target: torch.Tensor, val_latent: torch.Tensor, val_target: torch.Tensor,
          config: FreeSpaceHeadConfig, epochs: int, batch_size: int, lr: float, seed: int, progress: bool = True
          ) -> tuple[FreeSpaceHead, list[dict]]:
    """Fit a head to latents [N, C, h, w] and labels [N, R] (R = ``config.rays``).

    Returns:
        (the head in eval mode with the weights of the epoch of lowest val loss, the val figures per epoch).
    """
    for name, t in (("target", target), ("val_target", val_target)):
        if t.ndim != 2 or t.shape[1] != config.rays or not torch.isfinite(t).all():
            raise ValueError(f"{name} must be [N, {config.rays}] finite distances, got {tuple(t.shape)}")
    torch.manual_seed(seed)
    head = FreeSpaceHead(config)

    def batch_loss(index, generator):
        x, y = augment(latent[index], target[index], generator)
        return loss(head(x), y)

    def validate():
        val = figures(read(head, val_latent), val_target)
        return val["loss"], val

    def describe(val):
        return (f"val loss {val['loss']:.4f}, MAE {val['mae']:.3f} m (near {val['mae_near']:.3f}), "
                f"near AUROC {val['auroc_near']:.3f}")

    history = fit(head, len(latent), batch_loss, validate, epochs, batch_size, lr, seed,
                  config.label.replace("_", "-") + " head", progress=progress, describe=describe)
    return head.eval(), history


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    rays, max_range = label_settings([*args.train, *args.val], args.label)
    rows, train_sources = read_rows(args.train, [args.label], latents=args.latents)
    val_rows, val_sources = read_rows(args.val, [args.label], latents=args.latents)
    latent, val_latent = rows["latent"].float(), val_rows["latent"].float()
    target, val_target = rows[args.label].float(), val_rows[args.label].float()
    print(f"[train_free_space_head] {len(latent)} train rows ({float((target < NEAR).float().mean()):.2f} of the "
          f"columns within {NEAR} m), {len(val_latent)} val rows, latents {tuple(latent.shape[1:])}", flush=True)
    config = FreeSpaceHeadConfig(latent_channels=latent.shape[1], latent_size=latent.shape[2], rays=rays,
                                 max_range=max_range, label=args.label)
    start = time.time()
    head, history = train(latent, target, val_latent, val_target, config, args.epochs, args.batch_size, args.lr,
                          args.seed)
    seconds = time.time() - start
    val = min(history, key=lambda h: h["loss"])
    record = provenance("recipes/train_free_space_head.py", argv, args, seed=args.seed,
                        train_seconds=round(seconds, 1), train_data=train_sources, val_data=val_sources,
                        train_rows=len(latent), best_epoch=val["epoch"], val=val, history=history)
    head.save(args.out, extra={"labels": f"{args.label} ({rays} columns, m, capped at {max_range})",
                               "latents": args.latents, "val": val})
    write_json(args.out / "provenance.json", record)
    print(json.dumps({"val": val, "train_seconds": round(seconds, 1)}, indent=1))
    return record


if __name__ == "__main__":
    main()
