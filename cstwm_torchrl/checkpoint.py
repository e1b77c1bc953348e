"""Checkpoint directories: ``model.safetensors`` (the weights) and ``config.json`` (what to rebuild).

One format for every learned module of the library (the detector, the transition, the
reactive policy); the VAE uses diffusers' own ``save_pretrained``. ``config.json`` holds
``{"class": name, "config": {...}, "extra": {...}}`` plus any further fields a module needs
(the transition's ``robot``). Loading reads safetensors only: nothing is unpickled.

Example:
    >>> save_checkpoint("runs/x", model, {"hidden": 32}, extra={"step": 10})
    >>> meta, state = read_checkpoint("runs/x", type(model).__name__)
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn

# The checkpoints shipped in the package (each rebuilt by its own `make` target; provenance.json beside it).
SHIPPED_CHECKPOINTS = Path(__file__).parent / "checkpoints"


def save_checkpoint(path: str | os.PathLike, module: nn.Module, config: dict, extra: dict | None = None,
                    **fields) -> None:
    """Write ``module``'s weights and ``{"class", "config", **fields, "extra"}`` to the directory ``path``."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}, path / "model.safetensors")
    meta = {"class": type(module).__name__, "config": config, **fields, "extra": extra or {}}
    (path / "config.json").write_text(json.dumps(meta, indent=1))


def read_checkpoint(path: str | os.PathLike, class_name: str, device: str | torch.device = "cpu"
                    ) -> tuple[dict, dict[str, torch.Tensor]]:
    """``(config.json as a dict, state dict on device)`` of a :func:`save_checkpoint` directory.

    Raises:
        FileNotFoundError: a file is missing. ValueError: it holds another class.
    """
    path = Path(path)
    if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
        raise FileNotFoundError(f"{path} must hold config.json and model.safetensors (a {class_name} checkpoint)")
    meta = json.loads((path / "config.json").read_text())
    if meta.get("class") != class_name:
        raise ValueError(f"{path} holds a {meta.get('class')!r}, not a {class_name}")
    return meta, load_file(path / "model.safetensors", device=str(device))


def checkpoint_digest(path: str | os.PathLike) -> str:
    """A short sha256 (16 hex digits) of what a checkpoint loads: every file of the directory
    ``path`` but ``provenance.json`` (names and bytes, in name order), or the file ``path``.

    Two checkpoints with the same digest rebuild the same module with the same weights; a benchmark
    record carries the digests of the checkpoints its method loaded, so records of other weights
    under one label are refused rather than pooled.

    Raises:
        FileNotFoundError: ``path`` does not exist.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    files = [path] if path.is_file() else sorted(
        f for f in path.rglob("*") if f.is_file() and f.name != "provenance.json")
    digest = hashlib.sha256()
    for f in files:
        if f != path:  # a directory: each file's name and size delimit its bytes in the hash
            digest.update(f"{f.relative_to(path).as_posix()}\0{f.stat().st_size}\0".encode())
        with open(f, "rb") as stream:
            for chunk in iter(lambda: stream.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()[:16]


class CheckpointMixin:
    """``save`` / ``load`` for a module built as ``cls(config)`` from a dataclass ``config_class``.

    Example:
        >>> class Head(CheckpointMixin, nn.Module):
        ...     config_class = HeadConfig
    """

    config_class: type

    def save(self, path: str | os.PathLike, extra: dict | None = None) -> None:
        """Write ``model.safetensors`` and ``config.json`` (plus ``extra`` under "extra") to ``path``."""
        save_checkpoint(path, self, asdict(self.config), extra)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu"):
        """A module saved with :meth:`save`, in eval mode on ``device`` (safetensors: nothing is unpickled)."""
        meta, state = read_checkpoint(path, cls.__name__, device)
        module = cls(cls.config_class(**meta["config"]))
        module.load_state_dict(state)
        return module.to(device).eval()
