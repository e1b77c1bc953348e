"""Train a world-model transition (any variant) on logged data with precomputed latents.

Usage (from the repository root; data from ``make data``, latents from ``recipes/encode_latents.py``):

    python recipes/train_world_model.py --preset cpu --variant full --latents vae_cpu \
        --train data/apartment/train data/hall/train --val data/apartment/val data/hall/val \
        --out runs/cstwm_cpu_full

``--set FIELD=VALUE`` overrides a field of the preset's ``TransitionConfig`` (e.g.
``--set depth=6``); the variant is applied first. ``--evaluate OUT/best`` (with the same
``--latents``, ``--val``, ``--train``) only validates a saved transition on the same fixed
val material and prints the figures.

What it does, top to bottom:

1. Rows (with their latents) go into a ``TensorDictReplayBuffer`` whose ``SliceSampler``
   draws pairs of consecutive rows of one segment: (Z_l, H_l, x_l, a_l) -> (Z_{l+1}, H_{l+1},
   in-range label). Evidence labels are the segmentation "any humanoid" readings.
2. Loss L = L_diff + 1.0 L_ev + 0.2 L_dist (:meth:`cstwm_torchrl.world_model.diffusion.DiffusionTransition.loss`),
   diffusion only for the first ``--warmup-steps`` (the paper's 12k-step warm start,
   scaled); AdamW without weight decay, gradient-norm clip 10, an EMA of the weights
   (diffusers' ``EMAModel``), bf16 autocast on CUDA.
3. Every ``--val-every`` steps, with the EMA weights: the val diffusion loss on fixed val
   pairs, and the head's evidence after 1 and 8 imagined steps from fixed val starts under
   the logged actions (MAE of (H_vis, sqrt(H_area)) and visibility AUROC against the labels,
   beside the same figures for copying the start's evidence, ``copy_*``).
   The checkpoint with the lowest 8-step evidence MAE is kept in ``OUT/best``.
4. ``OUT/last`` is rewritten at every validation (weights, EMA, optimizer, step); running
   the same command again after a kill resumes from it. Scalars go to a TorchRL
   ``CSVLogger`` under ``OUT/logs``; ``OUT/provenance.json`` records the command and figures.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from diffusers.optimization import get_constant_schedule_with_warmup
from diffusers.training_utils import EMAModel
from safetensors.torch import load_file, save_file
from torchrl.record.loggers import CSVLogger
from tqdm import tqdm

from cstwm_torchrl.data.datasets import provenance, read_rows, slice_buffer
from cstwm_torchrl.data.detectors import auroc, is_visible
from cstwm_torchrl.world_model.diffusion import DiffusionTransition, head_target
from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig, load_transition, save_transition

KEYS = ["latent", "evidence_any", "pose", "action", "in_range", "segment_id"]


def pairs(sample, batch_size: int) -> dict:
    """A [2 * B] slice sample (B slices of 2 consecutive rows) as a batch of one-step transitions."""
    s = sample.reshape(batch_size, 2)
    return {"latent": s["latent"][:, 0], "next_latent": s["latent"][:, 1], "evidence": s["evidence_any"][:, 0],
            "next_evidence": s["evidence_any"][:, 1], "pose": s["pose"][:, 0], "action": s["action"][:, 0],
            "next_in_range": s["in_range"][:, 1].reshape(-1)}


@torch.no_grad()
def validate(model: DiffusionTransition, val_pairs: list[dict], starts, sampling_steps: int) -> dict[str, float]:
    """Val diffusion loss on fixed pairs; evidence after 1 and 8 imagined steps from fixed 9-row val slices."""
    model.eval()
    losses = [model.loss(b, generator=torch.Generator().manual_seed(i))["diffusion"].item()
              for i, b in enumerate(val_pairs)]
    figures = {"val_diffusion": sum(losses) / len(losses)}
    s = starts
    out = model.imagine(s["latent"][:, 0], s["evidence_any"][:, 0], s["pose"][:, 0], s["action"][:, :8],
                        sampling_steps=sampling_steps, generator=torch.Generator().manual_seed(0))
    for horizon in (1, 8):
        label = s["evidence_any"][:, horizon]
        reading = out["evidence"][:, horizon - 1]
        target = head_target(label)
        figures[f"evidence_mae_{horizon}"] = float((reading - target).abs().mean())
        figures[f"visibility_auroc_{horizon}"] = auroc(reading[:, 0].numpy(), is_visible(label[:, 0]).numpy())
        # reference: copying the start's evidence (what a model that ignores the action and the view would say)
        copied = head_target(s["evidence_any"][:, 0])
        figures[f"copy_evidence_mae_{horizon}"] = float((copied - target).abs().mean())
        figures[f"copy_visibility_auroc_{horizon}"] = auroc(copied[:, 0].numpy(), is_visible(label[:, 0]).numpy())
    model.train()
    return figures


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu", choices=["cpu", "paper"])
    p.add_argument("--variant", default="full")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a TransitionConfig field (JSON value), e.g. --set depth=6; repeatable")
    p.add_argument("--latents", required=True, help="name of the precomputed latents (encode_latents.py)")
    p.add_argument("--train", type=Path, nargs="+", required=True)
    p.add_argument("--val", type=Path, nargs="+", required=True)
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--warmup-steps", type=int, default=1500, help="diffusion-only steps before the heads join")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--ema-decay", type=float, default=0.999)
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--val-starts", type=int, default=128, help="9-row val slices for the 1- and 8-step evidence")
    p.add_argument("--sampling-steps", type=int, default=10, help="DDIM steps per imagined step in validation")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-seed", type=int, default=1,
                   help="seed of the fixed validation material, independent of --seed so that every training seed "
                        "is scored on the same val pairs and slices")
    p.add_argument("--out", type=Path, default=None, help="run directory (required unless --evaluate)")
    p.add_argument("--evaluate", type=Path, default=None, metavar="CHECKPOINT",
                   help="only validate a saved transition (e.g. OUT/best) on the same fixed val material")
    args = p.parse_args(argv)
    if args.out is None and args.evaluate is None:
        p.error("--out is required (or --evaluate CHECKPOINT)")
    if args.steps < 1 or args.batch_size < 1 or args.val_every < 1:
        p.error("--steps, --batch-size and --val-every must be >= 1")
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(args.seed)

    if args.evaluate is not None:
        config = load_transition(args.evaluate).config
    else:
        config = TransitionConfig.preset(args.preset, args.variant)
    try:
        overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    except ValueError as error:
        p.error(f"--set takes FIELD=JSON_VALUE: {error}")
    config = TransitionConfig.from_dict({**config.to_dict(), **overrides})
    rows, train_sources = read_rows(args.train, KEYS, latents=args.latents)
    val_rows, val_sources = read_rows(args.val, KEYS, latents=args.latents)
    if tuple(rows["latent"].shape[1:]) != (config.latent_channels, config.latent_size, config.latent_size):
        raise ValueError(f"latents {args.latents!r} are {tuple(rows['latent'].shape[1:])}, the {args.preset} preset "
                         f"needs {(config.latent_channels, config.latent_size, config.latent_size)}")
    train = slice_buffer(rows, 2, args.batch_size)
    # fixed validation material: drawn once, with its own seed (1 was seed + 1 for the shipped seed 0)
    torch.manual_seed(args.val_seed)
    val_pairs = [pairs(slice_buffer(val_rows, 2, args.batch_size).sample(), args.batch_size) for _ in range(4)]
    starts = slice_buffer(val_rows, 9, args.val_starts).sample().reshape(args.val_starts, 9)
    torch.manual_seed(args.seed)
    if args.evaluate is not None:
        figures = validate(DiffusionTransition(load_transition(args.evaluate)), val_pairs, starts, args.sampling_steps)
        print(json.dumps(figures, indent=1))
        return figures

    model = DiffusionTransition(CausalTransition(config)).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=0.0)
    schedule = get_constant_schedule_with_warmup(optimizer, num_warmup_steps=min(500, args.steps // 10))
    ema = EMAModel(model.parameters(), decay=args.ema_decay, foreach=True)
    last, best_dir = args.out / "last", args.out / "best"
    step, best, history, seconds = 0, float("inf"), [], 0.0
    if (last / "state.pt").is_file():  # resume after an interruption
        state = torch.load(last / "state.pt", weights_only=True)
        model.load_state_dict(load_file(last / "model.safetensors"))
        optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        ema.load_state_dict(state["ema"])
        step, best, history, seconds = state["step"], state["best"], json.loads(state["history"]), state["seconds"]
        torch.set_rng_state(state["rng"])
        print(f"[train_world_model] resumed from {last} at step {step}", flush=True)
    logger = CSVLogger(exp_name=f"{args.preset}_{args.variant}", log_dir=str(args.out / "logs"))
    print(f"[train_world_model] {config.variant}: {sum(q.numel() for q in model.parameters()) / 1e6:.2f}M parameters, "
          f"{len(rows)} train rows, {len(val_rows)} val rows", flush=True)

    bar = tqdm(total=args.steps, initial=step, desc=f"{args.preset}/{args.variant}", unit="step")
    started = time.time() - seconds
    model.train()
    while step < args.steps:
        batch = {k: v.to(device) for k, v in pairs(train.sample(), args.batch_size).items()}
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda"):
            losses = model.loss(batch, heads=step >= args.warmup_steps)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        optimizer.step()
        schedule.step()
        ema.step(model.parameters())
        step += 1
        bar.update()
        bar.set_postfix({k: f"{v.item():.4f}" for k, v in losses.items()})
        if step % 50 == 0:
            for k, v in losses.items():
                logger.log_scalar(f"train/{k}", v.item(), step=step)
        if step % args.val_every == 0 or step == args.steps:
            ema.store(model.parameters())
            ema.copy_to(model.parameters())
            figures = validate(model.cpu(), val_pairs, starts, args.sampling_steps)
            model.to(device)
            for k, v in figures.items():
                logger.log_scalar(f"val/{k}", v, step=step)
            history.append({"step": step, **{k: round(v, 5) for k, v in figures.items()}})
            if figures["evidence_mae_8"] < best:
                best = figures["evidence_mae_8"]
                save_transition(model.transition, best_dir, extra={"step": step, "val": history[-1], "ema": True})
            ema.restore(model.parameters())
            bar.write(f"step {step}: " + ", ".join(f"{k} {v:.4f}" for k, v in figures.items()))
            last.mkdir(parents=True, exist_ok=True)
            save_file({k: v.contiguous() for k, v in model.state_dict().items()}, last / "model.safetensors")
            torch.save({"optimizer": optimizer.state_dict(), "schedule": schedule.state_dict(),
                        "ema": ema.state_dict(), "step": step, "best": best, "history": json.dumps(history),
                        "seconds": time.time() - started, "rng": torch.get_rng_state()}, last / "state.pt")
    bar.close()
    seconds = time.time() - started
    record = provenance("recipes/train_world_model.py", argv, args, seed=args.seed, train_seconds=round(seconds, 1),
                        config=config.to_dict(), train_data=train_sources, val_data=val_sources,
                        train_rows=len(rows), best=min(history, key=lambda h: h["evidence_mae_8"]),
                        history=history)
    (args.out / "provenance.json").write_text(json.dumps(record, indent=1))
    print(json.dumps({"best": record["best"], "train_seconds": record["train_seconds"]}, indent=1))
    return record


if __name__ == "__main__":
    main()
