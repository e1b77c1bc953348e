"""How the library writes and reads its files: atomically, checked, by one writer at a time.

- :func:`write_bytes`, :func:`write_text`, :func:`write_json`, :func:`save_tensors`: a temporary file
  in the same directory, flushed to disk, then renamed over the target (a reader, or a run resumed
  after a crash, sees the old file or the new one, never half of one).
- :func:`atomic_directory`: the same for a directory (a checkpoint): it is written under a temporary
  name and swapped in whole.
- :func:`read_json`, :func:`load_tensors`: a missing, truncated or corrupt file raises an error that
  names its path. Nothing here unpickles.
- :func:`seal` / :func:`verify`: ``digests.json``, the sha256 of every file of a checkpoint
  directory, written last and checked at load (a flipped byte is an error).
- :class:`WriterLock`: one writer per data set or results directory, across processes; the operating
  system releases it when its holder dies, so a crash never leaves a stale lock.

Example:
    >>> with WriterLock("data/hall_val"):
    ...     write_json("data/hall_val/manifest.json", {"rows": 0})
    >>> read_json("data/hall_val/manifest.json")
    {'rows': 0}
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import datetime
import errno
import fcntl
import hashlib
import json
import os
import shutil
import socket
import sys
from pathlib import Path
from typing import Iterator

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

DIGESTS = "digests.json"
# Files of a checkpoint directory that describe it rather than make it: not sealed, not part of its digest.
UNSEALED = ("provenance.json", DIGESTS)


def _temporary(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")  # per process: several may write one directory


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file, fsync, rename); creates the parent directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    try:
        with open(tmp, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    write_bytes(path, text.encode())


def write_json(path: str | os.PathLike, data, indent: int = 1) -> None:
    """Write ``data`` as JSON to ``path`` atomically (NaN as Python's ``json`` writes and reads it: a
    figure that is undefined, such as an AUROC with one class, stays NaN rather than becoming a number)."""
    write_text(path, json.dumps(data, indent=indent) + "\n")


def read_json(path: str | os.PathLike):
    """The JSON value in ``path``.

    Raises:
        FileNotFoundError: no such file. ValueError: the file is truncated or not JSON (the message
            names the path and where parsing stopped).
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} does not exist") from None
    try:
        return json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path} is truncated or not JSON ({error}); it was not written by this library "
                         "or a copy of it was cut short") from None


def save_tensors(tensors: dict[str, torch.Tensor], path: str | os.PathLike, metadata: dict[str, str] | None = None
                 ) -> None:
    """Write ``tensors`` (made contiguous, on CPU) to the safetensors file ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    try:
        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp), metadata=metadata)
        with open(tmp, "rb") as stream:
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_tensors(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """The tensors of the safetensors file ``path`` (nothing is unpickled).

    Raises:
        FileNotFoundError: no such file. ValueError: it is truncated or not a safetensors file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        return load_file(str(path), device=str(device))
    except (SafetensorError, OSError, ValueError) as error:
        raise ValueError(f"{path} is truncated or not a safetensors file ({error})") from None


def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 (hex) of the bytes of ``path``."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for chunk in iter(lambda: stream.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _sealed_files(path: Path) -> list[Path]:
    return sorted(f for f in path.rglob("*") if f.is_file() and f.name not in UNSEALED)


def seal(path: str | os.PathLike) -> dict:
    """Record the sha256 of every file of the directory ``path`` (but :data:`UNSEALED`) in
    ``path/digests.json``, written last and atomically; returns that record."""
    path = Path(path)
    record = {"sha256": {f.relative_to(path).as_posix(): file_sha256(f) for f in _sealed_files(path)}}
    write_json(path / DIGESTS, record)
    return record


def verify(path: str | os.PathLike) -> None:
    """Check every file of the directory ``path`` against its ``digests.json`` (see :func:`seal`).

    Raises:
        FileNotFoundError: ``path`` or its ``digests.json`` is missing. ValueError: a file differs
            from its digest, is missing, or is not listed (each named).
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"no checkpoint directory at {path}")
    if not (path / DIGESTS).is_file():
        raise FileNotFoundError(
            f"{path} has no {DIGESTS}, so its files cannot be checked (an incomplete save, or a checkpoint "
            f"written before digests were kept); if you trust it, seal it: cstwm seal {path}")
    listed = read_json(path / DIGESTS).get("sha256")
    if not isinstance(listed, dict) or not listed:
        raise ValueError(f"{path / DIGESTS} lists no files")
    present = {f.relative_to(path).as_posix() for f in _sealed_files(path)}
    problems = [f"{name} is missing" for name in sorted(set(listed) - present)]
    problems += [f"{name} is not listed" for name in sorted(present - set(listed))]
    problems += [f"{name} differs from its digest" for name in sorted(set(listed) & present)
                 if file_sha256(path / name) != listed[name]]
    if problems:
        raise ValueError(f"{path} does not match its {DIGESTS}: {'; '.join(problems)} "
                         "(a damaged copy, or files edited after it was saved)")


def _exchange(a: Path, b: Path) -> bool:
    """Swap the paths ``a`` and ``b`` in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where
    the system cannot."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if not hasattr(libc, "renameat2"):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if libc.renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    if ctypes.get_errno() in (errno.EINVAL, errno.ENOSYS):
        return False
    raise OSError(ctypes.get_errno(), f"cannot swap {a} and {b}: {os.strerror(ctypes.get_errno())}")


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike) -> Iterator[Path]:
    """Write a directory whole: yields a fresh temporary directory beside ``path``; when the block
    ends without an error it replaces ``path`` in one step (the old one, if any, is removed after),
    and on an error it is removed. A crash leaves ``path`` as it was and a ``.NAME.*.tmp`` directory,
    which the next write of ``path`` clears.

    Example:
        >>> with atomic_directory("runs/x/last") as tmp:
        ...     save_tensors(state, tmp / "model.safetensors")
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f".{path.name}.*.tmp"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = _temporary(path)
    tmp.mkdir()
    try:
        yield tmp
        if path.exists() and _exchange(tmp, path):
            shutil.rmtree(tmp)  # now the old directory
        else:
            if path.exists():  # no atomic swap here: the old one moves aside first (a short window)
                old = path.with_name(f".{path.name}.{os.getpid()}.old.tmp")
                os.replace(path, old)
                os.replace(tmp, path)
                shutil.rmtree(old)
            else:
                os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


class WriterBusyError(RuntimeError):
    """Another process holds the :class:`WriterLock` of a directory."""


class WriterLock:
    """An exclusive, non-blocking lock on the directory ``path`` (``path/.writer.lock``), across processes.

    Held while the ``with`` block runs; a second writer, in this process or another, gets a
    :class:`WriterBusyError` naming the holder (pid, host, command, start time). The operating system
    releases the lock when the holder's process ends, killed or not, so no stale lock survives a crash.

    Args:
        path: the directory (created if needed).
        what: how the error names it ("data set", "benchmark directory").

    Example:
        >>> with WriterLock("results/demo", "benchmark directory"):
        ...     run()
    """

    FILE = ".writer.lock"

    def __init__(self, path: str | os.PathLike, what: str = "directory"):
        self.path, self.what, self._stream = Path(path), what, None

    def __enter__(self) -> "WriterLock":
        self.path.mkdir(parents=True, exist_ok=True)
        stream = open(self.path / self.FILE, "a+")
        try:
            fcntl.flock(stream, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            stream.seek(0)
            holder = stream.read().strip() or "unknown"
            stream.close()
            raise WriterBusyError(f"{self.path} ({self.what}) is being written by another process ({holder}); "
                                  "wait for it to finish or stop it, or write elsewhere") from None
        stream.seek(0)
        stream.truncate()
        stream.write(f"pid {os.getpid()} on {socket.gethostname()}, `{' '.join(sys.argv) or sys.executable}`, "
                     f"since {datetime.datetime.now().isoformat(timespec='seconds')}")
        stream.flush()
        self._stream = stream
        return self

    def __exit__(self, *exc) -> None:
        stream, self._stream = self._stream, None
        if stream is not None:
            stream.seek(0)
            stream.truncate()  # the holder line names a live writer only
            stream.close()  # closing releases the lock


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path with ``path``'s suffix (writers such as matplotlib and OpenCV pick the format
    from it) that is renamed to ``path`` when the block ends without an error, and removed otherwise.

    Example:
        >>> with atomic_path("out/plot.png") as tmp:
        ...     figure.savefig(tmp)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
