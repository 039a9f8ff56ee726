"""Writing files so that a reader never sees half of one: the project's one atomic write."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ["atomic_write", "atomic_write_with", "fsync_dir", "partial_path"]


def partial_path(path: Path) -> Path:
    """The hidden sibling that ``path`` is written to before it is renamed into place."""
    return path.with_name(f".{path.name}.partial")


def fsync_dir(path: Path) -> None:
    """Flush a folder's entries (a rename inside it) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_with(path: str | os.PathLike[str], write: Callable[[BinaryIO], None],
                      durable: bool = True) -> Path:
    """Create ``path`` through ``write(handle)`` on a hidden partial file, then rename it
    into place: the file is either absent, the old one, or whole. ``durable`` also
    fsyncs the data and the folder (a crash right after returning loses nothing).
    The partial file is removed if ``write`` raises."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = partial_path(path)
    try:
        with open(partial, "wb") as handle:
            write(handle)
            handle.flush()
            if durable:
                os.fsync(handle.fileno())
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    if durable:
        fsync_dir(path.parent)
    return path


def atomic_write(path: str | os.PathLike[str], data: bytes | str, durable: bool = True) -> Path:
    """Write ``data`` (str as UTF-8) to ``path`` atomically (see :func:`atomic_write_with`)."""
    payload = data.encode() if isinstance(data, str) else data
    return atomic_write_with(path, lambda handle: handle.write(payload), durable)
