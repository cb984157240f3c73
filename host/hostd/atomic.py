"""Atomic file writes: the only way hostd puts a file on disk that others may read.

A file is written under a temporary name in the same folder, fsynced, then renamed over the
target, and the folder is fsynced: a reader sees the old file or the new one, never half of one.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def write_all(fd: int, data: bytes) -> None:
    """Every byte of `data` to `fd`: the edge where the disk is (a full one raises ENOSPC here)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def atomic_write_bytes(path: Path | str, data: bytes) -> Path:
    """Write `data` to `path` atomically (temp name, fsync, rename, fsync of the folder).

    On any failure (a full disk included) the temp file is removed and `path` is as it was; an
    OSError names `path`, so a full disk is reported with the file it could not write."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        exc.filename = exc.filename or str(path)
        raise
    try:
        try:
            write_all(fd, data)
            os.fsync(fd)  # a full disk may show only here (delayed allocation, network filesystems)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            exc.filename = str(path)
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_text(path: Path | str, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path | str, obj: Any, indent: int | None = 2) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=indent, allow_nan=False) + "\n")


def fsync_dir(folder: Path | str) -> None:
    """Make a rename inside `folder` durable."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def remove_stale_temps(folder: Path | str) -> list[Path]:
    """Remove the temporary files of atomic writes that a kill cut short under `folder`.

    Only for a folder no one writes into right now (hostd calls it at start, before its
    workers): a temp file is never the data itself, the rename is.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    stale = [p for p in folder.rglob(".*.tmp") if p.is_file()]
    for path in stale:
        path.unlink(missing_ok=True)
    return stale
