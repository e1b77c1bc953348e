"""Checkpoint directories: ``model.safetensors`` (the weights) and ``config.json`` (what to rebuild).

One format for every learned module of the library (the detector, the transition, the
reactive policy); the VAE uses diffusers' own ``save_pretrained``. ``config.json`` holds
``{"class": name, "config": {...}, "extra": {...}}`` plus any further fields a module needs
(the transition's ``robot``); ``digests.json`` (:func:`cstwm_torchrl.files.seal`) the sha256 of both,
written last. A checkpoint is written whole (a temporary directory swapped in, so a crash leaves the
old one) and verified at load (a flipped byte, a truncated file or a missing digest is an error that
names the file). Loading reads safetensors and JSON only: nothing is unpickled.

Example:
    >>> save_checkpoint("runs/x", model, {"hidden": 32}, extra={"step": 10})
    >>> meta, state = read_checkpoint("runs/x", type(model).__name__)
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import asdict
from pathlib import Path

import torch
from torch import nn

from cstwm_torchrl.files import UNSEALED, atomic_directory, load_tensors, read_json, save_tensors, seal, verify, write_json

# The checkpoints shipped in the package (each rebuilt by its own `make` target; provenance.json beside it).
SHIPPED_CHECKPOINTS = Path(__file__).parent / "checkpoints"


def check_replaceable(path: Path, files: tuple[str, ...]) -> None:
    """Raise if the directory ``path`` holds anything but ``files`` and :data:`~cstwm_torchrl.files.UNSEALED`
    (a checkpoint is replaced whole, and that must never delete what is not part of one)."""
    others = sorted(f.name for f in path.iterdir() if f.name not in (*files, *UNSEALED)) if path.is_dir() else []
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{path} is a file, not a checkpoint directory")
    if others:
        raise FileExistsError(f"{path} holds files that are not part of a checkpoint ({', '.join(others[:5])}); "
                              "a checkpoint is written into its own directory, replacing it whole: choose another")


def save_checkpoint(path: str | os.PathLike, module: nn.Module, config: dict, extra: dict | None = None,
                    **fields) -> None:
    """Write ``module``'s weights and ``{"class", "config", **fields, "extra"}`` to the directory ``path``, whole.

    An existing checkpoint there is replaced in one step (a ``provenance.json`` beside it goes with it:
    it described the old weights). A directory that holds other files is refused.
    """
    path = Path(path)
    check_replaceable(path, ("model.safetensors", "config.json"))
    with atomic_directory(path) as tmp:
        save_tensors(module.state_dict(), tmp / "model.safetensors")
        write_json(tmp / "config.json", {"class": type(module).__name__, "config": config, **fields,
                                         "extra": extra or {}})
        seal(tmp)


def read_checkpoint(path: str | os.PathLike, class_name: str, device: str | torch.device = "cpu"
                    ) -> tuple[dict, dict[str, torch.Tensor]]:
    """``(config.json as a dict, state dict on device)`` of a :func:`save_checkpoint` directory.

    Raises:
        FileNotFoundError: a file is missing. ValueError: a file differs from its digest, is truncated,
            or holds another class.
    """
    path = Path(path)
    if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
        raise FileNotFoundError(f"{path} must hold config.json and model.safetensors (a {class_name} checkpoint)")
    verify(path)
    meta = read_json(path / "config.json")
    if not isinstance(meta, dict) or meta.get("class") != class_name:
        raise ValueError(f"{path} holds a {meta.get('class') if isinstance(meta, dict) else meta!r}, not a {class_name}")
    return meta, load_tensors(path / "model.safetensors", device)


def checkpoint_digest(path: str | os.PathLike) -> str:
    """A short sha256 (16 hex digits) of what a checkpoint loads: every file of the directory
    ``path`` but :data:`~cstwm_torchrl.files.UNSEALED` (``provenance.json``, ``digests.json``; names
    and bytes, in name order), or the file ``path``.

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
        f for f in path.rglob("*") if f.is_file() and f.name not in UNSEALED)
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
        try:
            module = cls(cls.config_class(**meta["config"]))
        except TypeError as error:  # a field the config class does not have
            raise ValueError(f"{path}: config.json does not describe a {cls.config_class.__name__} ({error})") from None
        load_state(module, state, path)
        return module.to(device).eval()


def load_state(module: nn.Module, state: dict[str, torch.Tensor], path: str | os.PathLike) -> None:
    """``module.load_state_dict(state)`` (strict), with an error naming ``path`` when the weights do not
    fit the module its config builds (missing or unexpected keys, other shapes).

    Raises:
        ValueError: the config and the weights of ``path`` disagree.
    """
    try:
        module.load_state_dict(state)
    except RuntimeError as error:
        lines = [line.strip() for line in str(error).splitlines()[1:] if line.strip()]
        raise ValueError(f"{path}: the weights do not fit the {type(module).__name__} its config describes "
                         f"(the config or the weights were changed): {' '.join(lines[:3])}") from None
