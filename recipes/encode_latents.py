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

import argparse
import json
from pathlib import Path

from cstwm_torchrl.data.datasets import write_latents
from cstwm_torchrl.world_model.codec import LatentCodec, codec_fingerprint


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--codec", type=Path, required=True, help="a LatentCodec directory (LatentCodec.save)")
    p.add_argument("--data", type=Path, nargs="+", required=True, help="data set directories")
    p.add_argument("--name", default=None, help="name of the latents (default: the codec directory's name)")
    p.add_argument("--force", action="store_true", help="re-encode data sets whose latents are up to date")
    args = p.parse_args(argv)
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
