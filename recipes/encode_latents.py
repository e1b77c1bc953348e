"""Precompute the VAE latents of data sets once, so that training the transition never re-encodes frames.

Usage (from the repository root):

    python recipes/encode_latents.py --codec cstwm_torchrl/checkpoints/vae_cpu \
        --data data/apartment/train data/apartment/val data/hall/train data/hall/val

Writes ``DATA/latents/NAME/`` (memory-mapped ``latent`` rows aligned with the data set's
rows) and ``DATA/latents/NAME.json``; NAME defaults to the codec directory's name.
A data set whose latents were already written by the same codec (same weights and config:
``codec_fingerprint``) for all its rows is skipped, so ``make world-model`` re-encodes only what
changed; ``--force`` re-encodes everything.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from cstwm_torchrl.data.datasets import write_latents
from cstwm_torchrl.options import check_options
from cstwm_torchrl.world_model.codec import LatentCodec, codec_fingerprint


@dataclass(kw_only=True)
class Args:
    """Precomputed VAE latents of data sets (recipes/encode_latents.py)."""

    codec: Path
    """A LatentCodec directory (LatentCodec.save)."""
    data: list[Path]
    """Data set directories."""
    name: str | None = None
    """Name of the latents (None: the codec directory's name)."""
    force: bool = False
    """Re-encode data sets whose latents are up to date."""

    def __post_init__(self):
        check_options(self, non_empty=("data",))


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    codec = LatentCodec.load(args.codec)
    name = args.name or args.codec.name
    fingerprint = codec_fingerprint(args.codec)
    records = {}
    for path in args.data:
        records[str(path)] = write_latents(path, codec, name, fingerprint=fingerprint, force=args.force)
        done = "up to date" if records[str(path)].get("skipped") else "encoded"
        print(f"[encode_latents] {path}: {records[str(path)]['rows']} rows {done} -> {path / 'latents' / name}",
              flush=True)
    print(json.dumps({k: {"rows": v["rows"], "shape": v["shape"]} for k, v in records.items()}, indent=1))
    return records


if __name__ == "__main__":
    main()
