"""Collect logged tracking data sets (train / val / test) with the noisy privileged expert.

Usage (from the repository root):

    python recipes/collect.py --family apartment --out data/apartment \
        --train-episodes 40 --val-episodes 8 --test-episodes 8 --workers 2

Writes ``OUT/train``, ``OUT/val`` and ``OUT/test``, each a data set directory of
:mod:`cstwm_torchrl.data.datasets` (manifest + memory-mapped shards), and prints each one's
summary (rows, visible fraction, action histograms). Run the same command again after
an interruption: committed episodes are kept and only the missing ones are collected.
Splits are scene-disjoint by construction (fixed scene seed ranges per split).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cstwm_envs
from cstwm_torchrl.data.datasets import CollectionConfig, collect, summarise


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--family", default="apartment", choices=list(cstwm_envs.FAMILIES))
    p.add_argument("--protocol", default="standard", choices=list(cstwm_envs.PROTOCOLS))
    for split, default in (("train", 40), ("val", 8), ("test", 8)):
        p.add_argument(f"--{split}-episodes", type=int, default=default, help=f"{split} episodes (0: skip the split)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--noise-std", type=float, default=0.2)
    p.add_argument("--burst-prob", type=float, default=0.05)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--num-distractors", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    summaries = {}
    for split in ("train", "val", "test"):
        episodes = getattr(args, f"{split}_episodes")
        if episodes == 0:
            continue
        config = CollectionConfig(args.family, split, args.protocol, episodes=episodes,
                                  workers=min(args.workers, episodes), noise_std=args.noise_std,
                                  burst_prob=args.burst_prob, image_size=args.image_size,
                                  num_distractors=args.num_distractors, max_episode_steps=args.max_steps)
        print(f"[collect] {args.family}/{split}: {episodes} episodes -> {args.out / split}", flush=True)
        collect(args.out / split, config)
        summaries[split] = summarise(args.out / split)
        print(json.dumps({k: v for k, v in summaries[split].items() if k != "settings"}, indent=1), flush=True)
    return summaries


if __name__ == "__main__":
    main()
