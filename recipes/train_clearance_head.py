"""Train the clearance head: the robot's clearance and the target's box offset from a VAE latent (beyond the paper).

Usage (from the repository root; data sets collected with the ``clearance`` label, ``make clearance-data``,
with precomputed latents, ``recipes/encode_latents.py``):

    OMP_NUM_THREADS=1 python recipes/train_clearance_head.py --latents vae_cpu \
        --train data/evt/apartment/train data/evt/hall/train --val data/evt/apartment/val data/evt/hall/val \
        --out cstwm_torchrl/checkpoints/clearance_head_cpu

The head (:class:`~cstwm_torchrl.world_model.latent_head.LatentClearanceHead`) reads the encoder latent of a
logged frame and learns two labels that exist at training time only:

- the clearance c (m) of the robot's disc (``clearance``: its signed distance to the nearest obstacle or
  person, from the scene geometry), capped at :data:`CLEARANCE_CAP` (the objective's term is zero
  beyond its margin, so the head spends nothing on far walls); Huber loss;
- the horizontal offset u of the target's labelled box (``box_any``,
  :func:`~cstwm_torchrl.planning.objective.box_offset`), on rows where the target is visible; squared error.

Augmentation: additive latent noise, a 3x3 blur, and horizontal flips (which negate u and keep c). The
epoch with the lowest val loss is kept. Val figures, on the real latents of the val frames: the clearance
MAE (all rows, and rows within 0.5 m), the contact AUROC (rows whose clearance is at most
:data:`CONTACT_CLEARANCE`, scored by -c), the offset MAE on visible rows; and on *imagined* latents: the
same figures for the head read on the transition's one-step imagination of each val row's successor
(``--transition``, the shipped ``cpu`` CST-WM by default, S = ``--sampling-steps``), against the successor's
labels. Writes ``OUT/model.safetensors``, ``OUT/config.json`` and ``OUT/provenance.json`` (command, data,
seed, code version, time, val figures) and prints the val figures. A planner reads it on the imagined
latents with an objective whose clearance or centring term is on (``cst-wm:tracking``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
import tyro

from cstwm_envs.evidence import evidence_scalar
from cstwm_torchrl.data.datasets import provenance, read_rows
from cstwm_torchrl.data.detectors import auroc, is_visible
from cstwm_torchrl.files import write_json
from cstwm_torchrl.planning.objective import box_offset
from cstwm_torchrl.training import TrainingConfig, augment_latents, fit
from cstwm_torchrl.world_model.diffusion import DiffusionTransition
from cstwm_torchrl.world_model.latent_head import LatentClearanceHead, LatentHeadConfig
from cstwm_torchrl.world_model.transition import SHIPPED_WORLD_MODEL, load_transition

CLEARANCE_CAP = 1.0       # m: labels above it are trained as it (the objective's margin is well below)
CONTACT_CLEARANCE = 0.05  # m: a row this close to something counts as a contact for the AUROC
NEAR = 0.5                # m: the "near" MAE's rows
KEYS = ["clearance", "box_any", "evidence_any", "pose", "action", "segment_id", "step"]


@dataclass(kw_only=True)
class Args(TrainingConfig):
    """The clearance head (recipes/train_clearance_head.py); the other training options are
    :class:`~cstwm_torchrl.training.TrainingConfig`'s."""

    epochs: int = 10
    latents: str = "vae_cpu"
    """The precomputed latents' name in the data sets (recipes/encode_latents.py)."""
    transition: Path = SHIPPED_WORLD_MODEL
    """The transition whose one-step imagination of the val rows the head is also scored on."""
    sampling_steps: int = 3
    """S of that imagination (the ``cpu`` budget's)."""


def labels(rows) -> torch.Tensor:
    """[N, 3] = (capped clearance c, box offset u, visible 0/1) of data-set rows with ``clearance`` [N, 1],
    ``box_any`` [N, 4] and ``evidence_any`` [N, 2]."""
    if "clearance" not in rows.keys():
        raise ValueError("the data set has no 'clearance' label: collect it with this version (recipes/collect.py "
                         "writes it), or add it to an older one with `cstwm clearance-labels DIR`")
    clearance = rows["clearance"].reshape(-1).float().clamp(max=CLEARANCE_CAP)
    offset = box_offset(rows["box_any"].float())
    visible = is_visible(rows["evidence_any"][:, 0]).float()
    return torch.stack([clearance, offset, visible], 1)


def augment(latent: torch.Tensor, target: torch.Tensor, generator: torch.Generator, noise: float = 0.1
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Latents [B, C, h, w] and labels [B, 3]: additive Gaussian noise (std ``noise``), a 3x3 blur (p 0.3)
    and a horizontal flip (p 0.5, which negates the box offset)."""
    out, flip = augment_latents(latent, generator, noise)
    target = target.clone()
    target[:, 1] = torch.where(flip, -target[:, 1], target[:, 1])
    return out, target


def loss(reading: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Huber loss on the clearance plus the squared offset error on visible rows."""
    visible = target[:, 2]
    offset = ((reading[:, 1] - target[:, 1]) ** 2 * visible).sum() / visible.sum().clamp_min(1.0)
    return F.smooth_l1_loss(reading[:, 0], target[:, 0], beta=0.1) + offset


@torch.no_grad()
def figures(reading: torch.Tensor, target: torch.Tensor) -> dict:
    """Val figures of readings [N, 2] against labels [N, 3] (see the module docstring)."""
    c, u, visible = target[:, 0], target[:, 1], target[:, 2] > 0
    near, contact = c < NEAR, c <= CONTACT_CLEARANCE
    error = (reading[:, 0] - c).abs()
    return {"loss": float(loss(reading, target)), "rows": int(len(c)),
            "mae_clearance": float(error.mean()),
            "mae_clearance_near": float(error[near].mean()) if near.any() else float("nan"),
            "near_rows": int(near.sum()), "contact_rows": int(contact.sum()),
            "auroc_contact": float(auroc((-reading[:, 0]).numpy(), contact.numpy())),
            "mae_offset_visible": float((reading[visible, 1] - u[visible]).abs().mean()) if visible.any() else float("nan")}


@torch.no_grad()
def read(head: LatentClearanceHead, latent: torch.Tensor, batch_size: int = 1024) -> torch.Tensor:
    return torch.cat([head(latent[i:i + batch_size]) for i in range(0, len(latent), batch_size)])


@torch.no_grad()
def imagined_successors(transition, rows, latent: torch.Tensor, sampling_steps: int, seed: int = 0,
                        batch_size: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """One imagined step from every row that has a successor in its segment: (the imagined latents [M, C, h, w],
    the successors' row indices [M]). The start is the row's latent, label evidence, odometry and executed action."""
    segment, step = rows["segment_id"].reshape(-1), rows["step"].reshape(-1)
    has_next = (segment[:-1] == segment[1:]) & (step[1:] == step[:-1] + 1)
    start = torch.nonzero(has_next).reshape(-1)
    evidence = rows["evidence_any"].float()
    h = evidence_scalar(evidence[:, 0], evidence[:, 1])
    generator = torch.Generator().manual_seed(seed)
    out = []
    for i in range(0, len(start), batch_size):
        j = start[i:i + batch_size]
        z, _, _ = transition.sample_next(latent[j], h[j], rows["pose"][j].float(), rows["action"][j].float(),
                                         sampling_steps, generator)
        out.append(z)
    return torch.cat(out), start + 1


def train(latent: torch.Tensor, target: torch.Tensor, val_latent: torch.Tensor, val_target: torch.Tensor,
          config: LatentHeadConfig, epochs: int, batch_size: int, lr: float, seed: int, progress: bool = True
          ) -> tuple[LatentClearanceHead, list[dict]]:
    """Fit a head to latents [N, C, h, w] and labels [N, 3] = (c, u, visible) of :func:`labels`.

    Returns:
        (the head in eval mode with the weights of the epoch of lowest val loss, the val figures per epoch).
    """
    for name, t in (("target", target), ("val_target", val_target)):
        if t.ndim != 2 or t.shape[1] != 3 or not torch.isfinite(t).all():
            raise ValueError(f"{name} must be [N, 3] = (clearance, offset, visible), finite, got {tuple(t.shape)}")
    torch.manual_seed(seed)
    head = LatentClearanceHead(config)

    def batch_loss(index, generator):
        x, y = augment(latent[index], target[index], generator)
        return loss(head(x), y)

    def validate():
        val = figures(read(head, val_latent), val_target)
        return val["loss"], val

    def describe(val):
        return (f"val loss {val['loss']:.4f}, clearance MAE {val['mae_clearance']:.3f} m "
                f"(near {val['mae_clearance_near']:.3f}), contact AUROC {val['auroc_contact']:.3f}, "
                f"offset MAE {val['mae_offset_visible']:.3f}")

    history = fit(head, len(latent), batch_loss, validate, epochs, batch_size, lr, seed, "clearance head",
                  progress=progress, describe=describe)
    return head.eval(), history


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    rows, train_sources = read_rows(args.train, KEYS, latents=args.latents)
    val_rows, val_sources = read_rows(args.val, KEYS, latents=args.latents)
    latent, val_latent = rows["latent"].float(), val_rows["latent"].float()
    target, val_target = labels(rows), labels(val_rows)
    print(f"[train_clearance_head] {len(latent)} train rows ({int((target[:, 0] < NEAR).sum())} within {NEAR} m), "
          f"{len(val_latent)} val rows, latents {tuple(latent.shape[1:])}", flush=True)
    config = LatentHeadConfig(latent_channels=latent.shape[1], latent_size=latent.shape[2])
    start = time.time()
    head, history = train(latent, target, val_latent, val_target, config, args.epochs, args.batch_size, args.lr,
                          args.seed)
    seconds = time.time() - start
    val = min(history, key=lambda h: h["loss"])
    transition = DiffusionTransition(load_transition(args.transition)).eval()
    imagined, successor = imagined_successors(transition, val_rows, val_latent, args.sampling_steps, args.seed)
    val_imagined = figures(read(head, imagined), val_target[successor])
    record = provenance("recipes/train_clearance_head.py", argv, args, seed=args.seed, train_seconds=round(seconds, 1),
                        train_data=train_sources, val_data=val_sources, train_rows=len(latent),
                        best_epoch=val["epoch"], val=val, val_imagined=val_imagined, history=history)
    head.save(args.out, extra={"labels": f"clearance (m, capped at {CLEARANCE_CAP}), box_offset(box_any)",
                               "latents": args.latents, "val": val, "val_imagined": val_imagined})
    write_json(args.out / "provenance.json", record)
    print(json.dumps({"val": val, "val_imagined": val_imagined, "train_seconds": round(seconds, 1)}, indent=1))
    return record


if __name__ == "__main__":
    main()
