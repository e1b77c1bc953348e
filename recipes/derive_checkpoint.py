"""A transition checkpoint with the same weights and some config fields replaced: how it samples, not its shapes.

Usage (from the repository root):

    python recipes/derive_checkpoint.py --source cstwm_torchrl/checkpoints/cstwm_cpu \
        --set timestep_spacing='"trailing"' --out runs/cstwm_cpu_trailing

Writes ``OUT`` (safetensors + JSON, sealed) and its ``provenance.json``: the source's, with ``derived``
naming the source, its digest and the fields replaced. The new checkpoint has its own digest, so the benchmark
keeps its records under their own label. A field that changes a weight's shape is refused.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from cstwm_torchrl.checkpoint import checkpoint_digest
from cstwm_torchrl.files import read_json, write_json
from cstwm_torchrl.options import parse_overrides
from cstwm_torchrl.world_model.transition import TransitionConfig, load_transition, save_transition, with_config


@dataclass
class Args:
    """A derived transition checkpoint (recipes/derive_checkpoint.py)."""

    source: Path
    """The transition checkpoint whose weights are kept."""
    out: Path
    """The new checkpoint directory."""
    set: Annotated[list[str], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="FIELD=VALUE")] = field(
        default_factory=list)
    """A TransitionConfig field to replace (JSON value), e.g. --set timestep_spacing='"trailing"'; repeatable."""

    def overrides(self) -> dict:
        values = parse_overrides(self.set, TransitionConfig)
        if not values:
            raise ValueError("give at least one --set FIELD=VALUE (the checkpoint would be the source's)")
        return values


def main(argv=None) -> Path:
    args = tyro.cli(Args, args=argv, description=__doc__)
    changes = args.overrides()
    source = load_transition(args.source)
    derived = with_config(source, TransitionConfig.from_dict({**source.config.to_dict(), **changes}))
    what = {"source": str(args.source), "source_digest": checkpoint_digest(args.source), "changed": changes}
    save_transition(derived, args.out, extra={"derived": what})
    provenance = args.source / "provenance.json"
    write_json(args.out / "provenance.json",
               {**(read_json(provenance) if provenance.exists() else {}), "derived": {**what, "command": sys.argv[1:] if argv is None else list(argv)}})
    print(f"[derive_checkpoint] {args.out}: {args.source} with {changes}")
    return args.out


if __name__ == "__main__":
    main()
