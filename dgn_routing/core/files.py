"""Files that survive a crash, and the names of a checkpoint's two files. No torch.

A checkpoint is ``NAME.safetensors`` (the tensors) and ``NAME.json`` (its sidecar: what the
weights are for, with their hash); :func:`atomic_write_files` writes such a pair so a crash
leaves each name either old or new.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["CheckpointError", "atomic_write_bytes", "atomic_write_files", "checkpoint_paths"]


class CheckpointError(ValueError):
    """A checkpoint that cannot be used, with a message naming the problem."""


def checkpoint_paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, sidecar) for ``X``, ``X.safetensors`` or ``X.json``."""
    path = Path(path)
    stem = path.with_suffix("") if path.suffix in (".safetensors", ".json") else path
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    atomic_write_files({Path(path): data})


def atomic_write_files(files: dict[Path, bytes]) -> None:
    """Write every file to a temporary file beside it and fsync them all, then rename them
    into place one after another and fsync the folders. A crash leaves each final name
    either old or new, never half written; between two renames a pair can be mixed, which
    the sidecar's hash of the weights detects (see :func:`newest_loadable`)."""
    tmps: list[tuple[str, Path]] = []
    try:
        for path, data in files.items():
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            tmps.append((tmp, path))
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        for tmp, path in tmps:
            os.replace(tmp, path)
        for folder in {path.parent for _, path in tmps}:
            dir_fd = os.open(folder, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
    except BaseException:
        for tmp, _ in tmps:
            if os.path.exists(tmp):
                os.unlink(tmp)
        raise
