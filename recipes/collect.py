"""Collect logged tracking data sets (train / val / test) with the noisy privileged expert.

Usage (from the repository root):

    python recipes/collect.py --family apartment --out data/apartment \
        --train-episodes 40 --val-episodes 8 --test-episodes 8 --workers 2
    RAY_ADDRESS=head:6379 python recipes/collect.py ... --backend ray --workers 64   # on a Ray cluster

Writes ``OUT/train``, ``OUT/val`` and ``OUT/test``, each a data set directory of
:mod:`cstwm_torchrl.data.datasets` (manifest + memory-mapped shards), and prints each one's
summary (rows, visible fraction, action histograms). Run the same command again after
an interruption: committed episodes are kept and only the missing ones are collected.
Splits are scene-disjoint by construction (fixed scene seed ranges per split).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

import cstwm_envs
from cstwm_envs import TaskConfig
from cstwm_torchrl.cluster import BACKENDS
from cstwm_torchrl.data.datasets import CollectionConfig, collect, summarise


@dataclass
class Args:
    """Logged data sets of the noisy expert (recipes/collect.py); the task and noise defaults are
    :class:`cstwm_envs.TaskConfig`'s and :class:`~cstwm_torchrl.data.datasets.CollectionConfig`'s."""

    out: Path
    """The data sets' parent directory (OUT/train, OUT/val, OUT/test)."""
    family: Literal[cstwm_envs.FAMILIES] = TaskConfig.scene_family
    protocol: Literal[cstwm_envs.PROTOCOLS] = TaskConfig.protocol
    train_episodes: int = 40
    """train episodes (0: skip the split)."""
    val_episodes: int = 8
    """val episodes (0: skip the split)."""
    test_episodes: int = 8
    """test episodes (0: skip the split)."""
    seed_start: int = CollectionConfig.seed_start
    """First episode seed of every split (a second data set of the same scenes on other episodes: a later start)."""
    workers: int = 2
    """Simulator processes (at most the episodes of a split)."""
    threads: int = CollectionConfig.threads
    """Torch threads of each simulator process (a Ray worker reserves as many CPUs)."""
    backend: Literal[BACKENDS] = CollectionConfig.backend
    """Where the workers run: spawned processes here, or Ray actors on the cluster at RAY_ADDRESS (a local Ray
    instance when it is unset); the data set is the same either way (docs/scale.md)."""
    noise_std: float = CollectionConfig.noise_std
    burst_prob: float = CollectionConfig.burst_prob
    raw_bursts: bool = CollectionConfig.raw_bursts
    """The expert's bursts run past its keep-away and braking rules, into walls, furniture and people
    (near-contact views for the clearance head; with --contact slide a contact does not end the episode)."""
    walk_prob: float = CollectionConfig.walk_prob
    """Per-step probability of a 10-30 step random walk of the expert's command, drawn independently of the target."""
    image_size: int = TaskConfig.image_size
    num_distractors: int = TaskConfig.num_distractors
    max_steps: int = TaskConfig.max_episode_steps
    """The episodes' step limit."""
    contact: Literal[cstwm_envs.CONTACT_MODES] = TaskConfig.contact
    """The episode semantics: a blocked move ends the episode (stop) or slides along (slide, EVT-Bench's)."""

    def configs(self) -> dict[str, CollectionConfig]:
        """What each split collects (checked on construction); splits with 0 episodes are left out."""
        return {split: CollectionConfig(self.family, split, self.protocol, episodes=episodes, seed_start=self.seed_start,
                                        workers=min(self.workers, episodes), threads=self.threads,
                                        backend=self.backend,
                                        noise_std=self.noise_std,
                                        burst_prob=self.burst_prob, raw_bursts=self.raw_bursts, walk_prob=self.walk_prob,
                                        image_size=self.image_size,
                                        num_distractors=self.num_distractors, max_episode_steps=self.max_steps,
                                        contact=self.contact)
                for split, episodes in (("train", self.train_episodes), ("val", self.val_episodes),
                                        ("test", self.test_episodes)) if episodes != 0}


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    configs = args.configs()  # every split's settings are checked before the first is collected
    summaries = {}
    for split, config in configs.items():
        print(f"[collect] {args.family}/{split}: {config.episodes} episodes -> {args.out / split}", flush=True)
        collect(args.out / split, config)
        summaries[split] = summarise(args.out / split)
        print(json.dumps({k: v for k, v in summaries[split].items() if k != "settings"}, indent=1), flush=True)
    return summaries


if __name__ == "__main__":
    main()
