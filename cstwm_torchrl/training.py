"""The supervised training loop and its command-line options (:class:`TrainingConfig`), shared by the small
learned parts (detector, reactive baseline, latent head).

Example:
    >>> history = fit(model, len(rows), lambda index, g: loss_of(rows[index], g), lambda: (val_loss(), {}),
    ...               epochs=10, batch_size=128, lr=2e-3, seed=0, desc="head")
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from cstwm_torchrl.options import check_options


def augment_latents(latent: torch.Tensor, generator: torch.Generator, noise: float = 0.1
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """The latent heads' augmentation of latents [B, C, h, w]: additive Gaussian noise (std ``noise``), a 3x3 blur
    (p 0.3) and a horizontal flip (p 0.5). Returns (the latents, which were flipped [B] bool), so that a caller
    mirrors the labels that a flip changes."""
    b = len(latent)
    out = latent + noise * torch.randn(latent.shape, generator=generator)
    blur = (torch.rand(b, generator=generator) < 0.3)[:, None, None, None]
    out = torch.where(blur, F.avg_pool2d(out, 3, stride=1, padding=1, count_include_pad=False), out)
    flip = torch.rand(b, generator=generator) < 0.5
    return torch.where(flip[:, None, None, None], out.flip(3), out), flip


def fit(module: nn.Module, rows: int, batch_loss: Callable[[torch.Tensor, torch.Generator], torch.Tensor],
        validate: Callable[[], tuple[float, dict]], epochs: int, batch_size: int, lr: float, seed: int,
        desc: str, keep: str = "best", progress: bool = True,
        describe: Callable[[dict], str] | None = None) -> list[dict]:
    """Minibatch AdamW (weight decay 1e-4) under a one-cycle schedule peaking at ``lr``, validated each epoch.

    Args:
        module: trained in place (train mode in an epoch, eval mode for ``validate`` and on return).
        rows: N, the training rows; each epoch visits them in a fresh seeded order.
        batch_loss: ``(index [b] long, generator) -> scalar loss`` of the rows ``index`` (augmentation
            draws from ``generator``).
        validate: ``() -> (score, figures)``; lower score is better.
        epochs, batch_size, lr: as named (each >= 1, lr > 0).
        seed: seeds the torch RNG (initialisation was the caller's) and the order/augmentation generator.
        desc: progress bar label.
        keep: ``"best"`` restores the weights of the epoch of lowest score (early stopping);
            ``"last"`` keeps the final weights.
        describe: ``figures -> text`` printed after each epoch (with ``progress``).

    Returns:
        ``[{"epoch", **figures}]`` per epoch.
    """
    if epochs < 1 or batch_size < 1 or rows < 1 or not lr > 0:
        raise ValueError(f"epochs, batch_size and rows must be >= 1 and lr > 0, got {epochs}, {batch_size}, {rows}, {lr}")
    if keep not in ("best", "last"):
        raise ValueError(f"keep must be 'best' or 'last', got {keep!r}")
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.AdamW(module.parameters(), lr=lr, weight_decay=1e-4)
    steps_per_epoch = math.ceil(rows / batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=lr, total_steps=epochs * steps_per_epoch)
    history, best = [], (float("inf"), None)
    bar = tqdm(total=epochs * steps_per_epoch, desc=desc, unit="step", disable=not progress)
    for epoch in range(epochs):
        module.train()
        order = torch.randperm(rows, generator=generator)
        for i in range(0, rows, batch_size):
            loss = batch_loss(order[i:i + batch_size], generator)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            bar.update()
            bar.set_postfix(epoch=epoch, loss=f"{loss.item():.4f}")
        module.eval()
        score, figures = validate()
        history.append({"epoch": epoch, **figures})
        if score < best[0]:
            best = (score, {k: v.detach().clone() for k, v in module.state_dict().items()})
        if progress and describe is not None:
            bar.write(f"epoch {epoch}: {describe(figures)}")
    bar.close()
    if keep == "best" and best[1] is not None:
        module.load_state_dict(best[1])
    return history


@dataclass(kw_only=True)
class TrainingConfig:
    """The options every supervised recipe takes (the data, :func:`fit`'s schedule, the output), checked on
    construction. A recipe's CLI subclasses it, adding its own options and restating the defaults that are
    its own (e.g. ``epochs: int = 20``), so the flags stay ``--train``, ``--val``, ``--epochs``, ``--batch-size``,
    ``--lr``, ``--seed`` and ``--out``, and ``vars(args)`` (the recorded settings) stays flat.

    Example:
        >>> @dataclass(kw_only=True)
        ... class Args(TrainingConfig):
        ...     epochs: int = 20
        >>> args = tyro.cli(Args, args=["--train", "a", "b", "--val", "c", "--out", "d"])
    """

    train: list[Path]
    """Training data set directories."""
    val: list[Path]
    """Validation data set directories (other scenes)."""
    epochs: int = 10
    """Passes over the training rows."""
    batch_size: int = 128
    """Rows per optimiser step."""
    lr: float = 2e-3
    """The one-cycle schedule's peak learning rate (AdamW)."""
    seed: int = 0
    """Initialisation, shuffling and augmentation."""
    out: Path
    """The output directory."""

    def __post_init__(self):
        check_options(self, at_least_one=("epochs", "batch_size"), positive=("lr",), non_empty=("train", "val"),
                      seeds=("seed",))
